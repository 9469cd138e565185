"""What the front-end processes (`exporter`, `foxglove`) share: their
`--listen` flag, the check for their optional extra, their one client of
the bridges, and the life of the process around their `serve`: SIGTERM
or Ctrl-C ends it with exit 0; a failure to start is one plain line and
exit 1 (2 for a usage error)."""

from __future__ import annotations

import argparse
import asyncio
import importlib
import logging
import signal
import sys
from collections.abc import Awaitable, Callable

from ..common.session import ConfigError
from ..common.zenoh_errors import plain_error
from .mcu_client import McuClient, McuError


def add_listen_argument(p: argparse.ArgumentParser, default: str, what: str) -> None:
    p.add_argument("--listen", default=default, metavar="HOST:PORT", help=f"{what} (default: {default}, this machine only)")


def extra_missing(module: str, hint: str) -> bool:
    """True (and the install hint printed) when the optional extra that
    provides `module` is not installed."""
    try:
        importlib.import_module(module)
    except ImportError:
        print(hint, file=sys.stderr)
        return True
    return False


def stop_on_signals() -> asyncio.Event:
    """An event set by SIGINT or SIGTERM; call it on the running loop."""
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    return stop


async def open_client(args: argparse.Namespace, *, stop_on_exit: bool) -> McuClient | None:
    """The process's client of the bridges under `args.prefix`, open; None
    (and the reason printed) when its session cannot open."""
    client = McuClient(
        args.prefix,
        connect=args.connect,
        mode=args.mode,
        config_file=args.zenoh_config,
        validate=False,  # the bridge is the judge; its error replies are passed on
        stop_on_exit=stop_on_exit,
    )
    try:
        await client.open()
    except McuError as e:
        print(f"mcu-bridge: {e.message}", file=sys.stderr)
        return None
    return client


def run_process(serve: Callable[[argparse.Namespace, str, int], Awaitable[int]], args: argparse.Namespace, host: str, port: int) -> int:
    """`serve(args, host, port)` on a new event loop, its exit code."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return asyncio.run(serve(args, host, port))
    except KeyboardInterrupt:  # before the handlers were in place
        return 130
    except ConfigError:
        raise  # main() prints it, exit 2
    except Exception as e:  # a Zenoh failure: one plain line, no Rust paths
        code, line = plain_error(e, connect=args.connect)
        print(f"mcu-bridge: {line}", file=sys.stderr)
        return code
