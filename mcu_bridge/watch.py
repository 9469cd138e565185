"""`mcu-bridge watch`: JSON lines, or a live view of the robot on a terminal."""

from __future__ import annotations

import asyncio
import json
import sys
import time

from .protocol import McuData, decode_frame_json
from .zenoh_async import Subscription


def _value(payload: bytes):
    try:
        return json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return payload.decode("utf-8", "replace")


def render(data: McuData, status: dict | None, rate: float) -> str:
    """One screen of the live view (plain text; the caller clears the terminal)."""
    t, v = data.transform, data.forward_kinematic

    def row(values, fmt="{:8.3f}"):
        return " ".join(fmt.format(x) for x in values)

    stops = [
        name
        for name, on in (
            ("SOFTWARE", data.software_emergency_stop_enabled),
            ("HARDWARE", data.hardware_emergency_stop_enabled),
            ("BATTERY LOW", data.battery_low_emergency_stop_enabled),
        )
        if on
    ]
    lines = [
        f"mcu-bridge watch   {rate:5.1f} Hz   tick {data.response_time} ms",
        "",
        f"pose      x {t.x:8.3f} m   y {t.y:8.3f} m   rot {t.rotation:8.3f} rad",
        f"velocity  x {v.x:8.3f} m/s y {v.y:8.3f} m/s rot {v.rotation:8.3f} rad/s",
        "",
        "wheel         0        1        2        3",
        f"target  {row(data.motors_target_velocity)}",
        f"desired {row(data.motors_desired_velocity)}",
        f"actual  {row(data.motors_actual_velocity)}",
        f"pwm     {row(data.motors_ccr, '{:8d}')}",
        "",
        f"battery1 {data.battery1.voltage:6.2f} V {data.battery1.current:6.2f} A   "
        f"battery2 {data.battery2.voltage:6.2f} V {data.battery2.current:6.2f} A",
        f"emergency stop: {', '.join(stops) if stops else 'none'}",
    ]
    if data.imu is not None:
        a, g = data.imu.accelerometer, data.imu.gyroscope
        lines.append(f"imu accel {a.x:7.3f} {a.y:7.3f} {a.z:7.3f}   gyro {g.x:7.3f} {g.y:7.3f} {g.z:7.3f}")
    if status:
        lines += [
            "",
            f"bridge {status.get('state')}  port {status.get('device') or status.get('port')}  "
            f"serial {status.get('serial_number')}  watchdog stops {status.get('watchdog_stops')}",
        ]
    return "\n".join(lines)


async def watch(client, key: str, *, count: int = 0, live: bool = False, stop: asyncio.Event | None = None) -> int:
    """Print samples under `<prefix>/<key>` until `count` samples, or `stop`."""
    stop = stop or asyncio.Event()
    if live:
        return await _live(client, stop)
    seen = 0
    out = sys.stdout
    with Subscription(client.session, f"{client.prefix}/{key}") as sub:
        while not stop.is_set():
            try:
                sample = await sub.next(0.2)
            except asyncio.TimeoutError:
                continue
            line = {"key": str(sample.key_expr), "value": _value(sample.payload.to_bytes())}
            out.write(json.dumps(line) + "\n")
            out.flush()
            seen += 1
            if count and seen >= count:
                break
    return 0


async def _live(client, stop: asyncio.Event) -> int:
    latest: McuData | None = None
    status: dict | None = None
    frames = 0
    t0 = time.monotonic()
    rate = 0.0
    with Subscription(client.session, f"{client.prefix}/data", maxlen=10) as data_sub, Subscription(
        client.session, f"{client.prefix}/status", maxlen=2
    ) as status_sub:

        async def read_status():
            nonlocal status
            async for s in status_sub:
                status = _value(s.payload.to_bytes())

        status_task = asyncio.create_task(read_status())
        try:
            while not stop.is_set():
                deadline = time.monotonic() + 0.1
                while (left := deadline - time.monotonic()) > 0:
                    try:
                        sample = await data_sub.next(left)
                    except asyncio.TimeoutError:
                        break
                    latest = decode_frame_json(sample.payload.to_bytes(), McuData)
                    frames += 1
                now = time.monotonic()
                if now - t0 >= 1.0:
                    rate, frames, t0 = frames / (now - t0), 0, now
                screen = render(latest, status, rate) if latest else "waiting for data..."
                sys.stdout.write("\x1b[H\x1b[2J" + screen + "\n")
                sys.stdout.flush()
        finally:
            status_task.cancel()
    return 0
