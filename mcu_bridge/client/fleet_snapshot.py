"""A fleet's picture for its front ends (the exporter's metrics, the
dashboard's fleet page): the latest status and telemetry payload of every
bridge under a key pattern, and whether the bridge is still there.

Zenoh callbacks write it (`token`, `status`, `data`: a dictionary lookup
and two assignments under a lock, nothing decoded; `discovery.FleetWatch`
is that shell); a reader (a scrape, a page's redraw) reads it (`views`)
and decodes only what it shows. Who is up follows two events, not polling:

- the `<p>/alive` liveliness token: its put makes a bridge up, its delete
  (a clean exit, or Zenoh losing the bridge's session) makes it go away at
  once;
- a status timeout: a bridge whose token is live but that has published no
  status for `status_timeout` seconds (it publishes one at least every
  second) has gone away too, at the moment its last status turned stale.

A bridge that went away keeps only `up = 0` for `forget` seconds (so an
alert on it can fire), then it is dropped (with `forget` 0, at once); what
it said goes at once.
One whose token stays live without a status (hung) stays `up = 0`.
Pure: no Zenoh import, and the clock is a parameter.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

#: Seconds without a status after which a bridge counts as gone (it
#: publishes one at least every second).
STATUS_TIMEOUT = 3.0
#: Seconds a bridge that went away stays as `up 0` before it is dropped.
DEFAULT_FORGET = 600.0


@dataclass(slots=True)
class _Robot:
    alive: bool = False
    ever_alive: bool = False
    #: Monotonic time of the last status (or of the token's put).
    heard: float = 0.0
    deleted_at: float | None = None
    #: The latest payloads, as Zenoh delivered them (undecoded).
    status: object | None = None
    data: object | None = None
    data_at: float = 0.0


@dataclass(frozen=True, slots=True)
class RobotView:
    """One bridge at scrape time. `status` and `data` are the latest
    payloads (objects with `to_bytes()`), None when gone or stale."""

    prefix: str
    up: bool
    status: object | None = None
    data: object | None = None


class FleetSnapshot:
    def __init__(
        self,
        *,
        status_timeout: float = STATUS_TIMEOUT,
        forget: float = DEFAULT_FORGET,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.status_timeout = status_timeout
        self.forget = forget
        self._clock = clock
        self._lock = threading.Lock()
        self._robots: dict[str, _Robot] = {}

    # --- written from Zenoh's threads ---------------------------------------

    def _robot(self, prefix: str) -> _Robot:
        r = self._robots.get(prefix)
        if r is None:
            r = self._robots[prefix] = _Robot()
        return r

    def token(self, prefix: str, alive: bool) -> None:
        now = self._clock()
        with self._lock:
            r = self._robot(prefix)
            if alive:
                r.alive = r.ever_alive = True
                r.heard = now
                r.deleted_at = None
            elif r.alive:
                r.alive = False
                r.deleted_at = now
                # What it said is not its state any more; a bridge that comes
                # back under this prefix starts from its own first status.
                r.status = r.data = None

    def status(self, prefix: str, payload: object) -> None:
        now = self._clock()
        with self._lock:
            r = self._robot(prefix)
            r.heard = now
            r.status = payload

    def data(self, prefix: str, payload: object) -> None:
        now = self._clock()
        with self._lock:
            r = self._robot(prefix)
            r.data = payload
            r.data_at = now

    # --- read by a scrape or a page ------------------------------------------

    def alive(self, prefix: str) -> bool:
        """The bridge's `<p>/alive` token is live (hung or not)."""
        with self._lock:
            r = self._robots.get(prefix)
            return r is not None and r.alive

    def _gone_at(self, r: _Robot, now: float) -> float | None:
        if not r.alive:
            return r.deleted_at if r.deleted_at is not None else r.heard
        stale_at = r.heard + self.status_timeout
        return stale_at if now >= stale_at else None

    def views(self) -> list[RobotView]:
        """Every bridge to report, sorted by prefix; drops the forgotten."""
        now = self._clock()
        out: list[RobotView] = []
        with self._lock:
            for prefix in sorted(self._robots):
                r = self._robots[prefix]
                if not r.ever_alive:
                    # Samples under the pattern but no token (yet): a
                    # bridge starting, or a stray publisher. Not reported.
                    if now - max(r.heard, r.data_at) >= self.status_timeout:
                        del self._robots[prefix]
                    continue
                gone_at = self._gone_at(r, now)
                if gone_at is None:
                    fresh = r.data if now - r.data_at < self.status_timeout else None
                    out.append(RobotView(prefix, True, r.status, fresh))
                elif r.alive or now - gone_at < self.forget:
                    # A live token with no status is a hung bridge: it stays
                    # `up 0` for as long as Zenoh holds its token.
                    out.append(RobotView(prefix, False))
                else:
                    del self._robots[prefix]
        return out

    def prune(self) -> None:
        """Drops what `views()` drops, for a snapshot that nobody reads for a
        while (a dashboard with no fleet tab open): robots that came and went
        meanwhile must not pile up until someone looks."""
        self.views()
