"""`mcu-bridge teleop`: drive the robot from the keyboard.

A terminal reports key presses, never releases: a held key arrives as the
terminal's auto-repeat (after a delay of about half a second, then some 30
times a second). So a key counts as held while it was last seen within
`HOLD` seconds, and while any is held `inverse_kinematics` goes out at
10 Hz, which keeps the bridge's motion watchdog satisfied; when none is, one
stop goes out. If this process dies, the repeats stop and the bridge's
watchdog stops the robot.

`KeyDecoder`, `Teleop` and `render` are pure; `run_teleop` is the shell
(raw terminal, Zenoh client, the 10 Hz loop). The terminal is restored on
every exit path but SIGKILL.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys
import time
from dataclasses import dataclass, field

#: Seconds a key counts as held after it was last seen (covers the auto-repeat delay).
HOLD = 0.6
#: Seconds between repeats of inverse_kinematics while a key is held.
PERIOD = 0.1
#: A lone ESC byte not followed by more within this time is the Esc key.
ESC_WAIT = 0.05
SPEED_STEP = 1.25
MAX_LINEAR = 2.0
MAX_ANGULAR = 6.0

_ARROWS = {b"A": "up", b"B": "down", b"C": "right", b"D": "left"}


class KeyDecoder:
    """Terminal bytes -> key names ("up", "w", "space", "esc", "ctrl-c", ...)."""

    def __init__(self) -> None:
        self._buf = b""

    def feed(self, data: bytes) -> list[str]:
        self._buf += data
        keys: list[str] = []
        buf = self._buf
        i = 0
        while i < len(buf):
            b = buf[i : i + 1]
            if b == b"\x1b":
                if i + 1 >= len(buf):
                    break  # maybe the start of an arrow: wait for more, or flush()
                if buf[i + 1 : i + 2] in (b"[", b"O"):
                    if i + 2 >= len(buf):
                        break
                    code = buf[i + 2 : i + 3]
                    keys.append(_ARROWS.get(code, "unknown"))
                    i += 3
                    continue
                keys.append("esc")
                i += 1
                continue
            if b == b"\x03":
                keys.append("ctrl-c")
            elif b == b" ":
                keys.append("space")
            elif b in (b"+", b"="):  # '=' is '+' without shift
                keys.append("+")
            elif b in (b"-", b"_"):
                keys.append("-")
            elif b.isalpha():
                keys.append(b.decode().lower())
            i += 1
        self._buf = buf[i:]
        return keys

    def flush(self) -> list[str]:
        """The pending bytes once no more came: a lone ESC is the Esc key."""
        keys = ["esc"] if self._buf.startswith(b"\x1b") else []
        self._buf = b""
        return keys


#: key -> (axis, direction). x forward, y left, rotation counter-clockwise.
MOTION_KEYS = {
    "up": ("x", 1), "w": ("x", 1),
    "down": ("x", -1), "s": ("x", -1),
    "left": ("y", 1), "a": ("y", 1),
    "right": ("y", -1), "d": ("y", -1),
    "q": ("rotation", 1),
    "e": ("rotation", -1),
}  # fmt: skip


@dataclass
class Teleop:
    linear: float = 0.2
    angular: float = 0.5
    #: axis -> (direction, time last seen)
    held: dict[str, tuple[int, float]] = field(default_factory=dict)
    quit: bool = False

    def press(self, key: str, now: float) -> None:
        if key in MOTION_KEYS:
            axis, direction = MOTION_KEYS[key]
            self.held[axis] = (direction, now)
        elif key == "space":
            self.held.clear()
        elif key == "+":
            self.linear = min(self.linear * SPEED_STEP, MAX_LINEAR)
            self.angular = min(self.angular * SPEED_STEP, MAX_ANGULAR)
        elif key == "-":
            self.linear /= SPEED_STEP
            self.angular /= SPEED_STEP
        elif key in ("esc", "ctrl-c"):
            self.held.clear()
            self.quit = True

    def command(self, now: float) -> tuple[float, float, float]:
        """(x, y, rotation) for this moment: the held axes at the current speeds."""
        for axis in [a for a, (_, seen) in self.held.items() if now - seen > HOLD]:
            del self.held[axis]
        x = self.held.get("x", (0, 0))[0] * self.linear
        y = self.held.get("y", (0, 0))[0] * self.linear
        rot = self.held.get("rotation", (0, 0))[0] * self.angular
        return (float(x), float(y), float(rot))


def render(state: Teleop, cmd: tuple[float, float, float], data, status: dict | None, message: str) -> str:
    """The teleop screen."""
    lines = [
        "mcu-bridge teleop",
        "",
        "  arrows / W A S D  move      Q / E  rotate      + / -  speed",
        "  space  stop                 Esc / Ctrl-C  stop and exit",
        "",
        f"speed    {state.linear:5.2f} m/s   {state.angular:5.2f} rad/s",
        f"command  x {cmd[0]:6.2f}  y {cmd[1]:6.2f}  rot {cmd[2]:6.2f}" + ("   (stopped)" if cmd == (0.0, 0.0, 0.0) else ""),
    ]
    if data is not None:
        t = data.transform
        lines.append(f"pose     x {t.x:7.3f} m  y {t.y:7.3f} m  rot {t.rotation:7.3f} rad")
        lines.append(f"battery  {data.battery1.voltage:5.2f} V  {data.battery2.voltage:5.2f} V")
        stops = [n for n, on in (("software", data.software_emergency_stop_enabled),
                                 ("hardware", data.hardware_emergency_stop_enabled),
                                 ("battery low", data.battery_low_emergency_stop_enabled)) if on]  # fmt: skip
        if stops:
            lines.append(f"EMERGENCY STOP: {', '.join(stops)}")
    else:
        lines.append("pose     (no data yet)")
    if status is not None:
        lines.append(f"bridge   {status.get('state')}" + (f", last error: {status['last_error']}" if status.get("last_error") else ""))
    if message:
        lines.append(message)
    return "\n".join(lines)


@contextlib.contextmanager
def raw_terminal(fd_in: int, out):
    """Keys arrive one by one, unechoed, Ctrl-C as a byte; the alternate
    screen; everything restored on the way out."""
    import termios

    saved = termios.tcgetattr(fd_in)
    mode = termios.tcgetattr(fd_in)
    mode[0] &= ~(termios.IXON | termios.ICRNL)  # iflag
    mode[3] &= ~(termios.ECHO | termios.ICANON | termios.ISIG | termios.IEXTEN)  # lflag
    mode[6][termios.VMIN] = 1
    mode[6][termios.VTIME] = 0
    try:
        termios.tcsetattr(fd_in, termios.TCSAFLUSH, mode)
        out.write("\x1b[?1049h\x1b[?25l")
        out.flush()
        yield
    finally:
        with contextlib.suppress(Exception):
            out.write("\x1b[?25h\x1b[?1049l")
            out.flush()
        termios.tcsetattr(fd_in, termios.TCSAFLUSH, saved)


async def run_teleop(client, args) -> int:
    import msgspec

    from ..client import McuError
    from ..common.zenoh_async import Subscription
    from ..protocol import McuData, decode_frame_json

    state = Teleop(linear=min(args.linear, MAX_LINEAR), angular=min(args.angular, MAX_ANGULAR))
    decoder = KeyDecoder()
    loop = asyncio.get_running_loop()
    fd = sys.stdin.fileno()
    out = sys.stdout
    stop = asyncio.Event()
    woke = asyncio.Event()
    flush_handle = None

    def on_keys(keys: list[str]) -> None:
        now = time.monotonic()
        for k in keys:
            state.press(k, now)
        if state.quit:
            stop.set()
        woke.set()

    def flush_esc() -> None:
        on_keys(decoder.flush())

    def readable() -> None:
        nonlocal flush_handle
        try:
            data = os.read(fd, 1024)
        except OSError:
            data = b""
        if not data:  # the terminal went away
            stop.set()
            return
        on_keys(decoder.feed(data))
        if flush_handle is not None:
            flush_handle.cancel()
        flush_handle = loop.call_later(ESC_WAIT, flush_esc)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        loop.add_signal_handler(sig, stop.set)

    latest = None
    status = None
    message = ""
    with raw_terminal(fd, out):
        async with client:
            with Subscription(client.session, f"{client.prefix}/data", maxlen=5) as data_sub, Subscription(
                client.session, f"{client.prefix}/status", maxlen=2
            ) as status_sub:

                async def read_data():
                    nonlocal latest
                    async for s in data_sub:
                        with contextlib.suppress(msgspec.DecodeError):
                            latest = decode_frame_json(s.payload.to_bytes(), McuData)

                async def read_status():
                    nonlocal status
                    async for s in status_sub:
                        with contextlib.suppress(msgspec.DecodeError):
                            status = msgspec.json.decode(s.payload.to_bytes())

                readers = [asyncio.create_task(read_data()), asyncio.create_task(read_status())]
                loop.add_reader(fd, readable)
                moving = False
                next_send = time.monotonic()
                try:
                    while not stop.is_set():
                        now = time.monotonic()
                        cmd = state.command(now)
                        if cmd != (0.0, 0.0, 0.0) and now >= next_send:
                            try:
                                await client.inverse_kinematics(*cmd)
                                message = ""
                            except McuError as e:
                                message = f"{e.code}: {e.message}"
                            moving = True
                            next_send = now + PERIOD
                        elif cmd == (0.0, 0.0, 0.0) and moving:
                            try:
                                await client.stop()
                                message = ""
                            except McuError as e:
                                message = f"stop failed: {e.code}: {e.message}"
                            moving = False
                        out.write("\x1b[H\x1b[2J" + render(state, cmd, latest, status, message).replace("\n", "\r\n") + "\r\n")
                        out.flush()
                        woke.clear()
                        with contextlib.suppress(asyncio.TimeoutError):
                            await asyncio.wait_for(woke.wait(), max(0.0, min(PERIOD, next_send - time.monotonic())) or PERIOD)
                finally:
                    loop.remove_reader(fd)
                    if flush_handle is not None:
                        flush_handle.cancel()
                    for t in readers:
                        t.cancel()
                    # Every way out stops the robot; the watchdog covers a kill.
                    with contextlib.suppress(McuError, asyncio.TimeoutError):
                        await asyncio.wait_for(client.stop(), 2.0)
    print("teleop: stopped the robot and exited")
    return 0


# --- the subcommand ---------------------------------------------------------


def add_parser(sub) -> None:
    from ..client.settings import positive_number
    from .common import add_client_arguments

    p = sub.add_parser(
        "teleop",
        help="drive the robot from the keyboard",
        description="Arrows or W/S (x) A/D (y), Q/E rotation, +/- speed, space stop, Esc or Ctrl-C stop and exit. "
        "inverse_kinematics is repeated at 10 Hz while a key is held.",
    )
    p.add_argument("--linear", type=positive_number, default=0.2, metavar="M_PER_S", help="starting linear speed (default: 0.2 m/s; at most 2)")
    p.add_argument("--angular", type=positive_number, default=0.5, metavar="RAD_PER_S", help="starting rotation speed (default: 0.5 rad/s; at most 6)")
    add_client_arguments(p)
    p.set_defaults(func=cmd_teleop, timeout=1.0)


def cmd_teleop(args) -> int:
    from .common import client_of, run_client

    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        print("mcu-bridge teleop: needs a terminal (stdin and stdout)", file=sys.stderr)
        return 2
    return run_client(lambda: run_teleop(client_of(args), args))
