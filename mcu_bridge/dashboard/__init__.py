"""`mcu-bridge dashboard`: a web page for one robot, served by a separate
process that is a Zenoh client of a running bridge (the daemon stays lean);
with a wildcard in `--prefix`, a fleet page at `/` that lists every live
robot under the pattern and links to each one's page (fleet_page.py).

The UI needs the optional extra: `pip install 'mcu-bridge[dashboard]'` (from a
checkout: `pip install '.[dashboard]'`).
`analysis`, `drive`, `live`, `fleet` and `fleet_link` do not, and are
tested on their own."""

from __future__ import annotations

import argparse
import os
import signal
import sys

from ..client.front_end import extra_missing

INSTALL_HINT = "mcu-bridge dashboard needs the dashboard extra: pip install 'mcu-bridge[dashboard]' (from a checkout: pip install '.[dashboard]')"
DEFAULT_HTTP = "127.0.0.1:8080"


def parse_http(text: str) -> tuple[str, int]:
    """HOST:PORT (IPv6 as [::1]:8080)."""
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host.strip("[]"), int(port)


def is_pattern(prefix: str) -> bool:
    """A key pattern (`*`, `**`, `$*` in it) rather than one robot's prefix."""
    return "*" in prefix


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--http",
        type=parse_http,
        default=parse_http(DEFAULT_HTTP),
        metavar="HOST:PORT",
        help=f"where the web page is served (default: {DEFAULT_HTTP}, this machine only)",
    )
    # --config is the bridge's TOML, as for every client command (client_config).


def _exit_clean(_signum, _frame) -> None:
    raise SystemExit(0)


def run(args: argparse.Namespace) -> int:
    if extra_missing("nicegui", INSTALL_HINT):
        return 1
    # NiceGUI switches to its own test mode when it sees pytest's variable,
    # which a dashboard started from a test inherits.
    os.environ.pop("PYTEST_CURRENT_TEST", None)
    import logging

    from ..client import McuClient

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    client = McuClient(
        args.prefix,
        connect=args.connect,
        mode=args.mode,
        config_file=args.zenoh_config,
        timeout=min(args.timeout, 3.0),
        validate=False,  # the bridge is the judge; its error replies are shown on the page
    )
    host, port = args.http
    # uvicorn raises SIGINT or SIGTERM again once its clean shutdown is done;
    # this handler makes that an exit 0, as for the other front ends.
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _exit_clean)
    if is_pattern(args.prefix):
        from .fleet_link import FleetLink
        from .fleet_page import serve_fleet

        print(f"mcu-bridge dashboard for the fleet under {args.prefix} on http://{host}:{port}/", file=sys.stderr, flush=True)
        serve_fleet(FleetLink(client), host, port)
    else:
        from .app import serve
        from .live import RobotLink

        print(f"mcu-bridge dashboard for {args.prefix} on http://{host}:{port}/", file=sys.stderr, flush=True)
        serve(RobotLink(client), host, port)
    return 0
