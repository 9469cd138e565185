"""Bridge: the daemon. The serial link on one side, Zenoh on the other.

Zenoh calls back on its own threads; every callback here only hands the
object to the event loop (`call_soon_threadsafe`) and returns. Queries are
answered later from the loop and then dropped, which finalizes them.

Start order is chosen for safety: the serial link opens first (it writes a
stop before anything else, so a bridge restarted after a crash stops the
robot even while its Zenoh router is unreachable), then the Zenoh session
(retried in client mode until a router answers), then the check that no
other bridge serves the prefix, and only then the queryables.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import functools
import logging
import os
import time

import msgspec
import zenoh

from .. import __version__
from ..common.config import BridgeConfig, ConfigError, bridge_zenoh_config
from ..common.requests import OkReply, RequestError, parse_request
from ..common.status import BridgeStatus, RateMeter
from ..common.zenoh_async import get_replies
from ..protocol import (
    COMMANDS,
    FRAME_KEY,
    GetSerialNumber,
    McuData,
    McuSerialNumber,
    ResetTransform,
)
from .reply_sender import ReplySender
from .router import STOP, CommandRouter
from .serial_link import SerialLink

log = logging.getLogger(__name__)

JSON = zenoh.Encoding.APPLICATION_JSON
_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
OK_JSON = msgspec.json.encode(OkReply())
#: Puts waiting for a blocked subscriber ("block" congestion) before new ones are dropped.
MAX_PENDING_PUTS = 16384  # about 10 MB of JSON; minutes of replies, 160 s of data at 100 Hz
#: A connected link with no frame for this long is reported as stalled.
STALL_AFTER = 0.5
#: Commands being executed at once; beyond this a query is answered `busy`
#: at once instead of becoming one more task (a flood must stay bounded).
#: (Replies count until sent, and the count drops on the loop a moment after
#: a reply left, so a client with N queries outstanding can look like 2N.)
MAX_QUERIES_IN_FLIGHT = 512
#: Retry period of zenoh.open in client mode while no router answers.
ZENOH_RETRY = 1.0
#: How long the start waits for an answer to "is another bridge alive here?".
ALIVE_CHECK_TIMEOUT = 2.0
#: A conflict seen this soon after the start (or after the first Zenoh link
#: came up) is a start race: the bridge with the larger zid exits 2.
START_WINDOW = 3.0
#: At shutdown, how long to wait for a link that is down to come back (its
#: reconnect writes the stop first).
RECONNECT_WAIT = 2.5
#: Replies waiting for the reply threads before new queries get none at all.
MAX_PENDING_REPLIES = 4 * MAX_QUERIES_IN_FLIGHT


class PrefixInUse(ConfigError):
    """Another bridge already serves this prefix: exit 2, like a bad setting."""


def _zenoh_unreachable(e: Exception) -> bool:
    # zenoh.open in client mode fails at once when no endpoint answers.
    return "Unable to connect" in str(e)


def _attachment(seq: int, rx_ns: int) -> bytes:
    # Host-side metadata rides in the attachment so the payload keeps the
    # contract's exact shape: a per-key sequence number and the receive time.
    return b'{"seq":%d,"rx_ns":%d}' % (seq, rx_ns)


def _finish(query) -> None:
    """Finalize a query now (it would be, when garbage-collected): the
    querier learns at once that no more replies are coming."""
    drop = getattr(query, "drop", None)  # Query.drop is not in every zenoh 1.x
    if drop is not None:
        drop()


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


def _send_reply(query: zenoh.Query, payload: bytes, key: str | None = None) -> None:
    try:
        query.reply(key or query.key_expr, payload, encoding=JSON)
    except Exception as e:  # the querier may be gone; nothing to keep
        log.debug("reply failed: %s", e)
    finally:
        _finish(query)


def _send_reply_err(query: zenoh.Query, body: bytes) -> None:
    try:
        query.reply_err(body, encoding=JSON)
    except Exception as e:
        log.debug("reply_err failed: %s", e)
    finally:
        _finish(query)


def _open_fds() -> int:
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:  # not Linux
        return -1


class Bridge:
    def __init__(self, cfg: BridgeConfig, *, port: str | None = None) -> None:
        self.cfg = cfg
        self.prefix = cfg.prefix
        self.port = port or cfg.port
        self.started = time.monotonic()
        self.serial_number: str | None = None
        self.invalid_requests = 0
        self.frames_published = 0
        self.publishes_dropped = 0
        self._pool_pending = 0
        self.stalled = False
        self._seq: dict[str, int] = {}
        self._encoder = msgspec.json.Encoder()
        self._rate = RateMeter()
        self._session: zenoh.Session | None = None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._blocking: set[str] = set()
        self._declared: list = []
        self._connected_token = None
        self._alive_token = None
        self._tasks: set[asyncio.Task] = set()
        self._queries: set[asyncio.Task] = set()
        self._status_dirty = asyncio.Event()
        # Puts that may block (congestion control "block") run here, never on the loop.
        self._put_pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="zenoh-put")
        # Replies too: a reply blocks while the querier's link is congested.
        self._replies = ReplySender()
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
        self.zenoh_connected = False
        self._others: set[str] = set()  # zids of other bridges on our prefix
        self._start_window_until = 0.0
        self._had_links = False
        self._bridge_token = None
        self.replies_dropped = 0
        self.queries_busy = 0
        self._zenoh_summary = ""
        self.ros2 = None  # the ROS 2 side (mcu_bridge/ros2/), with --ros2

    # --- lifecycle --------------------------------------------------------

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
            on_frames=self._on_frames,
            on_state=self._on_link_state,
            max_backoff=cfg.reconnect_max_backoff,
            write_timeout=cfg.write_timeout,
            silence_timeout=cfg.silence_timeout,
            # Stop on every connect; a read-only bridge only watches.
            connect_command=None if cfg.read_only else STOP.encode(),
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
            on_change=self._status_dirty.set,
            has_telemetry=lambda: self.link.telemetry_since_connect,
            on_flash_write=self.link.hold_silence,
        )
        self._spawn(self.link.run(), "serial-link")

        s = await self._open_session(stop)
        if s is None:
            return  # stopped while waiting for a router
        self.zid = str(s.info.zid())
        p = self.prefix
        await self._check_prefix_free(s)

        for frame_type, key in FRAME_KEY.items():
            mode = cfg.data_congestion if frame_type is McuData else cfg.reply_congestion
            self._publishers[key] = s.declare_publisher(
                f"{p}/{key}", encoding=JSON, congestion_control=_CONGESTION[mode]
            )
            if mode == "block":
                self._blocking.add(key)
        self._publishers["status"] = s.declare_publisher(f"{p}/status", encoding=JSON)
        self._alive_token = s.liveliness().declare_token(f"{p}/alive")
        if self.link.connected and self._connected_token is None:
            self._connected_token = s.liveliness().declare_token(f"{p}/connected")

        for name in COMMANDS:
            self._declared.append(
                s.declare_queryable(f"{p}/cmd/{name}", self._zenoh_callback(self._on_query, name))
            )
        self._declared.append(s.declare_queryable(f"{p}/cmd/**", self._zenoh_callback(self._on_query, None)))
        self._declared.append(s.declare_queryable(f"{p}/status", self._zenoh_callback(self._on_status_query)))
        # A token per bridge: two on one prefix are told apart here, where
        # `<p>/alive` tokens with the same key are merged by a router.
        self._bridge_token = s.liveliness().declare_token(f"{p}/bridges/{self.zid}")
        self._start_window_until = time.monotonic() + START_WINDOW
        self._had_links = self._zenoh_links() > 0
        self._declared.append(
            s.liveliness().declare_subscriber(
                f"{p}/bridges/*", self._zenoh_callback(self._on_bridge_token), history=True
            )
        )
        if cfg.ros2.enabled:
            from ..ros2.adapter import Ros2Adapter

            self.ros2 = Ros2Adapter(s, cfg.ros2, self.router, loop=self._loop)
            log.info("ROS 2 (rmw_zenoh): domain %d, node %s", cfg.ros2.domain_id, self.ros2.status().node)

        self._spawn(self._status_loop(), "status")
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
        self._status_dirty.set()

    async def _open_session(self, stop: asyncio.Event) -> zenoh.Session | None:
        """zenoh.open, retried while a client-mode bridge finds no router (a
        robot that boots before its router must come up when it does)."""
        conf = bridge_zenoh_config(self.cfg)
        self._zenoh_summary = _describe(conf)  # what Zenoh will use, a config file included
        said = False
        while True:
            try:
                self._session = await asyncio.to_thread(zenoh.open, conf)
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
        self.zenoh_connected = self._zenoh_links() > 0 or not self._expects_links()
        if not self.zenoh_connected:  # a peer whose connect endpoints are down: it keeps trying
            log.warning("no Zenoh link to %s yet; serving as soon as one answers", ", ".join(self.cfg.zenoh.connect))
        return self._session

    async def _check_prefix_free(self, s: zenoh.Session) -> None:
        replies = await get_replies(s, f"{self.prefix}/alive", timeout=ALIVE_CHECK_TIMEOUT, liveliness=True)
        if any(r.ok is not None for r in replies):
            raise PrefixInUse(
                f"another bridge already serves prefix {self.prefix!r} (its {self.prefix}/alive token is live); "
                "give this robot its own prefix with --prefix or MCU_BRIDGE_PREFIX"
            )

    def _expects_links(self) -> bool:
        z = self.cfg.zenoh
        return z.mode == "client" or bool(z.connect)

    def _zenoh_links(self) -> int:
        s = self._session
        if s is None:
            return 0
        try:
            return len(list(s.info.routers_zid())) + len(list(s.info.peers_zid()))
        except Exception:
            return 0

    def _zenoh_callback(self, handler, *args):
        loop = self._loop

        def callback(obj) -> None:
            # On a Zenoh thread: hand over and return at once.
            try:
                loop.call_soon_threadsafe(handler, *args, obj)
            except RuntimeError:
                pass  # the loop is closed: we are shutting down

        return callback

    def _spawn(self, coro, name: str) -> asyncio.Task:
        task = asyncio.create_task(coro, name=name)
        self._tasks.add(task)
        task.add_done_callback(self._task_done)
        return task

    def _task_done(self, task: asyncio.Task) -> None:
        self._tasks.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("task %s failed", task.get_name(), exc_info=task.exception())
            if task.get_name() in ("serial-link", "status") and self.fatal is None:
                # Half a daemon (alive token, no serial link or no status)
                # is worse than none: exit non-zero so systemd restarts it.
                self.fatal = task.exception()
                if self._stop is not None:
                    self._stop.set()

    async def _shutdown(self) -> None:
        log.info("shutting down")
        if self.router is not None:
            # First, before any await: from here on nothing that moves is
            # accepted or written, so the stop below is the last word.
            self.router.begin_close()
        if self.ros2 is not None:
            await self.ros2.close()  # no ROS command arrives any more
        if self.router is not None and self.link is not None and not self.cfg.read_only:
            await self._final_stop()
        for q in list(self._declared):
            with contextlib.suppress(Exception):
                q.undeclare()
        self._declared.clear()
        for task in list(self._queries):
            task.cancel()
        if self._queries:
            await asyncio.wait(self._queries, timeout=1.0)
        for token in (self._connected_token, self._alive_token, self._bridge_token):
            if token is not None:
                with contextlib.suppress(Exception):
                    token.undeclare()
        self._connected_token = self._alive_token = self._bridge_token = None
        if self.router is not None:
            self.router.close()
        if self.link is not None:
            await self.link.close()
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.wait(self._tasks, timeout=2.0)
        # Off the loop, bounded: a reply stuck on a congested querier must not
        # hold the shutdown (Zenoh closes that link in the end anyway).
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(asyncio.to_thread(self._put_pool.shutdown, wait=True, cancel_futures=True), 5.0)
        self._replies.close()
        if not await asyncio.to_thread(self._replies.join, 5.0):
            log.warning("a reply is still stuck on a congested querier; closing the session anyway")
        for pub in self._publishers.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._publishers.clear()
        if self._session is not None:
            with contextlib.suppress(Exception, asyncio.TimeoutError):
                await asyncio.wait_for(asyncio.to_thread(self._session.close), 3.0)
            self._session = None
        if self._sim is not None:
            with contextlib.suppress(Exception):
                await self._sim.stop()
            self._sim = None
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

    # --- serial side ------------------------------------------------------

    def _on_frames(self, frames: list, rx_ns: int) -> None:
        if not self._publishers:  # Zenoh not up yet: replies still reach the router
            for frame in frames:
                if type(frame) is not McuData:
                    self._on_reply_frame(frame)
            return
        ros2 = self.ros2
        for frame in frames:
            key = FRAME_KEY[type(frame)]
            payload = self._encoder.encode(frame)
            seq = self._seq.get(key, 0) + 1
            self._seq[key] = seq
            pub = self._publishers[key]
            att = _attachment(seq, rx_ns)
            if key in self._blocking:
                if self._pool_pending >= MAX_PENDING_PUTS:
                    # A subscriber that blocks "block" puts for good must not
                    # make the bridge's memory grow: beyond the bound, drop.
                    self.publishes_dropped += 1
                    continue
                self._pool_pending += 1
                self._put_pool.submit(self._put_pooled, pub, payload, att)
            else:
                self._put(pub, payload, att)
            self.frames_published += 1
            if ros2 is not None and key == "data":
                ros2.on_data(frame, rx_ns)  # after the native put: its latency stays as it was
            if key != "data":
                self._on_reply_frame(frame)
        if self.stalled:
            self.stalled = False
            self._status_dirty.set()

    def _on_reply_frame(self, frame) -> None:
        self.router.on_frame(frame)
        if isinstance(frame, McuSerialNumber) and frame.serial_number != self.serial_number:
            self.serial_number = frame.serial_number
            self._status_dirty.set()

    def _put_pooled(self, pub, payload: bytes, attachment: bytes) -> None:
        try:
            self._put(pub, payload, attachment)
        finally:
            self._loop.call_soon_threadsafe(self._put_done)

    def _put_done(self) -> None:
        self._pool_pending -= 1

    def _put(self, pub, payload: bytes, attachment: bytes) -> None:
        try:
            pub.put(payload, attachment=attachment)
        except Exception as e:  # a closing session must not kill the reader
            log.debug("put failed: %s", e)

    def _on_link_state(self, up: bool) -> None:
        s = self._session
        if up:
            self.router.on_link_up()
            if s is not None and self._alive_token is not None and self._connected_token is None:
                self._connected_token = s.liveliness().declare_token(f"{self.prefix}/connected")
            self._spawn(self._after_connect(), "after-connect")
        else:
            if self._connected_token is not None:
                with contextlib.suppress(Exception):
                    self._connected_token.undeclare()
                self._connected_token = None
            self._rate.reset()
        self._status_dirty.set()

    async def _after_connect(self) -> None:
        router = self.router
        # The serial number is published: ask once the Zenoh side is up.
        await self.ready.wait()
        if self.cfg.reset_transform_on_connect:
            with contextlib.suppress(RequestError):
                # An operator setting, not a user command: read-only does not apply.
                await router._write(ResetTransform())
        try:
            await router.execute(GetSerialNumber())
        except RequestError as e:
            log.warning("no serial number after connect: %s", e.message)

    # --- queries ----------------------------------------------------------

    def _on_query(self, name: str | None, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        prefix = f"{self.prefix}/cmd/"
        exact = not any(c in key for c in "*$")
        if name is None:
            # The catch-all answers only what no command queryable will.
            tail = key[len(prefix) :] if key.startswith(prefix) else key
            if exact and tail in COMMANDS:
                _finish(query)
                return
            if exact:
                err = RequestError("invalid_request", f"unknown command {tail!r} (known: {', '.join(COMMANDS)})")
            else:
                err = RequestError("invalid_request", f"wildcard selector {key!r}: name exactly one command")
            self.invalid_requests += 1
            self._reply_err(query, err)
            return
        if not exact:
            _finish(query)  # a wildcard must never fire every command; the catch-all answers it
            return
        try:
            payload = query.payload.to_bytes() if query.payload is not None else None
            params = dict(query.parameters) if not query.parameters.is_empty() else None
            cmd = parse_request(name, payload, params)
        except RequestError as err:
            self.invalid_requests += 1
            self._reply_err(query, err)
            return
        if self._replies.pending >= MAX_PENDING_REPLIES:
            # Replies are stuck behind congested queriers: answering this one
            # would only queue more. Dropped unanswered, its querier times out.
            self.replies_dropped += 1
            _finish(query)
            return
        if len(self._queries) + self._replies.pending >= MAX_QUERIES_IN_FLIGHT:
            self.queries_busy += 1
            self._reply_err(query, RequestError("busy", f"{name}: {MAX_QUERIES_IN_FLIGHT} commands already in flight; retry later"))
            return
        try:
            # Most commands are written right here (the writer idle): no task
            # and no extra loop iteration before the bytes leave.
            fut = self.router.start(cmd)
        except RequestError as err:
            self._reply_err(query, err)
            return
        except Exception as e:
            log.exception("%s failed", name)
            self._reply_err(query, RequestError("internal", f"{name}: {type(e).__name__}: {e}"))
            return
        if fut is None:
            self._reply(query, OK_JSON)
            return
        self._queries.add(fut)
        fut.add_done_callback(functools.partial(self._query_done, query, cmd))

    def _query_done(self, query: zenoh.Query, cmd, fut: asyncio.Future) -> None:
        self._queries.discard(fut)
        if fut.cancelled():  # the shutdown cancels what is still in flight
            self._reply_err(query, RequestError("shutting_down", f"{cmd.name}: the bridge is shutting down"))
            return
        err = fut.exception()
        if err is None:
            result = fut.result()
            self._reply(query, OK_JSON if result is None else self._encoder.encode(result))
        elif isinstance(err, RequestError):
            self._reply_err(query, err)
        else:
            log.error("%s failed", cmd.name, exc_info=err)
            self._reply_err(query, RequestError("internal", f"{cmd.name}: {type(err).__name__}: {err}"))

    def _reply(self, query: zenoh.Query, payload: bytes) -> None:
        self._submit_reply(_send_reply, query, payload)

    def _reply_err(self, query: zenoh.Query, err: RequestError) -> None:
        self._submit_reply(_send_reply_err, query, err.to_json())

    def _submit_reply(self, fn, query, body: bytes) -> None:
        # Off the loop: a congested querier must not stall the serial side.
        # Counted until sent, so replies stuck behind one count as in flight.
        self._replies.submit(fn, query, body)

    def _on_status_query(self, query: zenoh.Query) -> None:
        # On its own key, not a fleet query's `*/status`: the reply says which
        # robot it is, and an access-control policy can allow it by prefix.
        key = f"{self.prefix}/status"
        self._submit_reply(lambda q, body: _send_reply(q, body, key), query, self._encoder.encode(self.status()))

    def _on_bridge_token(self, sample: zenoh.Sample) -> None:
        zid = str(sample.key_expr).rsplit("/", 1)[-1]
        if zid == self.zid:
            return
        if sample.kind == zenoh.SampleKind.DELETE:
            if zid in self._others:
                self._others.discard(zid)
                log.warning("the other bridge on prefix %r (zid %s) is gone", self.prefix, zid)
                self._status_dirty.set()
            return
        if zid in self._others:
            return
        self._others.add(zid)
        self._status_dirty.set()
        self._watch_zenoh_links()  # a link the status loop has not polled yet still opens the start window
        if time.monotonic() < self._start_window_until and self.zid > zid:
            # Two bridges that started together (or met as soon as their
            # router came up): the larger zid gives way, so exactly one
            # keeps the prefix, and stops its own robot on the way out.
            log.error("another bridge (zid %s) serves prefix %r too: giving way", zid, self.prefix)
            if self.fatal is None:
                self.fatal = PrefixInUse(
                    f"another bridge (zid {zid}) serves prefix {self.prefix!r}; "
                    "give this robot its own prefix with --prefix or MCU_BRIDGE_PREFIX"
                )
                self._stop.set()
            return
        log.error(
            "another bridge (zid %s) serves prefix %r too: commands may reach both robots; "
            "give each robot its own prefix", zid, self.prefix,
        )

    def conflicts(self) -> list[str]:
        return sorted(self._others)

    # --- status -----------------------------------------------------------

    def status(self) -> BridgeStatus:
        link, router = self.link, self.router
        now = time.monotonic()
        dec = link.decoder if link else None
        age = None
        if link and link.last_frame_time is not None:
            age = round(now - link.last_frame_time, 3)
        return BridgeStatus(
            state="connected" if link and link.connected else "disconnected",
            port=self.port,
            device=link.device if link else None,
            serial_number=self.serial_number,
            firmware_revision=dec.revision if dec else None,
            frames=dict(dec.frames) if dec else {},
            bytes_discarded=dec.bytes_discarded if dec else 0,
            resyncs=dec.resyncs if dec else 0,
            data_rate_hz=round(self._rate.rate(), 1),
            reconnects=link.reconnects if link else 0,
            watchdog_stops=router.watchdog_stops if router else 0,
            watchdog_armed=router.watchdog_armed if router else False,
            uptime_s=round(now - self.started, 3),
            last_frame_age_s=age,
            stalled=self.stalled,
            read_only=self.cfg.read_only,
            motion_timeout=self.cfg.motion_timeout,
            commands_ok=dict(router.commands_ok) if router else {},
            commands_failed=dict(router.commands_failed) if router else {},
            invalid_requests=self.invalid_requests,
            gets_retried=router.gets_retried if router else 0,
            frames_published=self.frames_published,
            publishes_dropped=self.publishes_dropped,
            last_error=link.last_error if link else None,
            zid=self.zid,
            conflict=self.conflicts(),
            zenoh_connected=self.zenoh_connected,
            closing=router.closing if router else False,
            motion_refused=router.motion_refused if router else 0,
            queries_busy=self.queries_busy,
            replies_dropped=self.replies_dropped,
            tasks=len(asyncio.all_tasks()),
            open_fds=_open_fds(),
            prefix=self.prefix,
            version=__version__,
            ros2=self.ros2.status() if self.ros2 is not None else None,
        )

    def _watch_zenoh_links(self) -> None:
        up = self._zenoh_links() > 0
        if up and not self._had_links:
            # The first link after a start without one: another bridge on
            # the prefix may only become visible now, so the start's rule
            # (one bridge per prefix) holds a little longer.
            self._had_links = True
            self._start_window_until = time.monotonic() + START_WINDOW
        if not self._expects_links():
            return  # a listening peer may serve clients alone: no link is not an error
        if up != self.zenoh_connected:
            self.zenoh_connected = up
            if up:
                log.info("Zenoh router reachable again: serving")
            else:
                log.warning("lost every Zenoh router/peer link; Zenoh keeps retrying (the serial link is unaffected)")
            self._status_dirty.set()

    async def _status_loop(self) -> None:
        """Publish on change, and at least every `status_interval` seconds.

        It sleeps until the next moment something can change without an
        event telling it (the periodic publication, the link counting as
        stalled, a Zenoh link to poll), not on a fixed tick: idle, a bridge
        with no Zenoh links to watch wakes once per interval."""
        interval = self.cfg.status_interval
        # Zenoh links come and go without an event in the Python API: poll
        # them where links are expected. (The start window that the first
        # link opens is also checked when another bridge's token arrives.)
        poll = min(0.25, interval) if self._expects_links() else None
        dirty = self._status_dirty
        last_pub = 0.0
        while True:
            now = time.monotonic()
            wake = last_pub + interval
            if poll is not None:
                wake = min(wake, now + poll)
            link = self.link
            if link is not None and link.connected and not self.stalled:
                last = link.last_frame_time or link.connected_since
                if last is not None:
                    wake = min(wake, last + STALL_AFTER + 0.01)  # just past it: no early, empty wake-up
            if not dirty.is_set() and wake > now:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(wake - now):
                        await dirty.wait()
            now = time.monotonic()
            if link is not None:
                self._rate.sample(now, link.decoder.frames["D"])
                last = link.last_frame_time or link.connected_since
                stalled = bool(link.connected and last is not None and now - last > STALL_AFTER)
                if stalled != self.stalled:
                    self.stalled = stalled
                    dirty.set()
            self._watch_zenoh_links()
            if dirty.is_set() or now - last_pub >= interval:
                dirty.clear()
                last_pub = now
                pub = self._publishers.get("status")
                if pub is not None:
                    self._put(pub, self._encoder.encode(self.status()), _attachment(0, time.time_ns()))
