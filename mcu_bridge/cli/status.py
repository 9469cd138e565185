"""`mcu-bridge status`: one bridge's status document, or every bridge's
under a wildcard prefix."""

from __future__ import annotations

import argparse
import json
import sys

from .common import add_client_arguments, client_of, fail, print_json, run_client


def add_parser(sub) -> None:
    p = sub.add_parser("status", help="print the bridge status (--prefix '*': every robot)")
    add_client_arguments(p)
    p.set_defaults(func=cmd_status)


def cmd_status(args: argparse.Namespace) -> int:
    from ..client import McuError

    async def main() -> int:
        async with client_of(args) as client:
            if "*" in client.prefix:
                from ..client.discovery import statuses

                docs = await statuses(client.session, client.prefix, client.timeout)
                if not docs:
                    print(f"mcu-bridge: no bridge answered {client.prefix}/status", file=sys.stderr)
                    return 1
                for prefix in sorted(docs):
                    print_json(json.dumps(docs[prefix]))
                return 0
            try:
                status = await client.status()
            except McuError as e:
                return fail(e)
            print_json(status)
            return 0

    return run_client(main)
