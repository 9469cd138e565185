"""`mcu-bridge watch`: JSON lines, or a live view of the robot on a terminal.

JSON lines carry the key, the value, and the attachment's `seq` and `rx_ns`;
liveliness keys (`alive`, `connected`) print their put and delete events.
The live view says when the bridge is gone or has no MCU, and fits the
terminal. Screens are built by pure functions (`render`, `render_status`,
`live_screen`, `fit`); the loops around them only collect samples.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import sys
import time

from ..common.zenoh_async import Subscription
from ..protocol import McuData, decode_frame_json

#: Keys below the prefix, for `watch --help`.
KEYS = {
    "data": "McuData telemetry, 100 Hz",
    "serial_number": "McuSerialNumber, after each get_serial_number",
    "pid": "McuPid, after each get_pid",
    "mag_calibration": "McuMagCalibrationData, after each get_mag_calibration",
    "status": "the bridge status, on change and at least every second",
    "alive": "liveliness: put while the bridge runs, delete when it stops",
    "connected": "liveliness: put while the serial link is up",
    "**": "everything (the default)",
}
#: Without a status for this long (the bridge sends one every second), it is gone.
GONE_AFTER = 1.8


def keys_help() -> str:
    return "keys (below the prefix):\n" + "\n".join(f"  {k:<16} {v}" for k, v in KEYS.items())


def attachment_fields(sample) -> dict:
    """`seq` and `rx_ns` of a bridge sample's attachment ({} when absent)."""
    att = getattr(sample, "attachment", None)
    if att is None:
        return {}
    try:
        doc = json.loads(att.to_bytes())
    except (ValueError, UnicodeDecodeError):
        return {}
    return {k: doc[k] for k in ("seq", "rx_ns") if isinstance(doc, dict) and k in doc}


def sample_line(sample, *, liveliness: bool = False) -> dict:
    import zenoh

    key = str(sample.key_expr)
    if liveliness or sample.kind == zenoh.SampleKind.DELETE:
        return {"key": key, "event": "put" if sample.kind == zenoh.SampleKind.PUT else "delete"}
    line = {"key": key, "value": _value(sample.payload.to_bytes())}
    line.update(attachment_fields(sample))
    return line


def terminal_size() -> os.terminal_size:
    """The real size of the terminal on stdout (a stale $COLUMNS must not win)."""
    try:
        return os.get_terminal_size(sys.stdout.fileno())
    except (OSError, ValueError):
        return shutil.get_terminal_size()


def fit(screen: str, columns: int, rows: int) -> str:
    """The screen cut to the terminal: no line wraps, nothing scrolls away."""
    lines = screen.split("\n")
    if rows > 0 and len(lines) > rows:
        lines = lines[: max(rows - 1, 1)] + ["..."[: max(columns, 0)]]
    return "\n".join(line[:columns] for line in lines)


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


def render_status(status: dict) -> str:
    """The status document as aligned `name  value` lines."""
    width = max((len(k) for k in status), default=0)
    lines = []
    for k, v in status.items():
        text = json.dumps(v) if isinstance(v, (dict, list)) else ("null" if v is None else str(v))
        lines.append(f"{k:<{width}}  {text}")
    return "\n".join(lines)


def live_screen(
    prefix: str,
    key: str,
    data: McuData | None,
    status: dict | None,
    rate: float,
    *,
    gone: str | None = None,
    data_age: float | None = None,
) -> str:
    """The whole live view for `key` ("data" or "status")."""
    if gone:
        return f"mcu-bridge watch {prefix}\n\nbridge gone: {gone}\nwaiting for it to come back (Ctrl-C ends)"
    if key == "status":
        if status is None:
            return f"mcu-bridge watch {prefix}/status\n\nwaiting for the bridge's status..."
        return f"mcu-bridge watch {prefix}/status\n\n" + render_status(status)
    if data is None or (data_age is not None and data_age > 1.0):
        lines = [f"mcu-bridge watch {prefix}", ""]
        lines.append("waiting for data..." if data is None else f"no data for {data_age:.1f} s")
        if status is not None:
            lines.append(
                f"bridge {status.get('state')}, port {status.get('device') or status.get('port')}"
                + (", stalled (the port is open but the MCU sends nothing)" if status.get("stalled") else "")
            )
            if status.get("last_error"):
                lines.append(f"last error: {status['last_error']}")
        else:
            lines.append("no status from a bridge yet (is it running with this prefix?)")
        return "\n".join(lines)
    return render(data, status, rate)


async def watch(
    client,
    key: str,
    *,
    count: int = 0,
    live: bool = False,
    stop: asyncio.Event | None = None,
    timeout: float | None = None,
) -> int:
    """Print samples under `<prefix>/<key>` until `count` samples, `stop`, or
    `timeout` seconds without a sample (exit code 1)."""
    stop = stop or asyncio.Event()
    if live:
        return await _live(client, key, stop, count)
    seen = 0
    out = sys.stdout
    selector = f"{client.prefix}/{key}"
    with Subscription(client.session, selector) as sub, Subscription(client.session, selector, liveliness=True) as live_sub:
        queue: asyncio.Queue = asyncio.Queue()

        async def pump(s, liveliness: bool):
            async for sample in s:
                queue.put_nowait((sample, liveliness))

        pumps = [asyncio.create_task(pump(sub, False)), asyncio.create_task(pump(live_sub, True))]
        try:
            last = time.monotonic()
            while not stop.is_set():
                try:
                    sample, liveliness = await asyncio.wait_for(queue.get(), 0.2)
                except asyncio.TimeoutError:
                    if timeout is not None and time.monotonic() - last >= timeout:
                        why = await _why_silent(client)
                        print(f"mcu-bridge watch: nothing under {selector} for {timeout:g} s ({why})", file=sys.stderr)
                        return 1
                    continue
                last = time.monotonic()
                out.write(json.dumps(sample_line(sample, liveliness=liveliness)) + "\n")
                out.flush()
                seen += 1
                if count and seen >= count:
                    break
        finally:
            for t in pumps:
                t.cancel()
    return 0


