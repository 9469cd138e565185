"""`mcu-bridge exporter`: Prometheus metrics of every live bridge under a
key pattern, served at `/metrics` by a separate process that is a Zenoh
client of the bridges (the daemon stays lean). One `prefix` label per robot.

Needs the optional extra: `pip install 'mcu-bridge[exporter]'`. The
snapshot it reads (`client/fleet_snapshot.py`) does not; the collector
(metrics.py) and the process around them (server.py) do.
"""

from __future__ import annotations

import argparse

from ..client.fleet_snapshot import DEFAULT_FORGET
from ..client.front_end import add_listen_argument, extra_missing
from ..client.settings import positive_seconds
from ..common.listen import parse_listen

INSTALL_HINT = "mcu-bridge exporter needs the exporter extra: pip install 'mcu-bridge[exporter]'"
DEFAULT_LISTEN = "127.0.0.1:9464"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_listen_argument(p, DEFAULT_LISTEN, "where /metrics is served")
    p.add_argument(
        "--forget",
        type=positive_seconds,
        default=DEFAULT_FORGET,
        metavar="SECONDS",
        help=f"how long a bridge that went away stays as mcu_bridge_up 0 (default: {DEFAULT_FORGET:g})",
    )


def run(args: argparse.Namespace) -> int:
    host, port = parse_listen(args.listen, DEFAULT_LISTEN)  # a usage error before anything starts
    if extra_missing("prometheus_client", INSTALL_HINT):
        return 1
    from .server import run_exporter

    return run_exporter(args, host, port)
