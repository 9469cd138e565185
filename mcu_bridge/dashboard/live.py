"""The dashboard's view of one robot: a Zenoh client of its bridge that keeps
the newest telemetry, the bridge's status and liveliness, and the plot
buffers. No UI in here; every page of the dashboard reads the same RobotLink.

Every McuData sample goes into the buffers (100 Hz, 10 s of history); the
pages only thin them when they draw.

The 100 Hz telemetry is not handed to the loop sample by sample: Zenoh
keeps it in a ring (the oldest dropped first, which the sequence numbers
count as lost) and the loop takes what has come every POLL_S, and before
every look at the state. That is one loop wake-up per poll instead of one
per sample, and no Python on Zenoh's thread per sample: most of an idle
dashboard's CPU went there.

How old the status is is measured from when it reached this process (on
Zenoh's thread), and the data counts as arrived once the loop takes it,
which each state() does first: a busy machine delays the page, but the
robot is not "stalled" for that."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

import msgspec
import zenoh

from ..client import McuClient
from ..common.status import BridgeStatus
from ..common.zenoh_async import Subscription
from ..protocol import McuData, McuMagCalibrationData, McuPid, McuSerialNumber, decode_frame_json
from .analysis import RingBuffer

log = logging.getLogger("mcu_bridge.dashboard")

#: Seconds of history in the live plots, and the telemetry rate they are sized for.
HISTORY_S = 10.0
RATE_HZ = 100
#: No McuData for this long while the link is up: the data is "stalled".
DATA_STALE_S = 0.5
#: No status publication for this long (the bridge sends one at least every
#: second): the bridge is gone even if no liveliness change arrived.
STATUS_STALE_S = 1.8
#: From the start, how long the link may still be "connecting" (waiting for
#: the bridge's status, its tokens and its data) before what it sees is
#: shown as it is: "disconnected" for a bridge that has not answered.
CONNECT_TIMEOUT_S = 5.0
#: How often the loop takes the telemetry that has come (a page's refresh
#: takes it too, before it draws).
POLL_S = 0.05
#: Telemetry samples Zenoh keeps for the loop: 20 s at 100 Hz.
DATA_RING = 2000


@dataclass(frozen=True)
class BridgeState:
    """What the header shows. `state` is "connected", "stalled" or
    "disconnected" ("connecting" before the first word from the bridge);
    `detail` says why in words."""

    state: str
    detail: str
    live: bool  # True only when the numbers on the page are current


def bridge_state(
    *, alive: bool, connected: bool, status: BridgeStatus | None, status_age: float | None, data_age: float | None
) -> BridgeState:
    if not alive or status is None or status_age is None or status_age > STATUS_STALE_S:
        return BridgeState("disconnected", "no bridge answers on this prefix", False)
    if status.state != "connected" or not connected:
        return BridgeState("disconnected", f"bridge up, serial link down ({status.last_error or 'no port'})", False)
    if status.stalled or data_age is None or data_age > DATA_STALE_S:
        return BridgeState("stalled", "serial link up, but no telemetry arrives", False)
    return BridgeState("connected", "live", True)


CONNECTING = BridgeState("connecting", "waiting for the bridge's first status", False)
CONNECTING_DATA = BridgeState("connecting", "bridge up, waiting for its data", False)


class _StampedSubscription(Subscription):
    """A Subscription that also notes when its newest sample arrived, on
    Zenoh's thread (a float stored there; read on the loop)."""

    def __init__(self, *args, **kwargs) -> None:
        self.arrived: float | None = None  # time.monotonic()
        super().__init__(*args, **kwargs)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self.arrived = time.monotonic()
        super()._on_sample(sample)


class _PolledSubscription:
    """A key's samples kept by Zenoh in a ring of `capacity` and taken by
    the loop with take(): nothing runs on Zenoh's thread per sample."""

    def __init__(self, session: zenoh.Session, key: str, capacity: int) -> None:
        self._sub: zenoh.Subscriber | None = session.declare_subscriber(key, zenoh.handlers.RingChannel(capacity))
        self.arrived: float | None = None  # time.monotonic() of the last take() that found a sample

    def take(self) -> list[zenoh.Sample]:
        samples = []
        sub = self._sub
        if sub is not None:
            while (sample := sub.try_recv()) is not None:
                samples.append(sample)
        if samples:
            self.arrived = time.monotonic()
        return samples

    def close(self) -> None:
        sub, self._sub = self._sub, None
        if sub is not None:
            with contextlib.suppress(Exception):
                sub.undeclare()


