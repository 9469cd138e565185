"""The fleet page's Zenoh side: one session for the whole fleet, the
subscriptions under the key pattern that keep the fleet snapshot current
(client.discovery.FleetWatch), and the RobotLinks of the robot pages.

Who is in the fleet follows the `<p>/alive` tokens, with history (so the
bridges already up are there from the start): a token's put and delete are
events, on Zenoh's thread, handed to the loop at once. A put also asks that
bridge for its status, so its row is complete without waiting for the
next publication (once a second).

RobotLinks (live.py: the robot page's subscriptions) are made when a page
first needs one, one per robot, shared by every page that shows it, over
the fleet's session. One is closed when its robot has gone (its token's
delete) and no page shows it any more, whichever comes last. No UI here.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

import zenoh

from ..client import McuClient
from ..client.discovery import FleetWatch
from ..client.fleet_snapshot import STATUS_TIMEOUT, FleetSnapshot
from ..common.zenoh_async import get_replies
from .live import RobotLink, open_retrying

log = logging.getLogger("mcu_bridge.dashboard")

#: Seconds to wait for a new bridge's answer to the status query.
FIRST_STATUS_TIMEOUT = 2.0
#: Seconds the links' and the subscriptions' close may take at shutdown,
#: so a wedged one cannot hold the process (systemd would kill it instead).
CLOSE_TIMEOUT = 5.0


def robot_under(pattern: str, prefix: str) -> bool:
    """`prefix` is one robot's key prefix (no wildcard) that `pattern` covers."""
    if any(c.startswith("$") or "*" in c for c in prefix.split("/")):
        return False
    try:
        return zenoh.KeyExpr(pattern).includes(zenoh.KeyExpr(prefix))
    except zenoh.ZError:  # not a key expression at all ("a//b", "x?y", ...)
        return False


class FleetLink:
    """`client` is opened for the fleet (its prefix is the pattern); each
    robot's client shares its session (McuClient.sharing)."""

    def __init__(self, client: McuClient, *, status_timeout: float = STATUS_TIMEOUT) -> None:
        self.client = client
        self.pattern = client.prefix
        self.status_timeout = status_timeout
        # A robot gone is dropped at once: its row goes with its token.
        self.snapshot = FleetSnapshot(status_timeout=status_timeout, forget=0.0)
        #: Why there is no Zenoh session yet (None once it is open).
        self.session_error: str | None = "opening the Zenoh session"
        self.links: dict[str, RobotLink] = {}
        self._viewers: dict[str, set[object]] = {}
        self._watch: FleetWatch | None = None
        self._tasks: set[asyncio.Task] = set()  # the opening, status queries: cancelled at close
        self._closings: set[asyncio.Task] = set()  # links being closed: awaited at close
        self._closed = False

    # --- the fleet -------------------------------------------------------------------

    async def start(self) -> None:
        """Returns at once; the session is opened (and retried every second
        while no endpoint answers) in the background."""
        self._spawn(self._open(), "fleet open")

    def _session_failed(self, why: str) -> None:
        self.session_error = why

    async def _open(self) -> None:
        await open_retrying(self.client, self._session_failed)
        self.session_error = None
        loop = asyncio.get_running_loop()

        def on_token(prefix: str, alive: bool) -> None:  # on Zenoh's thread: only hand it on
            with contextlib.suppress(RuntimeError):  # the loop is closing
                loop.call_soon_threadsafe(self._token, prefix, alive)

        self._watch = FleetWatch(self.client.session, self.pattern, self.snapshot, on_token)

    def _token(self, prefix: str, alive: bool) -> None:
        if self._closed:
            return
        if alive:
            self._spawn(self._first_status(prefix), f"fleet status {prefix}")
        else:
            # The snapshot forgets a gone robot when it is read; a dashboard
            # may go for days with no fleet tab open to read it.
            self.snapshot.prune()
            self._drop_if_unused(prefix)

    async def _first_status(self, prefix: str) -> None:
        with contextlib.suppress(Exception):  # no answer: the next publication fills the row
            for reply in await get_replies(self.client.session, f"{prefix}/status", timeout=FIRST_STATUS_TIMEOUT):
                if reply.ok is not None and self.snapshot.alive(prefix):
                    self.snapshot.status(prefix, reply.ok.payload)

    def robot_client(self, prefix: str) -> McuClient:
        """A client of one robot over the fleet's session (for a command)."""
        return self.client.sharing(prefix)

    # --- the robot pages' links ----------------------------------------------------------

    async def acquire(self, prefix: str, viewer: object) -> RobotLink:
        """The robot's RobotLink, started if it is new; `viewer` (a page)
        holds it until release(). Refused once the fleet closes: a link
        made then would have nobody to close it."""
        if self._closed:
            raise RuntimeError("the dashboard is shutting down")
        link = self.links.get(prefix)
        if link is None:
            link = self.links[prefix] = RobotLink(self.robot_client(prefix))
            await link.start()
        self._viewers.setdefault(prefix, set()).add(viewer)
        return link

    async def release(self, prefix: str, viewer: object) -> None:
        self._viewers.get(prefix, set()).discard(viewer)
        if not self._closed:
            self._drop_if_unused(prefix)

    def _drop_if_unused(self, prefix: str) -> None:
        if self._viewers.get(prefix) or self.snapshot.alive(prefix):
            return
        self._viewers.pop(prefix, None)
        link = self.links.pop(prefix, None)
        if link is not None:
            log.info("dashboard: %s is gone and no page shows it: its link closes", prefix)
            task = asyncio.create_task(link.close(), name=f"dashboard close {prefix}")
            self._closings.add(task)
            task.add_done_callback(self._closings.discard)

    # --- the end ---------------------------------------------------------------------

    def _spawn(self, coro, name: str) -> None:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def close(self) -> None:
        """Every link closed, the subscriptions undeclared, then the session."""
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        links, self.links = list(self.links.values()), {}
        self._viewers.clear()
        closing = [*self._closings, *self._tasks, *(asyncio.create_task(link.close()) for link in links)]
        if self._watch is not None:
            closing.append(asyncio.create_task(asyncio.to_thread(self._watch.close)))
        done, pending = await asyncio.wait(closing, timeout=CLOSE_TIMEOUT)
        for task in pending:
            task.cancel()
            log.warning("dashboard: closing the fleet: %s did not end within %g s", task.get_name(), CLOSE_TIMEOUT)
        for task in done:
            if not task.cancelled() and task.exception() is not None:
                e = task.exception()
                log.warning("dashboard: closing the fleet: %s: %s", type(e).__name__, e)
        try:
            await asyncio.wait_for(self.client.close(), CLOSE_TIMEOUT)
        except TimeoutError:
            log.warning("dashboard: the fleet's Zenoh session did not close within %g s", CLOSE_TIMEOUT)
        log.info("dashboard: fleet closed (%d robot link%s)", len(links), "" if len(links) == 1 else "s")
