"""`mcu-bridge simulate`: the virtual MCU as a process of its own.

`add_arguments(parser)` adds the options, `run(args)` runs the simulator
until SIGINT or SIGTERM and returns the exit code (0; 2 for a bad option).
The first line on stdout is the device path to open (the link when --link
is given), alone and flushed; nothing else goes to stdout, logs go to
stderr. While it runs, SIGUSR1 toggles the hardware emergency-stop button
(2026-02: the 2025-11 firmware has no e-stop input) and SIGUSR2 unplugs /
re-plugs the USB cable.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import signal
import sys

from .device import Faults, VirtualMcu
from .firmware import (
    BOOT_DELAY,
    DEFAULT_BATTERY1_VOLTAGE,
    DEFAULT_BATTERY2_VOLTAGE,
    FLASH_WRITE_TIME,
    REVISIONS,
)
from .flash import FlashError

PROG = "mcu-bridge simulate"
log = logging.getLogger("mcu_bridge.sim")


def parse_serial(text: str) -> tuple[int, int, int]:
    """24 hex digits -> the three serial words."""
    t = text.strip()
    if len(t) != 24 or any(c not in "0123456789abcdefABCDEF" for c in t):
        raise argparse.ArgumentTypeError(f"must be 24 hexadecimal digits, got {text!r}")
    return (int(t[0:8], 16), int(t[8:16], 16), int(t[16:24], 16))


def _number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite, got {text!r}")
    return value


def _ratio(text: str) -> float:
    value = _number(text)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text!r}")
    return value


def _voltage(text: str) -> float:
    value = _number(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _seconds(text: str) -> float:
    value = _number(text)
    if not 0 <= value <= 3600:
        raise argparse.ArgumentTypeError(f"must be between 0 and 3600 seconds, got {text!r}")
    return value


def _rate(text: str) -> float:
    value = _number(text)
    if not 0 < value <= 10000:
        raise argparse.ArgumentTypeError(f"must be > 0 and <= 10000, got {text!r}")
    return value


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the `simulate` options to parser."""
    parser.add_argument("--link", metavar="PATH", help="also make a symlink to the device at PATH")
    parser.add_argument(
        "--revision",
        choices=REVISIONS,
        default=REVISIONS[0],
        help="firmware revision: 2025-11 (116-byte McuData, default) or 2026-02 (188 bytes, IMU, G/W/X)",
    )
    parser.add_argument(
        "--flash", metavar="FILE", help="JSON file where save_pid (R) persists settings; loaded at start"
    )
    parser.add_argument(
        "--serial", metavar="HEX24", type=parse_serial, help="serial number, 24 hex digits (default: a fixed one)"
    )
    parser.add_argument(
        "--battery1-voltage", metavar="V", type=_voltage, default=DEFAULT_BATTERY1_VOLTAGE,
        help=f"logic battery voltage (default {DEFAULT_BATTERY1_VOLTAGE})",
    )
    parser.add_argument(
        "--battery2-voltage", metavar="V", type=_voltage, default=DEFAULT_BATTERY2_VOLTAGE,
        help=f"actuator battery voltage (default {DEFAULT_BATTERY2_VOLTAGE}); below 12 V: battery-low stop",
    )
    parser.add_argument("--hardware-estop", action="store_true", help="start with the e-stop button pressed (2026-02; 2025-11 has no e-stop input)")
    parser.add_argument("--rate", metavar="HZ", type=_rate, default=100.0, help="PID tick rate (default 100)")
    parser.add_argument(
        "--drop-replies", metavar="RATIO", type=_ratio, default=0.0, help="fraction of P/S/G replies to drop"
    )
    parser.add_argument(
        "--garbage", metavar="RATIO", type=_ratio, default=0.0,
        help="probability per tick of random bytes before the frame",
    )
    parser.add_argument("--split-writes", action="store_true", help="write each frame in several pieces")
    parser.add_argument("--seed", metavar="N", type=int, default=None, help="seed for noise and faults")
    parser.add_argument(
        "--sequence", action="store_true", help="response_time carries a frame counter 0, 1, 2, ..."
    )
    boot = ", ".join(f"{r}: {v:g}" for r, v in BOOT_DELAY.items())
    parser.add_argument(
        "--boot-delay", metavar="SECONDS", type=_seconds, default=None,
        help=f"no telemetry for this long after start, like the firmware's IMU calibration (default: the revision's, {boot})",
    )
    write = ", ".join(f"{r}: {v:.4f}" for r, v in FLASH_WRITE_TIME.items())
    parser.add_argument(
        "--flash-write-time", metavar="SECONDS", type=_seconds, default=None,
        help=f"how long save_pid (R) stalls the firmware: no ticks, frames or commands (default: the revision's, {write})",
    )
    parser.add_argument(
        "--usb-packets", action="store_true",
        help="parse commands like the firmware, one per USB packet at its first byte (each read of the pty is one transfer)",
    )
    parser.add_argument(
        "--usb-busy-drop", action="store_true",
        help="drop a frame or reply sent while the previous one is still going out (CDC_Transmit_FS busy)",
    )


