"""What every subcommand shares: logging, Ctrl-C and SIGTERM as an event,
the client a command talks through (from the bridge's own config sources,
client/settings.py), and the one way a command reports a result or a
failure (Zenoh's errors as one plain line, zenoh_errors.py)."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys

from ..common.session import ConfigError


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def install_stop(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)


def add_client_arguments(p: argparse.ArgumentParser, **kw) -> None:
    from ..client.settings import add_client_arguments

    add_client_arguments(p, **kw)


def settings_of(args, **kw):
    s = getattr(args, "client_settings", None)
    if s is not None:  # resolved by main()
        return s
    from ..client.settings import client_settings

    return client_settings(args, **kw)


def client_of(args, settings=None):
    from ..client import McuClient

    s = settings or settings_of(args)
    return McuClient(
        s.prefix,
        connect=s.connect,  # None: the default endpoint, or the --zenoh-config file's
        mode=s.mode,
        config_file=s.config_file,
        timeout=s.timeout,
        validate=False,  # the bridge is the judge; its error reply is printed as is
        # One `call` is one command: what it asked for stands (until the
        # bridge's watchdog), it is not undone on exit.
        stop_on_exit=False,
    )


def print_json(body) -> None:
    """Pretty on a terminal, one compact line when piped. A Struct is
    written as the bridge writes it: a NaN the MCU sent is null, as JSON
    has no NaN (json.dumps would write a bare NaN that no JSON parser takes)."""
    import msgspec

    doc = json.loads(body if isinstance(body, (bytes, str)) else msgspec.json.encode(body))
    if sys.stdout.isatty():
        print(json.dumps(doc, indent=2))
    else:
        print(json.dumps(doc, separators=(", ", ": ")))
    sys.stdout.flush()


def fail(err) -> int:
    """An McuError: the error document on stdout (scripts parse it), and for
    a bridge that cannot be reached also one plain line on stderr. On a
    terminal, where both would show, that line alone says it once."""
    unreachable = err.code in ("unreachable", "no_reply")
    if not (unreachable and sys.stdout.isatty()):
        print(json.dumps({"error": err.code, "message": err.message}))
    if unreachable:
        print(f"mcu-bridge: {err.message}", file=sys.stderr)
    return 1


def run_client(main) -> int:
    """Run a client command's coroutine; its failures become exit codes."""
    from ..client import McuError
    from ..common.zenoh_errors import plain_error

    try:
        return asyncio.run(main())
    except KeyboardInterrupt:
        return 130
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    except McuError as e:  # unreachable while opening the session
        print(f"mcu-bridge: {e.message}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        raise  # main() ends quietly
    except Exception as e:  # a Zenoh failure: one plain line, no Rust paths
        code, line = plain_error(e)
        print(f"mcu-bridge: {line}", file=sys.stderr)
        return code


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be 1 or more, got {text!r}")
    return value
