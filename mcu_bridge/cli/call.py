"""`mcu-bridge call`: arguments from the shell, the command reference shown
by `call --help`, and the schedule of a repeated call (`--rate`).

The parsing and the schedule are pure; `repeat()` is the thin asyncio shell
that drives a client with them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import time
from dataclasses import dataclass

import msgspec.inspect as mi

from ..protocol import COMMANDS


class ArgumentError(ValueError):
    """Arguments the shell gave that are not a command's arguments (exit 2)."""


class _NonFinite(Exception):
    pass


def _no_constant(name: str):
    # Python's json takes NaN/Infinity, which JSON proper has not; sent on,
    # they would become null and the bridge's message would be misleading.
    raise _NonFinite(name)


def _finite(value) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list):
        return all(_finite(v) for v in value)
    if isinstance(value, dict):
        return all(_finite(v) for v in value.values())
    return True


def _no_duplicates(pairs: list[tuple[str, object]]) -> dict:
    out: dict = {}
    for key, value in pairs:
        if key in out:
            raise ArgumentError(f"field {key!r} is given twice")
        out[key] = value
    return out


def parse_arguments(items: list[str]) -> dict:
    """The argument object of a command: one JSON object
    (`'{"x": 0.2, "y": 0, "rotation": 0}'`) or FIELD=VALUE pairs, each value
    parsed as JSON where it parses (else kept as a string). Duplicate fields,
    NaN and infinity (also a literal like 1e400 that overflows) are errors."""
    if len(items) == 1 and items[0].lstrip().startswith("{"):
        raw = items[0]
        try:
            value = json.loads(raw, parse_constant=_no_constant, object_pairs_hook=_no_duplicates)
        except _NonFinite:
            raise ArgumentError("NaN and infinity are not allowed (the MCU needs finite numbers)") from None
        except json.JSONDecodeError as e:
            raise ArgumentError(f"not a JSON object: {e.msg} at character {e.pos} of {raw!r}") from None
        if not isinstance(value, dict):
            raise ArgumentError(f"expected one JSON object, got {raw!r}")
        for key, v in value.items():
            if not _finite(v):
                raise ArgumentError(f"{key}: a number too large for a float (it would be infinity); NaN and infinity are not allowed")
        return value
    out: dict = {}
    for pair in items:
        key, sep, raw = pair.partition("=")
        if pair.lstrip().startswith("{"):
            raise ArgumentError("give either one JSON object or FIELD=VALUE pairs, not both")
        if not sep or not key:
            raise ArgumentError(f"expected FIELD=VALUE, got {pair!r}")
        if key in out:
            raise ArgumentError(f"field {key!r} is given twice ({key}={json.dumps(out[key])} and {pair})")
        try:
            value = json.loads(raw, parse_constant=_no_constant)
        except json.JSONDecodeError:
            value = raw  # not JSON: a plain string, and the bridge will say what it expected
        except _NonFinite:
            raise ArgumentError(f"{key}={raw}: NaN and infinity are not allowed (the MCU needs finite numbers)") from None
        if not _finite(value):
            raise ArgumentError(f"{key}={raw}: too large for a number (it would be infinity); NaN and infinity are not allowed")
        out[key] = value
    return out


# --- the reference shown by `call --help` ------------------------------------


def _describe(t) -> str:
    t = t.type if isinstance(t, mi.Metadata) else t
    if isinstance(t, mi.BoolType):
        return "true|false"
    if isinstance(t, mi.IntType):
        return f"{t.ge}..{t.le}" if t.ge is not None and t.le is not None else "integer"
    if isinstance(t, mi.FloatType):
        return "number"
    if isinstance(t, mi.ListType):
        return f"[{t.min_length} numbers]"
    return "value"


def command_reference() -> str:
    """One line per command with its fields, for `call --help`."""
    lines = ["commands (FIELD=VALUE arguments):"]
    for name, cls in COMMANDS.items():
        fields = " ".join(f"{f.name}={_describe(f.type)}" for f in mi.type_info(cls).fields)
        doc = (cls.__doc__ or "").strip().splitlines()[0]
        lines.append(f"  {name} {fields}".rstrip())
        lines.append(f"      {doc}")
    lines += [
        "",
        "examples:",
        "  mcu-bridge call inverse_kinematics x=0.2 y=0 rotation=0",
        "  mcu-bridge call motor '{\"motor\": 1, \"velocity\": 2.5}'",
        "  mcu-bridge call inverse_kinematics x=0.2 y=0 rotation=0 --rate 10 --duration 3   # then a stop",
    ]
    return "\n".join(lines)


def is_motion(name: str) -> bool:
    cls = COMMANDS.get(name)
    return cls is not None and cls.kind == "motion"


# --- repeating ------------------------------------------------------------------


