"""Bridge: the daemon. The serial link on one side, Zenoh on the other.

It composes the parts, each with one job:

- `FramePublisher` (publisher.py): frames -> samples, reply frames -> the router
- `CommandServer` (command_server.py): queries -> commands -> replies
- `PrefixGuard` (prefix_guard.py): one bridge per prefix
- `StatusReporter` (status_reporter.py): the status document and its loop

and owns what must happen in order, here in one place: the start and the
shutdown. Zenoh calls back on its own threads; every callback only hands
the object to the event loop (`call_soon_threadsafe`) and returns (the
command queryable's parses the request first: a pure function of the
query, see command_server.py).

Start order (`_start`), chosen for safety:

1. the simulator, with `--simulate`;
2. the serial link and the command router: the link writes a stop before
   anything else on every connect (a read-only bridge only watches), so a
   bridge restarted after a crash stops the robot even while its Zenoh
   router is unreachable;
3. systemd's notify task, under `Type=notify` (notify.py);
4. the Zenoh session, retried in client mode until a router answers;
5. the check that no other bridge serves the prefix (prefix_guard.py);
6. the publishers, the alive and connected tokens, the queryables, the
   ROS 2 side with `--ros2`, the status loop; then `ready`.

Shutdown order (`_shutdown`):

1. the closing state: from here nothing that moves is accepted or written;
2. the ROS 2 side, so no ROS command arrives any more;
3. the final stop, the last command written (waiting briefly for a link
   that is down to come back, since its reconnect writes the stop first);
4. the queryables and the tokens go, queries in flight are cancelled;
5. the router and the link close, the tasks are cancelled;
6. puts and replies drain off the loop, bounded; the session closes.

Three things here are called a watchdog: the motion watchdog (router.py:
a motion command holds for `motion_timeout`, then a stop), systemd's
(notify.py: pings from this event loop), and the link's silence watch
(serial_link.py: no frame for `silence_timeout` resets the port).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time

import zenoh

from .. import __version__
from ..common.config import BridgeConfig, bridge_zenoh_config
from ..common.requests import RequestError
from ..common.status import BridgeStatus
from ..protocol import GetSerialNumber, ResetTransform
from .command_server import CommandServer
from .notify import Notifier, keep_alive
from .prefix_guard import PrefixGuard
from .publisher import FramePublisher
from .router import STOP, CommandRouter
from .send_threads import in_own_thread
from .serial_link import SerialLink
from .status_reporter import STALL_AFTER, StatusReporter

log = logging.getLogger(__name__)

#: Retry period of zenoh.open in client mode while no router answers.
ZENOH_RETRY = 1.0
#: At shutdown, how long to wait for a link that is down to come back (its
#: reconnect writes the stop first).
RECONNECT_WAIT = 2.5


def _zenoh_unreachable(e: Exception) -> bool:
    # zenoh.open in client mode fails at once when no endpoint answers.
    return "Unable to connect" in str(e)


def _describe(conf) -> str:
    """'client, connect tcp/...' from an effective zenoh.Config."""
    import json

    def get(key):
        try:
            return json.loads(conf.get_json(key))
        except Exception:
            return None

    mode = get("mode") or "peer"
    key = "connect/endpoints" if mode == "client" else "listen/endpoints"
    eps = get(key)
    if isinstance(eps, dict):  # per-mode endpoints
        eps = eps.get(mode, [])
    return f"{mode}, {key.split('/')[0]} {', '.join(eps or []) or 'nothing'}"


async def _until(pred, step: float = 0.02) -> None:
    while not pred():
        await asyncio.sleep(step)


class Bridge:
    def __init__(self, cfg: BridgeConfig, *, port: str | None = None) -> None:
        self.cfg = cfg
        self.prefix = cfg.prefix
        self.port = port or cfg.port
        self.started = time.monotonic()
        # The parts. The reporter reads the others (and the link, router and
        # ROS 2 side, made at the start) only when it reports.
        self.reporter = StatusReporter(self)
        self.publisher = FramePublisher(self.reporter)
        self.server = CommandServer(self.prefix, status=self.reporter.status)
        self.guard = PrefixGuard(
            self.prefix,
            on_change=self.reporter.dirty.set,
            give_way=self._fail,
            poll_links=self.reporter.poll_links,
        )
        self._session: zenoh.Session | None = None
        self._connected_token = None
        self._tasks: set[asyncio.Task] = set()
        self.link: SerialLink | None = None
        self.router: CommandRouter | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sim = None
        self._stop: asyncio.Event | None = None
        #: The exception of a long-lived task that died: the daemon exits 1.
        self.fatal: BaseException | None = None
        #: Set once every queryable is declared (tests and tools wait for it).
        self.ready = asyncio.Event()
        self.zid: str | None = None
        self._zenoh_summary = ""
        self.ros2 = None  # the ROS 2 side (mcu_bridge/ros2/), with --ros2
        #: systemd's notify socket under `Type=notify` (does nothing without one).
        self.notifier = Notifier()

    @property
    def serial_number(self) -> str | None:
        return self.publisher.serial_number

    @property
    def queries_busy(self) -> int:
        return self.server.queries_busy

    def status(self) -> BridgeStatus:
        return self.reporter.status()

    def conflicts(self) -> list[str]:
        return self.guard.conflicts()

    # --- start ------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        """Run until `stop` is set, then shut down cleanly."""
        self._loop = asyncio.get_running_loop()
        self._stop = stop
        try:
            await self._start(stop)
            await stop.wait()
        finally:
            await self._shutdown()
        if self.fatal is not None:
            raise self.fatal

    async def _start(self, stop: asyncio.Event) -> None:
        cfg = self.cfg
        if cfg.simulate:
            from ..sim import VirtualMcu

            self._sim = VirtualMcu(revision=cfg.simulate_revision)
            await self._sim.start()
            self.port = str(self._sim.path)
            log.info("simulated MCU (%s firmware) on %s", cfg.simulate_revision, self.port)

        self.link = SerialLink(
            self.port,
            on_frames=self.publisher.on_frames,
            on_state=self._on_link_state,
            max_backoff=cfg.reconnect_max_backoff,
            write_timeout=cfg.write_timeout,
            silence_timeout=cfg.silence_timeout,
            # Stop on every connect; a read-only bridge only watches.
            connect_command=None if cfg.read_only else STOP.encode(),
            # The reader tells the status when a stall begins and ends.
            on_quiet=self.reporter.quiet_changed,
            quiet_after=STALL_AFTER,
        )
        self.router = CommandRouter(
            self.link.send,
            submit=self.link.submit,
            close_motion=self.link.close_motion,
            motion_timeout=cfg.motion_timeout,
            get_attempts=cfg.get_attempts,
            get_interval=cfg.get_interval,
            read_only=cfg.read_only,
            is_connected=lambda: self.link is not None and self.link.connected,
            on_change=self.reporter.dirty.set,
            has_telemetry=lambda: self.link.telemetry_since_connect,
            on_flash_write=self.link.hold_silence,
        )
        self.publisher.router = self.router  # reply frames reach it from the first frame on
        self.publisher.loop = self._loop  # ... on the loop: frames come on the link's reader thread
        self._spawn(self.link.run(), "serial-link")
        if self.notifier.enabled:
            self._spawn(self._tell_systemd(), "systemd")

        s = await self._open_session(stop)
        if s is None:
            return  # stopped while waiting for a router
        self.zid = str(s.info.zid())
        p = self.prefix
        await self.guard.check_free(s)

        if cfg.ros2.enabled:
            from ..ros2.adapter import Ros2Adapter

            self.ros2 = Ros2Adapter(s, cfg.ros2, self.router, loop=self._loop)
            log.info("ROS 2 (rmw_zenoh): domain %d, node %s", cfg.ros2.domain_id, self.ros2.status().node)
        # With the ROS 2 side, so that from the first frame published the
        # reader counts each frame for <p>/data and every ROS topic alike.
        self.publisher.declare(s, p, data_congestion=cfg.data_congestion, reply_congestion=cfg.reply_congestion, ros2=self.ros2)
        self.reporter.declare(s, p)
        self.guard.declare_alive(s)
        if self.link.connected and self._connected_token is None:
            self._connected_token = s.liveliness().declare_token(f"{p}/connected")
        self.server.serve(s, self.router)
        self.guard.watch(s, self.zid)

        self._spawn(self.reporter.run(), "status")
        log.info(
            "mcu-bridge %s: prefix %r, port %s, zenoh %s%s%s",
            __version__,
            p,
            self.port,
            self._zenoh_summary,
            f" (from {cfg.zenoh.config_file})" if cfg.zenoh.config_file else "",
            ", read-only" if cfg.read_only else "",
        )
        self.ready.set()
        self.reporter.dirty.set()

    async def _open_session(self, stop: asyncio.Event) -> zenoh.Session | None:
        """zenoh.open, retried while a client-mode bridge finds no router (a
        robot that boots before its router must come up when it does)."""
        conf = bridge_zenoh_config(self.cfg)
        self._zenoh_summary = _describe(conf)  # what Zenoh will use, a config file included
        said = False
        while True:
            try:
                # (A thread of its own: an open still trying when SIGTERM comes must not hold the exit.)
                self._session = await in_own_thread(zenoh.open, conf, name="zenoh-open")
                break
            except Exception as e:
                if not _zenoh_unreachable(e):
                    raise
                if not said:
                    log.warning(
                        "no Zenoh router reachable at %s yet; retrying every %g s (the serial link is up meanwhile)",
                        ", ".join(self.cfg.zenoh.connect) or "the configured endpoints",
                        ZENOH_RETRY,
                    )
                    said = True
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), ZENOH_RETRY)
                return None
            conf = bridge_zenoh_config(self.cfg)  # a Config is consumed by open
        if said:
            log.info("Zenoh router reachable: serving")
        self.reporter.watch_links(self._session)
        return self._session

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("task %s failed", task.get_name(), exc_info=task.exception())
            if task.get_name() in ("serial-link", "status"):
                # Half a daemon (alive token, no serial link or no status)
                # is worse than none: exit non-zero so systemd restarts it.
                self._fail(task.exception())

    def _fail(self, exc: BaseException) -> None:
        """End the daemon with `exc` (the first one counts): the shutdown
        below still stops the robot on the way out."""
        if self.fatal is None:
            self.fatal = exc
            if self._stop is not None:
                self._stop.set()

    # --- systemd ----------------------------------------------------------

    async def _tell_systemd(self) -> None:
        """READY=1 once the serial link was tried and Zenoh serves; from the
        start, STATUS= lines and (with WatchdogSec=) WATCHDOG=1 from this loop."""
        pings = asyncio.create_task(keep_alive(self.notifier, self._state_line, starting=lambda: not self.ready.is_set()))
        try:
            await self.ready.wait()
            await self.link.tried.wait()
            self.notifier.send("READY=1", f"STATUS={self._state_line()}")
            await pings
        finally:
            pings.cancel()

    def _state_line(self) -> str:
        if not self.ready.is_set():
            return "starting: waiting for Zenoh"
        link = self.link
        if link.connected:
            return f"connected to the MCU on {link.device}, prefix {self.prefix!r}"
        return f"no MCU ({link.last_error or 'waiting for the port'}), prefix {self.prefix!r}"

    # --- the serial link's state ------------------------------------------

    def _on_link_state(self, up: bool) -> None:
        s = self._session
        if up:
            self.router.on_link_up()
            if s is not None and self.guard.alive_token is not None and self._connected_token is None:
                self._connected_token = s.liveliness().declare_token(f"{self.prefix}/connected")
            self._spawn(self._after_connect(), "after-connect")
        else:
            if self._connected_token is not None:
                with contextlib.suppress(Exception):
                    self._connected_token.undeclare()
                self._connected_token = None
            self.reporter.rate.reset()
        self.reporter.dirty.set()

    async def _after_connect(self) -> None:
        router = self.router
        # The serial number is published: ask once the Zenoh side is up.
        await self.ready.wait()
        if self.cfg.reset_transform_on_connect:
            with contextlib.suppress(RequestError):
                await router.write_setting(ResetTransform())
        try:
            await router.execute(GetSerialNumber())
        except RequestError as e:
            log.warning("no serial number after connect: %s", e.message)

    # --- shutdown ---------------------------------------------------------

    async def _shutdown(self) -> None:
        log.info("shutting down")
        self.notifier.send("STOPPING=1", "STATUS=stopping: the robot is being stopped")
        if self.router is not None:
            # First, before any await: from here on nothing that moves is
            # accepted or written, so the stop below is the last word.
            self.router.begin_close()
        if self.ros2 is not None:
            await self.ros2.close()  # no ROS command arrives any more
        if self.router is not None and self.link is not None and not self.cfg.read_only:
            await self._final_stop()
        self.server.undeclare()
        self.guard.stop_watching()
        await self.server.cancel_in_flight(timeout=1.0)
        if self._connected_token is not None:
            with contextlib.suppress(Exception):
                self._connected_token.undeclare()
            self._connected_token = None
        self.guard.withdraw()
        if self.router is not None:
            self.router.close()
        if self.link is not None:
            await self.link.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=2.0)
        # Off the loop, bounded: a put or a reply stuck on a congested
        # subscriber or querier must not hold the shutdown.
        await self.publisher.drain(timeout=5.0)
        await self.server.close_replies(timeout=5.0)
        self.publisher.undeclare()
        self.reporter.undeclare()
        if self._session is not None:
            with contextlib.suppress(Exception, asyncio.TimeoutError):
                # (A thread of its own: one that never returns must not hold the exit.)
                await asyncio.wait_for(in_own_thread(self._session.close, name="zenoh-close"), 3.0)
            self._session = None
        if self._sim is not None:
            with contextlib.suppress(Exception):
                await self._sim.stop()
            self._sim = None
        self.notifier.close()
        log.info("stopped")

    async def _final_stop(self) -> None:
        link = self.link
        if not link.connected and link.connects and not link._closing:
            # Down right now (a write timeout reset it, a replug): the
            # reconnect writes the stop first, so give it a moment.
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(_until(lambda: link.connected), RECONNECT_WAIT)
        if not link.connected:
            log.warning("could not stop the robot: the serial link is down")
            return
        # Long enough for one write to time out; short of systemd's stop timeout.
        budget = min(max(1.5, self.cfg.write_timeout + 1.0), 8.0)
        try:
            sent = await asyncio.wait_for(self.router.stop_robot(), budget)
        except asyncio.TimeoutError:
            log.warning("the stop was not written within %.1f s (the port is not taking bytes)", budget)
            return
        log.info("sent inverse_kinematics 0,0,0" if sent else "could not stop the robot")