async def open_retrying(client: McuClient, failed: Callable[[str], None]) -> None:
    """Open the client's Zenoh session; while no endpoint answers, tell
    `failed` why in a few words and try again every second."""
    while True:
        try:
            await client.open()
            return
        except Exception as e:  # zenoh.ZError, McuError "unreachable": nothing listens at the endpoint yet
            failed(f"{type(e).__name__}: {str(e).split(' at ')[0]}")
            await asyncio.sleep(1.0)


def _newest(*times: float | None) -> float | None:
    return max((t for t in times if t is not None), default=None)


class RobotLink:
    """Subscriptions to one bridge's key space, plus its McuClient for commands."""

    def __init__(self, client: McuClient) -> None:
        self.client = client
        self.prefix = client.prefix
        cap = int(HISTORY_S * RATE_HZ * 1.2)  # headroom for a faster MCU clock
        #: rx time (s), then target velocity of wheels 0..3, then actual of 0..3.
        self.wheels = RingBuffer(cap, 8)
        #: rx time (s), battery1 voltage, battery2 voltage.
        self.batteries = RingBuffer(cap, 2)
        self.data: McuData | None = None
        self.data_time: float | None = None  # time.monotonic() of the newest sample
        self.status: BridgeStatus | None = None
        self.status_time: float | None = None
        self.serial_number: str | None = None
        self.alive = False
        self.connected = False
        self._started = time.monotonic()  # of start(), or of this object until then
        self._settled = False  # past "connecting", for good
        #: Why there is no Zenoh session yet (None once it is open).
        self.session_error: str | None = "opening the Zenoh session"
        self.samples = 0
        self.samples_lost = 0  # gaps in the bridge's per-key sequence numbers
        self._last_seq: int | None = None
        #: Called with (rx time in s, McuData) for every sample (step test, magnetometer capture).
        self.listeners: list[Callable[[float, McuData], None]] = []
        self._subs: list[Subscription | _PolledSubscription] = []
        self._data_sub: _PolledSubscription | None = None
        self._arrivals: dict[str, _StampedSubscription | _PolledSubscription] = {}  # "data", "status", ...
        self._tasks: list[asyncio.Task] = []
        # NaN on the wire (the firmware divides by a zero dt now and then) is
        # null in the JSON: the frame is still a frame, not a stalled page.
        self._decode_data = functools.partial(decode_frame_json, type=McuData)
        self._decode_status = msgspec.json.Decoder(BridgeStatus).decode

    async def start(self) -> None:
        """Returns at once; the session is opened (and retried every second
        while no endpoint answers) in the background, so the page is up
        before the bridge and says what it waits for."""
        self._started = time.monotonic()
        self._tasks.append(asyncio.create_task(self._open(), name="dashboard open"))

    def _session_failed(self, why: str) -> None:
        self.session_error = why

    async def _open(self) -> None:
        await open_retrying(self.client, self._session_failed)
        self.session_error = None
        session = self.client.session
        p = self.prefix
        self._data_sub = _PolledSubscription(session, f"{p}/data", DATA_RING)
        self._subs.append(self._data_sub)
        self._arrivals["data"] = self._data_sub
        self._tasks.append(asyncio.create_task(self._poll_data(), name=f"dashboard {p}/data"))
        specs = [
            (f"{p}/status", False, self._on_status),
            (f"{p}/serial_number", False, self._on_serial),
            (f"{p}/alive", True, self._on_alive),
            (f"{p}/connected", True, self._on_connected),
        ]
        for key, liveliness, handler in specs:
            sub = _StampedSubscription(session, key, maxlen=2000, liveliness=liveliness)
            self._subs.append(sub)
            self._arrivals[key.rsplit("/", 1)[1]] = sub
            self._tasks.append(asyncio.create_task(self._pump(sub, handler), name=f"dashboard {key}"))
        self._tasks.append(asyncio.create_task(self._first_status(), name="dashboard first status"))

    async def close(self) -> None:
        for sub in self._subs:
            sub.close()
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(BaseException):
                await task
        await self.client.close()

    async def _pump(self, sub: Subscription, handler) -> None:
        async for sample in sub:
            try:
                handler(sample)
            except Exception:  # one bad payload must not end the subscription
                log.exception("dashboard: cannot handle a sample on %s", sample.key_expr)

    async def _poll_data(self) -> None:
        while True:
            self.take_data()
            await asyncio.sleep(POLL_S)

    def take_data(self) -> None:
        """Handle the telemetry that has come since the last take."""
        sub = self._data_sub
        if sub is None:
            return
        for sample in sub.take():
            try:
                self._on_data(sample)
            except Exception:  # one bad payload must not end the subscription
                log.exception("dashboard: cannot handle a sample on %s", sample.key_expr)

    async def _first_status(self) -> None:
        # The status is published every second; a query fills the header at once.
        with contextlib.suppress(Exception):
            status = await self.client.status()
            if self.status is None:
                self.status, self.status_time = status, time.monotonic()
                self.serial_number = self.serial_number or status.serial_number

    # --- handlers (on the loop) -------------------------------------------------------

    def _on_data(self, sample: zenoh.Sample) -> None:
        data = self._decode_data(sample.payload.to_bytes())
        now = time.monotonic()
        t = now
        att = sample.attachment
        if att is not None:
            meta = json.loads(att.to_bytes())
            seq = meta.get("seq")
            if isinstance(seq, int):
                if self._last_seq is not None and seq > self._last_seq + 1:
                    self.samples_lost += seq - self._last_seq - 1
                self._last_seq = seq
            rx_ns = meta.get("rx_ns")
            if isinstance(rx_ns, int):
                t = rx_ns / 1e9  # the bridge's receive time: true spacing of the samples
        self.data, self.data_time = data, now
        self.samples += 1
        self.wheels.append(t, (*data.motors_target_velocity, *data.motors_actual_velocity))
        self.batteries.append(t, (data.battery1.voltage, data.battery2.voltage))
        for listener in list(self.listeners):
            listener(t, data)

    def _on_status(self, sample: zenoh.Sample) -> None:
        self.status = self._decode_status(sample.payload.to_bytes())
        self.status_time = time.monotonic()
        if self.status.serial_number:
            self.serial_number = self.status.serial_number

    def _on_serial(self, sample: zenoh.Sample) -> None:
        self.serial_number = msgspec.json.decode(sample.payload.to_bytes(), type=McuSerialNumber).serial_number

    def _on_alive(self, sample: zenoh.Sample) -> None:
        self.alive = sample.kind == zenoh.SampleKind.PUT
        if not self.alive:
            self.status = None  # nothing the gone bridge said is current any more
            self.connected = False

    def _on_connected(self, sample: zenoh.Sample) -> None:
        self.connected = sample.kind == zenoh.SampleKind.PUT

    # --- for the pages ------------------------------------------------------------------

    def _arrived(self, name: str) -> float | None:
        sub = self._arrivals.get(name)
        return None if sub is None else sub.arrived

    def _connecting(self, verdict: BridgeState, now: float) -> bool:
        """Until the bridge has once been seen live (its status, its tokens,
        its data), for at most CONNECT_TIMEOUT_S from the start: the page
        says so rather than guess "disconnected" or "stalled" from a picture
        that is still filling in (a dashboard just started is itself slow
        for a moment). What the bridge says of itself ends it at once."""
        if verdict.live or now - self._started >= CONNECT_TIMEOUT_S:
            return False
        status = self.status
        # The bridge's own word: its serial link is down, or stalled.
        return not (status is not None and self.alive and (status.state != "connected" or status.stalled))

    def state(self, now: float | None = None) -> BridgeState:
        self.take_data()  # what has come counts: a late poll must not make it look old
        now = time.monotonic() if now is None else now
        verdict = self._verdict(now)
        if not self._settled:
            if self._connecting(verdict, now):
                return CONNECTING if self.status is None or not self.alive else CONNECTING_DATA
            self._settled = True
        return verdict

    def _verdict(self, now: float) -> BridgeState:
        if self.session_error is not None:
            return BridgeState("disconnected", f"cannot reach Zenoh, retrying: {self.session_error}", False)
        status_time = _newest(self.status_time, self._arrived("status"))
        data_time = None if self.data_time is None else _newest(self.data_time, self._arrived("data"))
        return bridge_state(
            alive=self.alive,
            connected=self.connected,
            status=self.status,
            status_age=None if status_time is None else now - status_time,
            data_age=None if data_time is None else now - data_time,
        )

    async def get_pid(self) -> McuPid:
        return await self.client.get_pid()

    async def get_mag_calibration(self) -> McuMagCalibrationData:
        return await self.client.get_mag_calibration()
