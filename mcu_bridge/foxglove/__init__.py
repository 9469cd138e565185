"""`mcu-bridge foxglove`: a Foxglove WebSocket server for running bridges,
so Foxglove's panels show a robot (or a fleet) live and can send it
commands. A separate process, a Zenoh client of the bridges like the
exporter; the daemon stays lean.

- every key a bridge publishes is a channel whose topic is the Zenoh key,
  with the JSON payload passed through and the project's JSON Schema;
- the odometry is also a `foxglove.FrameTransform` on `<prefix>/tf`;
- every command is a Foxglove service `<prefix>/cmd/<name>`;
- a client publishing a `geometry_msgs/Twist` on `<prefix>/cmd_vel` (the
  Teleop panel) drives the robot, which is stopped when it goes away.

Needs the optional extra: `pip install 'mcu-bridge[foxglove]'` (the
official foxglove-sdk). This module does not import it, so `--help` and
usage errors work without it.
"""

from __future__ import annotations

import argparse
import sys

from ..common.session import ConfigError

INSTALL_HINT = "mcu-bridge foxglove needs the foxglove extra: pip install 'mcu-bridge[foxglove]'"
DEFAULT_LISTEN = "127.0.0.1:8765"


def parse_listen(text: str) -> tuple[str, int]:
    """HOST:PORT (IPv6 as [::1]:8765). ConfigError (one line, exit 2) otherwise."""
    host, sep, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or "[" in host or "]" in host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--listen must look like HOST:PORT (e.g. {DEFAULT_LISTEN}), got {text!r}")
    return host, int(port)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="HOST:PORT",
        help=f"where the Foxglove WebSocket server listens (default: {DEFAULT_LISTEN}, this machine only)",
    )


def run(args: argparse.Namespace) -> int:
    host, port = parse_listen(args.listen)  # a usage error before anything starts
    try:
        import foxglove  # noqa: F401
    except ImportError:
        print(INSTALL_HINT, file=sys.stderr)
        return 1
    from .server import run_server

    return run_server(args, host, port)
