"""The `mcu-bridge` command: run, simulate, call, watch, status, schema."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from . import __version__
from .config import DEFAULT_ENDPOINT, ConfigError, add_run_arguments, load_config

log = logging.getLogger("mcu_bridge")


def _setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _install_stop(stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)


# --- run --------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    try:
        cfg = load_config(args)
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    _setup_logging(cfg.log_level)
    from .bridge import Bridge

    async def main() -> None:
        stop = asyncio.Event()
        _install_stop(stop)
        await Bridge(cfg).run(stop)

    try:
        asyncio.run(main())
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # zenoh.open refusing an endpoint, for one
        print(f"mcu-bridge: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


# --- clients ------------------------------------------------------------------


def _add_client_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--prefix", default="mcu", help="key prefix of the robot (default: mcu)")
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the bridge or a router (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--mode", choices=("client", "peer"), default=None, help="Zenoh mode (default: client)")
    p.add_argument("--zenoh-config", metavar="FILE", help="full Zenoh JSON5 config (TLS, ...)")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (default: 5)")


def _client(args):
    from .client import McuClient

    return McuClient(
        args.prefix,
        connect=args.connect,  # None: the default endpoint, or the --zenoh-config file's
        mode=args.mode,
        config_file=args.zenoh_config,
        timeout=args.timeout,
        validate=False,  # the bridge is the judge; its error reply is printed as is
        # One `call` is one command: what it asked for stands (until the
        # bridge's watchdog), it is not undone on exit.
        stop_on_exit=False,
    )


class _NonFinite(Exception):
    pass


def _no_constant(name: str):
    # Python's json takes NaN/Infinity, which JSON proper has not; sent on,
    # they would become null and the bridge's message would be misleading.
    raise _NonFinite(name)


def _parse_fields(pairs: list[str]) -> dict:
    out = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"expected FIELD=VALUE, got {pair!r}")
        try:
            out[key] = json.loads(raw, parse_constant=_no_constant)
        except json.JSONDecodeError:
            out[key] = raw  # not JSON: a plain string, and the bridge will say what it expected
        except _NonFinite:
            raise ValueError(f"{key}={raw}: NaN and infinity are not allowed (the MCU needs finite numbers)") from None
    return out


def cmd_call(args: argparse.Namespace) -> int:
    import msgspec

    from .client import McuError

    try:
        fields = _parse_fields(args.fields)
    except ValueError as e:
        print(f"mcu-bridge call: {e}", file=sys.stderr)
        return 2

    async def main() -> int:
        try:
            async with _client(args) as client:
                result = await client.call(args.command, fields)
        except McuError as e:
            print(json.dumps({"error": e.code, "message": e.message}))
            return 1
        print(msgspec.json.encode(result).decode() if result is not None else '{"ok": true}')
        return 0

    return _run_client(main)


def _run_client(main) -> int:
    try:
        return asyncio.run(main())
    except KeyboardInterrupt:
        return 130
    except ConfigError as e:
        print(f"mcu-bridge: {e}", file=sys.stderr)
        return 2
    except Exception as e:  # e.g. zenoh.open failing: nothing listens at the endpoint
        print(f"mcu-bridge: cannot reach the bridge: {type(e).__name__}: {e}", file=sys.stderr)
        return 1


def cmd_status(args: argparse.Namespace) -> int:
    import msgspec

    from .client import McuError

    async def main() -> int:
        try:
            async with _client(args) as client:
                status = await client.status()
        except McuError as e:
            print(json.dumps({"error": e.code, "message": e.message}))
            return 1
        print(msgspec.json.encode(status).decode())
        return 0

    return _run_client(main)


def cmd_watch(args: argparse.Namespace) -> int:
    from .watch import watch

    async def main() -> int:
        async with _client(args) as client:
            stop = asyncio.Event()
            _install_stop(stop)
            live = args.live if args.live is not None else (sys.stdout.isatty() and args.key == "data")
            return await watch(client, args.key, count=args.count, live=live, stop=stop)

    return _run_client(main)


# --- schema -------------------------------------------------------------------


def schemas() -> dict[str, dict]:
    from .protocol import all_schemas
    from .requests import ErrorReply, OkReply
    from .status import BridgeStatus

    return all_schemas({"status": BridgeStatus, "reply.error": ErrorReply, "reply.ok": OkReply})


def cmd_schema(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    docs = schemas()
    for name, schema in docs.items():
        (out / f"{name}.json").write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    print(f"wrote {len(docs)} schemas to {out}/")
    return 0


# --- simulate -----------------------------------------------------------------


def cmd_simulate(args: argparse.Namespace) -> int:
    from .sim import standalone

    return standalone.run(args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="mcu-bridge",
        description="Bridge the LGDXRobot2 MCU (USB serial) to Eclipse Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"mcu-bridge {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", help="run the bridge daemon")
    add_run_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("simulate", help="run a virtual MCU on a pseudo-terminal")
    from .sim import standalone

    standalone.add_arguments(p)
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("call", help="send one command and print the reply")
    p.add_argument("command", metavar="COMMAND", help="command name, e.g. inverse_kinematics")
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="arguments; values are parsed as JSON")
    _add_client_arguments(p)
    p.set_defaults(func=cmd_call)

    p = sub.add_parser("watch", help="print what the bridge publishes")
    p.add_argument("key", nargs="?", default="**", help="key below the prefix (default: everything)")
    p.add_argument("--count", type=int, default=0, help="exit after this many samples (default: never)")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--live", dest="live", action="store_const", const=True, default=None, help="live view of the robot")
    live.add_argument("--json", dest="live", action="store_const", const=False, help="JSON lines even on a terminal")
    _add_client_arguments(p)
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("status", help="print the bridge status")
    _add_client_arguments(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("schema", help="write JSON Schemas of every payload and command")
    p.add_argument("--out", default="schemas", help="directory (default: schemas)")
    p.set_defaults(func=cmd_schema)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
