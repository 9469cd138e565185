"""The `list`, `teleop`, `record` and `replay` subcommands (issue 14), kept
out of cli.py so that file only carries the one line that adds them. They
use cli.py's client plumbing: the config sources, the plain error lines."""

from __future__ import annotations

import argparse
import json
import sys

from ..common.session import DEFAULT_ENDPOINT


def cmd_list(args: argparse.Namespace) -> int:
    from ..client.discovery import discover, format_rows
    from .main import _client, _run_client, _settings

    settings = _settings(args)

    async def main() -> int:
        async with _client(args, settings) as client:
            rows = await discover(client.session, client.prefix, min(client.timeout, 2.0))
        if not rows:
            print(f"mcu-bridge list: no live bridge under {settings.prefix!r}", file=sys.stderr)
            return 1
        if args.json:
            for row in rows:
                print(json.dumps(row))
        else:
            for line in format_rows(rows, header=sys.stdout.isatty()):
                print(line)
        return 0

    return _run_client(main)


def cmd_teleop(args: argparse.Namespace) -> int:
    from .main import _client, _run_client
    from .teleop import run_teleop

    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        print("mcu-bridge teleop: needs a terminal (stdin and stdout)", file=sys.stderr)
        return 2
    return _run_client(lambda: run_teleop(_client(args), args))


def cmd_record(args: argparse.Namespace) -> int:
    from .main import _client, _run_client
    from .recording import record

    return _run_client(lambda: record(_client(args), args))


def cmd_replay(args: argparse.Namespace) -> int:
    from .main import _run_client
    from .recording import replay

    return _run_client(lambda: replay(args))


def add_parsers(sub) -> None:
    from ..client.settings import (
        add_client_arguments,
        positive_number,
        positive_seconds,
    )

    p = sub.add_parser("list", help="one line per live bridge: state, firmware, serial, rate, batteries, e-stops")
    add_client_arguments(p, prefix_help="key pattern of the bridges (default: **, every one)", default_prefix="**")
    p.add_argument("--json", action="store_true", help="one JSON object per bridge and line")
    p.set_defaults(func=cmd_list)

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

    p = sub.add_parser("record", help="record every key of a robot (or a fleet) into an MCAP file")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--duration", type=positive_seconds, metavar="SECONDS", help="stop after this long (default: Ctrl-C)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")
    add_client_arguments(p)
    p.set_defaults(func=cmd_record)

    p = sub.add_parser("replay", help="republish an MCAP recording with its original timing")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--prefix", metavar="KEY", help="publish under this prefix instead of the recorded one(s)")
    p.add_argument("--speed", type=positive_number, default=1.0, metavar="X", help="time factor (default: 1; 2 is twice as fast)")
    p.add_argument("--mode", choices=("peer", "client"), default="peer", help="Zenoh mode (default: peer, like the bridge)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help=f"listen endpoint, repeatable (default: {DEFAULT_ENDPOINT} in peer mode)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to (a router), repeatable")
    p.add_argument("--zenoh-config", metavar="FILE", help="full Zenoh JSON5 config")
    p.set_defaults(func=cmd_replay)
