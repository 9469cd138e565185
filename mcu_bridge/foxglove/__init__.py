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

from ..client.front_end import add_listen_argument, extra_missing
from ..common.listen import parse_listen

INSTALL_HINT = "mcu-bridge foxglove needs the foxglove extra: pip install 'mcu-bridge[foxglove]'"
DEFAULT_LISTEN = "127.0.0.1:8765"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_listen_argument(p, DEFAULT_LISTEN, "where the Foxglove WebSocket server listens")


def run(args: argparse.Namespace) -> int:
    host, port = parse_listen(args.listen, DEFAULT_LISTEN)  # a usage error before anything starts
    if extra_missing("foxglove", INSTALL_HINT):
        return 1
    from .server import run_server

    return run_server(args, host, port)