@dataclass
class Schedule:
    """Send times of a repeated call: `rate` per second, for `duration`
    seconds or `count` sends (or until stopped). Absolute deadlines, so
    the rate does not drift; a late send is not followed by a burst."""

    rate: float
    duration: float | None = None
    count: int | None = None
    start: float = 0.0
    sent: int = 0
    _next: float = 0.0

    def begin(self, now: float) -> None:
        self.start = self._next = now

    def due(self, now: float) -> float | None:
        """Seconds to wait before the next send (0: send now), or None when done."""
        if self.count is not None and self.sent >= self.count:
            return None
        if self.duration is not None and self._next - self.start >= self.duration - 1e-9:
            return None
        return max(0.0, self._next - now)

    def mark_sent(self, now: float) -> None:
        self.sent += 1
        period = 1.0 / self.rate
        self._next += period
        if self._next < now:  # fell behind: skip the missed sends
            missed = math.ceil((now - self._next) / period)
            self._next += missed * period


async def repeat(client, name: str, args: dict, schedule: Schedule, stop: asyncio.Event, on_reply) -> tuple[int, bool]:
    """Send `name` by `schedule` until it is done or `stop` is set; then a
    stop for a motion command. Returns (sends, ok) — ok False after an
    error reply, which ends the repeat."""
    from ..client import McuError

    schedule.begin(time.monotonic())
    ok = True
    try:
        while not stop.is_set():
            wait = schedule.due(time.monotonic())
            if wait is None:
                break
            if wait > 0:
                try:
                    await asyncio.wait_for(stop.wait(), wait)
                    break
                except asyncio.TimeoutError:
                    pass
            try:
                result = await client.call(name, args)
            except McuError as e:
                on_reply(None, e)
                ok = False
                break
            schedule.mark_sent(time.monotonic())
            on_reply(result, None)
    finally:
        if is_motion(name):
            # The end of a motion repeat is a stop, whatever ended it; the
            # bridge's watchdog covers the case where this process dies.
            try:
                await asyncio.wait_for(client.stop(), 2.0)
            except (McuError, asyncio.TimeoutError):
                pass
    return schedule.sent, ok


# --- the subcommand ---------------------------------------------------------


def add_parser(sub) -> None:
    from ..client.settings import positive_number, positive_seconds
    from .common import add_client_arguments, positive_int

    p = sub.add_parser(
        "call",
        help="send one command (or repeat it with --rate) and print the reply",
        description="Send a command to the bridge and print its reply (JSON). Exit 0 on success, "
        "1 on an error reply or when no bridge answers, 2 for bad arguments.",
        epilog=command_reference(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", metavar="COMMAND", help="command name, e.g. inverse_kinematics (listed below)")
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="arguments, values parsed as JSON; or one JSON object")
    p.add_argument("--rate", type=positive_number, metavar="HZ", help="repeat at this rate until Ctrl-C, --duration or --count (a motion command ends with a stop)")
    p.add_argument("--duration", type=positive_seconds, metavar="SECONDS", help="with --rate: repeat for this long")
    p.add_argument("--count", type=positive_int, metavar="N", help="with --rate: send this many times")
    add_client_arguments(p)
    p.set_defaults(func=cmd_call)


def cmd_call(args: argparse.Namespace) -> int:
    from ..client import McuError
    from .common import (
        client_of,
        fail,
        install_stop,
        print_json,
        run_client,
        settings_of,
    )

    if args.command not in COMMANDS:
        print(f"mcu-bridge call: unknown command {args.command!r} (known: {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    try:
        fields = parse_arguments(args.fields)
    except ArgumentError as e:
        print(f"mcu-bridge call: {e}", file=sys.stderr)
        return 2
    if (args.duration is not None or args.count is not None) and args.rate is None:
        print("mcu-bridge call: --duration and --count need --rate HZ", file=sys.stderr)
        return 2
    settings = settings_of(args)
    if args.rate is not None and is_motion(args.command) and args.rate < 2:
        print(
            f"mcu-bridge call: warning: at {args.rate:g} Hz the bridge's motion watchdog (0.5 s by default) stops the robot between repeats",
            file=sys.stderr,
        )

    async def main() -> int:
        try:
            return await drive()
        except McuError as e:  # unreachable: the session did not open
            return fail(e)

    async def drive() -> int:
        async with client_of(args, settings) as client:
            if args.rate is None:
                try:
                    result = await client.call(args.command, fields)
                except McuError as e:
                    return fail(e)
                print_json(result if result is not None else b'{"ok": true}')
                return 0
            stop = asyncio.Event()
            install_stop(stop)
            errors = []

            def on_reply(result, err) -> None:
                if err is not None:
                    errors.append(err)
                    return
                print_json(result if result is not None else b'{"ok": true}')

            schedule = Schedule(args.rate, duration=args.duration, count=args.count)
            sent, ok = await repeat(client, args.command, fields, schedule, stop, on_reply)
            note = ", then a stop" if is_motion(args.command) else ""
            print(f"mcu-bridge call: sent {args.command} {sent} times at {args.rate:g} Hz{note}", file=sys.stderr)
            return fail(errors[0]) if errors else 0

    return run_client(main)