def _error(message: str) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
    return 2


def run(args: argparse.Namespace) -> int:
    """Run the simulator until SIGINT/SIGTERM. Returns the exit code."""
    if not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    opt = lambda name, default=None: getattr(args, name, default)  # noqa: E731
    serial = opt("serial")
    if isinstance(serial, str):
        try:
            serial = parse_serial(serial)
        except argparse.ArgumentTypeError as exc:
            return _error(f"--serial: {exc}")
    faults = Faults(
        drop_reply_ratio=opt("drop_replies", 0.0) or 0.0,
        garbage_ratio=opt("garbage", 0.0) or 0.0,
        split_writes=bool(opt("split_writes", False)),
    )
    kwargs = {}
    if serial is not None:
        kwargs["serial"] = serial
    try:
        mcu = VirtualMcu(
            revision=opt("revision") or REVISIONS[0],
            flash=opt("flash"),
            link=opt("link"),
            rate_hz=opt("rate") or 100.0,
            seed=opt("seed"),
            sequence_mode=bool(opt("sequence", False)),
            battery1_voltage=opt("battery1_voltage", DEFAULT_BATTERY1_VOLTAGE),
            battery2_voltage=opt("battery2_voltage", DEFAULT_BATTERY2_VOLTAGE),
            hardware_estop=bool(opt("hardware_estop", False)),
            faults=faults,
            boot_delay=opt("boot_delay"),
            flash_write_time=opt("flash_write_time"),
            usb_packets=bool(opt("usb_packets", False)),
            usb_busy_drop=bool(opt("usb_busy_drop", False)),
            **kwargs,
        )
    except FlashError as exc:
        return _error(f"--flash: {exc}")
    except ValueError as exc:
        return _error(str(exc))
    try:
        return asyncio.run(_serve(mcu))
    except KeyboardInterrupt:  # a signal before the handlers were installed
        return 0


async def _serve(mcu: VirtualMcu) -> int:
    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, done.set)

    def toggle_estop() -> None:
        mcu.set_hardware_estop(not mcu.model.hardware_estop)
        if mcu.model.has_imu:
            log.info("hardware emergency stop %s", "pressed" if mcu.model.hardware_estop else "released")
        else:
            log.info("hardware emergency stop button %s: the 2025-11 firmware has no e-stop input, "
                     "its hardware flag is the over-current stop", "pressed" if mcu.model.hardware_estop else "released")

    def toggle_plug() -> None:
        if mcu.plugged:
            mcu.unplug()
        else:
            loop.create_task(mcu.replug())

    loop.add_signal_handler(signal.SIGUSR1, toggle_estop)
    loop.add_signal_handler(signal.SIGUSR2, toggle_plug)
    try:
        await mcu.start()
    except OSError as exc:
        return _error(f"cannot start the simulator: {exc.strerror or exc}")
    try:
        print(mcu.path, flush=True)
        await done.wait()
    finally:
        await mcu.stop()
    return 0
