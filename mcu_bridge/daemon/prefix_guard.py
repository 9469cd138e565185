"""PrefixGuard: one bridge per prefix.

Two bridges on one prefix both take every command: both robots move. So:

- before serving, the start asks whether `<prefix>/alive` is live; if it
  is, another bridge serves there and the start fails (`PrefixInUse`,
  exit 2, like a bad setting);
- while serving, the bridge holds `<prefix>/alive` and a token of its own,
  `<prefix>/bridges/<zid>`, and watches the others' (a router merges
  `alive` tokens with the same key; the zids tell bridges apart);
- another bridge seen within START_WINDOW of the start (or of the first
  Zenoh link) is a start race: the one with the larger zid gives way, so
  exactly one keeps the prefix. Seen later, it is a conflict: logged,
  reported in the status (`conflicts`), and both keep serving.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable

import zenoh

from ..common.config import ConfigError
from ..common.zenoh_async import get_replies
from .zenoh_glue import on_loop, zenoh_links

# The bridge's parts log as the bridge: its log lines read as they always have.
log = logging.getLogger(__name__)

#: How long the start waits for an answer to "is another bridge alive here?".
ALIVE_CHECK_TIMEOUT = 2.0
#: A conflict seen this soon after the start (or after the first Zenoh link
#: came up) is a start race: the bridge with the larger zid exits 2.
START_WINDOW = 3.0


class PrefixInUse(ConfigError):
    """Another bridge already serves this prefix: exit 2, like a bad setting."""


class PrefixGuard:
    def __init__(
        self,
        prefix: str,
        *,
        on_change: Callable[[], None],
        give_way: Callable[[BaseException], None],
        poll_links: Callable[[], None],
    ) -> None:
        self.prefix = prefix
        self._on_change = on_change  # the conflicts changed
        self._give_way = give_way  # lost a start race: end the daemon with this error
        self._poll_links = poll_links  # look at the Zenoh links now (they may open the window)
        self.zid: str | None = None
        self.alive_token = None
        self._bridge_token = None
        self._watcher = None
        self._others: set[str] = set()  # zids of other bridges on our prefix
        self._start_window_until = 0.0
        self._had_links = False

    async def check_free(self, session: zenoh.Session) -> None:
        """Raise PrefixInUse if another bridge's `<prefix>/alive` answers."""
        p = self.prefix
        replies = await get_replies(session, f"{p}/alive", timeout=ALIVE_CHECK_TIMEOUT, liveliness=True)
        if any(r.ok is not None for r in replies):
            raise PrefixInUse(
                f"another bridge already serves prefix {p!r} (its {p}/alive token is live); "
                "give this robot its own prefix with --prefix or MCU_BRIDGE_PREFIX"
            )

    def declare_alive(self, session: zenoh.Session) -> None:
        self.alive_token = session.liveliness().declare_token(f"{self.prefix}/alive")

    def watch(self, session: zenoh.Session, zid: str) -> None:
        """Declare this bridge's own token, open the start window and watch
        the other bridges' tokens."""
        p = self.prefix
        self.zid = zid
        # A token per bridge: two on one prefix are told apart here, where
        # `<p>/alive` tokens with the same key are merged by a router.
        self._bridge_token = session.liveliness().declare_token(f"{p}/bridges/{zid}")
        self._start_window_until = time.monotonic() + START_WINDOW
        self._had_links = zenoh_links(session) > 0
        self._watcher = session.liveliness().declare_subscriber(
            f"{p}/bridges/*", on_loop(asyncio.get_running_loop(), self._on_bridge_token), history=True
        )

    def note_links(self, up: bool) -> None:
        if up and not self._had_links:
            # The first link after a start without one: another bridge on
            # the prefix may only become visible now, so the start's rule
            # (one bridge per prefix) holds a little longer.
            self._had_links = True
            self._start_window_until = time.monotonic() + START_WINDOW

    def _on_bridge_token(self, sample: zenoh.Sample) -> None:
        zid = str(sample.key_expr).rsplit("/", 1)[-1]
        if zid == self.zid:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            if zid in self._others:
                self._others.discard(zid)
                log.warning("the other bridge on prefix %r (zid %s) is gone", self.prefix, zid)
                self._on_change()
            return
        if zid in self._others:
            return
        self._others.add(zid)
        self._on_change()
        self._poll_links()  # a link the status loop has not polled yet still opens the start window
        if time.monotonic() < self._start_window_until and self.zid > zid:
            # Two bridges that started together (or met as soon as their
            # router came up): the larger zid gives way, so exactly one
            # keeps the prefix, and stops its own robot on the way out.
            log.error("another bridge (zid %s) serves prefix %r too: giving way", zid, self.prefix)
            self._give_way(
                PrefixInUse(
                    f"another bridge (zid {zid}) serves prefix {self.prefix!r}; "
                    "give this robot its own prefix with --prefix or MCU_BRIDGE_PREFIX"
                )
            )
            return
        log.error(
            "another bridge (zid %s) serves prefix %r too: commands may reach both robots; "
            "give each robot its own prefix", zid, self.prefix,
        )

    def conflicts(self) -> list[str]:
        return sorted(self._others)

    def stop_watching(self) -> None:
        if self._watcher is not None:
            with contextlib.suppress(Exception):
                self._watcher.undeclare()
            self._watcher = None

    def withdraw(self) -> None:
        """Undeclare `<prefix>/alive` and this bridge's own token."""
        for token in (self.alive_token, self._bridge_token):
            if token is not None:
                with contextlib.suppress(Exception):
                    token.undeclare()
        self.alive_token = self._bridge_token = None
