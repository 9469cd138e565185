"""`mcu-bridge run`: the daemon, from the options of common/config.py."""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys

from ..common.config import add_run_arguments, load_config
from ..common.session import ConfigError
from .common import install_stop, setup_logging


def add_parser(sub) -> None:
    p = sub.add_parser("run", help="run the bridge daemon")
    add_run_arguments(p)
    p.set_defaults(func=cmd_run)


def cmd_run(args: argparse.Namespace) -> int:
    # A Ctrl-C before the loop's handler is in place (while the daemon's
    # modules import, or inside asyncio.run's own set-up, which would leave
    # a half-made loop printing a traceback as it is collected) waits until
    # main() has the handler: then it is a clean stop, exit 0.
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        return _run(args)
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})


def _run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args)
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    problem = _preflight(cfg)
    if problem:
        print(f"mcu-bridge: {problem}", file=sys.stderr)
        return 2
    setup_logging(cfg.log_level)
    from ..daemon.bridge import Bridge

    async def main() -> None:
        stop = asyncio.Event()
        install_stop(stop)
        # The loop's handler is in place: a Ctrl-C that waited is its now.
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        await Bridge(cfg).run(stop)

    try:
        asyncio.run(main())
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception as e:  # zenoh.open refusing an endpoint, for one
        from ..common.zenoh_errors import plain_error

        code, line = plain_error(e)
        print(f"mcu-bridge: {line}", file=sys.stderr)
        return code
    return 0


def _preflight(cfg) -> str | None:
    """Usage errors `run` can see before it starts: a malformed endpoint, a
    --port that exists but is no serial device (a missing one is waited for)."""
    from ..common.zenoh_errors import EndpointError, check_endpoint
    from ..daemon.ports import not_a_serial_device

    try:
        for ep in [*cfg.zenoh.connect, *cfg.zenoh.listen]:
            check_endpoint(ep)
    except EndpointError as e:
        return str(e)
    if cfg.simulate or cfg.port == "auto":
        return None
    return not_a_serial_device(cfg.port)
