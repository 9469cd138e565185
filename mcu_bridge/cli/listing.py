"""`mcu-bridge list`: one line per live bridge under a key pattern."""

from __future__ import annotations

import argparse
import json
import sys

from .common import add_client_arguments, client_of, run_client, settings_of


def add_parser(sub) -> None:
    p = sub.add_parser("list", help="one line per live bridge: state, firmware, serial, rate, batteries, e-stops")
    add_client_arguments(p, prefix_help="key pattern of the bridges (default: **, every one)", default_prefix="**")
    p.add_argument("--json", action="store_true", help="one JSON object per bridge and line")
    p.set_defaults(func=cmd_list)


def cmd_list(args: argparse.Namespace) -> int:
    from ..client.discovery import discover, format_rows

    settings = settings_of(args)

    async def main() -> int:
        async with client_of(args, settings) as client:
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

    return run_client(main)
