"""The `mcu-bridge` command: the parser, and the dispatch to a subcommand.

Each subcommand lives in a module of its own with `add_parser(sub)`, which
registers it and the function that runs it; the simulator, the dashboard,
the Foxglove server, the exporter and the fleet tools bring their own
`add_arguments` and `run`. Nothing imports this module back. The heaviest
parts (the daemon, NiceGUI, foxglove-sdk, prometheus_client, rosbags) are
imported only by the subcommand that runs them; Zenoh itself comes with the
client helpers.
"""

from __future__ import annotations

import argparse
import signal
import sys

from .. import __version__
from ..common.session import ConfigError
from . import call, listing, recording, run, schema, status, teleop, watch
from .common import add_client_arguments


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mcu-bridge",
        description="Bridge the LGDXRobot2 MCU (USB serial) to Eclipse Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"mcu-bridge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    run.add_parser(sub)
    _add_simulate(sub)
    call.add_parser(sub)
    watch.add_parser(sub)
    listing.add_parser(sub)
    teleop.add_parser(sub)
    recording.add_parsers(sub)  # record, replay
    status.add_parser(sub)
    _add_dashboard(sub)
    _add_exporter(sub)
    _add_foxglove(sub)
    _add_fleet_tools(sub)  # certs, router
    schema.add_parser(sub)
    return parser


def _add_simulate(sub) -> None:
    from ..sim import standalone

    p = sub.add_parser("simulate", help="run a virtual MCU on a pseudo-terminal")
    standalone.add_arguments(p)
    p.set_defaults(func=standalone.run)


def _add_dashboard(sub) -> None:
    from .. import dashboard

    p = sub.add_parser("dashboard", help="serve a web dashboard and PID tuner for one robot, or a page for a fleet")
    dashboard.add_arguments(p)
    add_client_arguments(
        p,
        prefix_help="key prefix of the robot, or a pattern such as 'fleet/*' for a page that lists every robot under it "
        "(default: $MCU_BRIDGE_PREFIX, the config file's, or mcu)",
    )
    p.set_defaults(func=dashboard.run)


def _add_exporter(sub) -> None:
    from .. import exporter

    p = sub.add_parser("exporter", help="serve Prometheus metrics of every live bridge at /metrics")
    exporter.add_arguments(p)
    add_client_arguments(
        p, prefix_help="key pattern of the bridges (default: *, every one-level prefix)", default_prefix="*", timeout=False
    )
    p.set_defaults(func=exporter.run)


def _add_foxglove(sub) -> None:
    from .. import foxglove

    p = sub.add_parser("foxglove", help="serve live telemetry and commands to Foxglove (its WebSocket protocol)")
    foxglove.add_arguments(p)
    add_client_arguments(
        p,
        prefix_help="key prefix of the robot, or a pattern such as 'fleet/*' for several "
        "(default: $MCU_BRIDGE_PREFIX, the config file's, or mcu)",
    )
    p.set_defaults(func=foxglove.run)


def _add_fleet_tools(sub) -> None:
    from ..fleet import certs, router

    p = sub.add_parser("certs", help="a fleet's CA and identities for mutual TLS (see docs/security.md)")
    certs.add_arguments(p)
    p.set_defaults(func=certs.run)
    p = sub.add_parser("router", help="run a Zenoh router (with --secure DIR: mTLS and access control)")
    router.add_arguments(p)
    p.set_defaults(func=router.run)


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        from ..client.settings import resolve_client_arguments

        # Client commands get their prefix and endpoints from the same
        # sources as `run` (flags, MCU_BRIDGE_*, --config FILE) before they start.
        resolve_client_arguments(args)
        # The entry point holds Ctrl-C while all of the above imports; one
        # that waited is raised here, as a KeyboardInterrupt (exit 130).
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        return args.func(args)
    except KeyboardInterrupt:  # Ctrl-C before the command's own handlers are in place
        return 130
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # `mcu-bridge watch | head`: the reader is gone, which is not an error.
        # Point stdout at /dev/null so the interpreter's last flush is quiet too.
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