async def _why_silent(client) -> str:
    """Why nothing came: a bridge that answers its status query but has no
    MCU says so with its last error; no answer means no bridge at all."""
    try:
        status = await asyncio.wait_for(client.status(), min(client.timeout, 2.0))
    except Exception:  # no reply, unreachable, a timeout: no bridge to ask
        return f"is a bridge running with prefix {client.prefix!r}?"
    return silent_reason(client.prefix, status.state, status.last_error)


def silent_reason(prefix: str, state: str, last_error: str | None) -> str:
    if state == "connected":
        return f"the bridge {prefix!r} is connected to its MCU, but published nothing there"
    error = f": {last_error}" if last_error else ""
    return f"the bridge {prefix!r} is running but has no MCU{error}"


async def _live(client, key: str, stop: asyncio.Event, count: int = 0) -> int:
    import zenoh

    latest: McuData | None = None
    latest_at: float | None = None
    status: dict | None = None
    status_at: float | None = None
    alive: bool | None = None
    seen = 0
    frames = 0
    t0 = time.monotonic()
    rate = 0.0
    p = client.prefix
    with Subscription(client.session, f"{p}/data", maxlen=10) as data_sub, Subscription(
        client.session, f"{p}/status", maxlen=2
    ) as status_sub, Subscription(client.session, f"{p}/alive", liveliness=True) as alive_sub:

        async def read_status():
            nonlocal status, status_at, seen
            async for s in status_sub:
                status, status_at = _value(s.payload.to_bytes()), time.monotonic()
                if key == "status":
                    seen += 1

        async def read_alive():
            nonlocal alive
            async for s in alive_sub:
                alive = s.kind == zenoh.SampleKind.PUT

        tasks = [asyncio.create_task(read_status()), asyncio.create_task(read_alive())]
        try:
            while not stop.is_set():
                deadline = time.monotonic() + 0.1
                while (left := deadline - time.monotonic()) > 0:
                    try:
                        sample = await data_sub.next(left)
                    except asyncio.TimeoutError:
                        break
                    latest, latest_at = decode_frame_json(sample.payload.to_bytes(), McuData), time.monotonic()
                    frames += 1
                    if key == "data":
                        seen += 1
                now = time.monotonic()
                if now - t0 >= 1.0:
                    rate, frames, t0 = frames / (now - t0), 0, now
                gone = None
                if alive is False:
                    gone = "its alive token was withdrawn (the bridge stopped)"
                elif status_at is not None and now - status_at > GONE_AFTER:
                    gone = f"no status for {now - status_at:.1f} s"
                screen = live_screen(
                    p, key, latest, status, rate, gone=gone, data_age=None if latest_at is None else now - latest_at
                )
                size = terminal_size()
                sys.stdout.write("\x1b[H\x1b[2J" + fit(screen, size.columns, size.lines - 1) + "\n")
                sys.stdout.flush()
                if count and seen >= count:
                    break
        finally:
            for t in tasks:
                t.cancel()
    return 0


# --- the subcommand ---------------------------------------------------------


def add_parser(sub) -> None:
    from ..client.settings import positive_seconds
    from .common import add_client_arguments, positive_int

    p = sub.add_parser(
        "watch",
        help="print what the bridge publishes",
        description="Print samples as JSON lines {key, value, seq, rx_ns} (liveliness keys: {key, event}), "
        "or a live view of the robot on a terminal.",
        epilog=keys_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("key", nargs="?", default="**", help="key below the prefix (default: everything; listed below)")
    p.add_argument("--count", type=positive_int, default=0, help="exit after this many samples (default: never)")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--live", dest="live", action="store_const", const=True, default=None,
                      help="live view (data or status; the default on a terminal without --count)")
    live.add_argument("--json", dest="live", action="store_const", const=False, help="JSON lines even on a terminal")
    add_client_arguments(p, timeout=False)
    p.add_argument(
        "--timeout",
        type=positive_seconds,
        default=None,
        metavar="SECONDS",
        help="exit 1 after this long without a sample (default: 5 with --count, else wait)",
    )
    p.set_defaults(func=cmd_watch)


def cmd_watch(args: argparse.Namespace) -> int:
    from .common import client_of, install_stop, run_client

    if args.live and args.key not in ("data", "status"):
        print(f"mcu-bridge watch: --live shows data or status, not {args.key!r} (JSON lines: --json)", file=sys.stderr)
        return 2
    timeout = args.timeout
    if timeout is None and args.count:
        timeout = 5.0  # waiting for samples that never come is a failure, not a hang

    async def main() -> int:
        async with client_of(args) as client:
            stop = asyncio.Event()
            install_stop(stop)
            # A terminal gets the live view, unless a count was asked for:
            # N samples are N JSON lines (`--live` still gives the view).
            live = args.live if args.live is not None else (
                sys.stdout.isatty() and args.key in ("data", "status") and not args.count)
            return await watch(client, args.key, count=args.count, live=live, stop=stop, timeout=timeout)

    return run_client(main)
