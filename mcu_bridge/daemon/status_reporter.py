"""StatusReporter: what the bridge says about itself on `<prefix>/status`.

It builds the `BridgeStatus` document from the bridge's parts and publishes
it on every change and at least every `status_interval` seconds. A stall
(no frame for STALL_AFTER) is the serial link's to tell: its reader thread
sees it begin and end (`SerialLink.quiet`, `on_quiet`), so nothing here
wakes up while frames stream, nor looks at each frame. The session's
Zenoh links coming and going it watches itself, since no event tells of
them.

Everyone else says "something changed" through `dirty`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time

import msgspec
import zenoh

from .. import __version__
from ..common.status import BridgeStatus, RateMeter
from .zenoh_glue import JSON, attachment, zenoh_links

# The bridge's parts log as the bridge: its log lines read as they always have.
log = logging.getLogger(__name__)

#: A connected link with no frame for this long is reported as stalled.
STALL_AFTER = 0.5


def _open_fds() -> int:
    try:
        return len(os.listdir("/proc/self/fd"))
    except OSError:  # not Linux
        return -1


class StatusReporter:
    def __init__(self, bridge) -> None:
        # The bridge it reports on: its parts (link, router, ROS 2 side) are
        # made at the start, so they are read from it when reported.
        self._bridge = bridge
        self._cfg = bridge.cfg
        z = bridge.cfg.zenoh
        self._expects_links = z.mode == "client" or bool(z.connect)
        #: Set by anyone whose change the status shows: it is published soon.
        self.dirty = asyncio.Event()
        self.rate = RateMeter()
        self.stalled = False
        self.zenoh_connected = False
        self._session: zenoh.Session | None = None
        self._publisher: zenoh.Publisher | None = None
        self._encoder = msgspec.json.Encoder()

    def watch_links(self, session: zenoh.Session) -> None:
        """Follow the links of the session just opened."""
        self._session = session
        self.zenoh_connected = zenoh_links(session) > 0 or not self._expects_links
        if not self.zenoh_connected:  # a peer whose connect endpoints are down: it keeps trying
            log.warning("no Zenoh link to %s yet; serving as soon as one answers", ", ".join(self._cfg.zenoh.connect))

    def declare(self, session: zenoh.Session, prefix: str) -> None:
        self._publisher = session.declare_publisher(f"{prefix}/status", encoding=JSON)

    def undeclare(self) -> None:
        if self._publisher is not None:
            with contextlib.suppress(Exception):
                self._publisher.undeclare()
            self._publisher = None

    def quiet_changed(self, quiet: bool) -> None:
        """The link's reader says a stall began (True) or ended: publish now."""
        self.dirty.set()

    def status(self) -> BridgeStatus:
        b = self._bridge
        link, router, frames, queries = b.link, b.router, b.publisher, b.server
        now = time.monotonic()
        dec = link.decoder if link else None
        age = None
        if link and link.last_frame_time is not None:
            age = round(now - link.last_frame_time, 3)
        return BridgeStatus(
            state="connected" if link and link.connected else "disconnected",
            port=b.port,
            device=link.device if link else None,
            serial_number=frames.serial_number,
            firmware_revision=dec.revision if dec else None,
            frames=dict(dec.frames) if dec else {},
            bytes_discarded=dec.bytes_discarded if dec else 0,
            resyncs=dec.resyncs if dec else 0,
            data_rate_hz=round(self.rate.rate(), 1),
            reconnects=link.reconnects if link else 0,
            watchdog_stops=router.watchdog_stops if router else 0,
            watchdog_armed=router.watchdog_armed if router else False,
            uptime_s=round(now - b.started, 3),
            last_frame_age_s=age,
            stalled=self.stalled,
            read_only=self._cfg.read_only,
            motion_timeout=self._cfg.motion_timeout,
            commands_ok=dict(router.commands_ok) if router else {},
            commands_failed=dict(router.commands_failed) if router else {},
            invalid_requests=queries.invalid_requests,
            gets_retried=router.gets_retried if router else 0,
            frames_published=frames.frames_published,
            publishes_dropped=frames.publishes_dropped,
            last_error=link.last_error if link else None,
            zid=b.zid,
            conflict=b.guard.conflicts(),
            zenoh_connected=self.zenoh_connected,
            closing=router.closing if router else False,
            motion_refused=router.motion_refused if router else 0,
            queries_busy=queries.queries_busy,
            replies_dropped=queries.replies_dropped,
            tasks=len(asyncio.all_tasks()),
            open_fds=_open_fds(),
            prefix=b.prefix,
            version=__version__,
            ros2=b.ros2.status() if b.ros2 is not None else None,
        )

    def poll_links(self) -> None:
        """Look at the session's Zenoh links now (no event tells of them)."""
        up = zenoh_links(self._session) > 0
        # The first link after a start without one reopens the start window.
        self._bridge.guard.note_links(up)
        if not self._expects_links:
            return  # a listening peer may serve clients alone: no link is not an error
        if up != self.zenoh_connected:
            self.zenoh_connected = up
            if up:
                log.info("Zenoh router reachable again: serving")
            else:
                log.warning("lost every Zenoh router/peer link; Zenoh keeps retrying (the serial link is unaffected)")
            self.dirty.set()

    async def run(self) -> None:
        """Publish on change, and at least every `status_interval` seconds.

        It sleeps until the next moment something can change without an
        event telling it (the periodic publication, a Zenoh link to poll),
        not on a fixed tick: idle or streaming, a bridge with no Zenoh
        links to watch wakes once per interval. A stall is an event: the
        link's reader tells it (`quiet_changed`), as it begins and ends."""
        interval = self._cfg.status_interval
        # Zenoh links come and go without an event in the Python API: poll
        # them where links are expected. (The start window that the first
        # link opens is also checked when another bridge's token arrives.)
        poll = min(0.25, interval) if self._expects_links else None
        dirty = self.dirty
        last_pub = 0.0
        while True:
            now = time.monotonic()
            wake = last_pub + interval
            if poll is not None:
                wake = min(wake, now + poll)
            link = self._bridge.link
            if not dirty.is_set() and wake > now:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(wake - now):
                        await dirty.wait()
            now = time.monotonic()
            if link is not None:
                self.rate.sample(now, link.decoder.frames["D"])
                stalled = link.quiet
                if stalled != self.stalled:
                    self.stalled = stalled
                    dirty.set()
            self.poll_links()
            if dirty.is_set() or now - last_pub >= interval:
                dirty.clear()
                last_pub = now
                if self._publisher is not None:
                    self._put(self._encoder.encode(self.status()), attachment(0, time.time_ns()))

    def _put(self, payload: bytes, att: bytes) -> None:
        try:
            self._publisher.put(payload, attachment=att)
        except Exception as e:  # a closing session must not end the status loop
            log.debug("put failed: %s", e)
