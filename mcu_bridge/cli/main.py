"""The `mcu-bridge` command: run, simulate, call, watch, status, dashboard, schema."""

from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
from pathlib import Path

from .. import __version__
from ..common.config import ConfigError, add_run_arguments, load_config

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
    problem = _run_preflight(cfg)
    if problem:
        print(f"mcu-bridge: {problem}", file=sys.stderr)
        return 2
    _setup_logging(cfg.log_level)
    from ..daemon.bridge import Bridge

    async def main() -> None:
        stop = asyncio.Event()
        _install_stop(stop)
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


def _run_preflight(cfg) -> str | None:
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


# --- clients ------------------------------------------------------------------
# The client commands take the bridge's config sources (client_config.py)
# and report Zenoh's failures as one plain line (zenoh_errors.py).


def _add_client_arguments(p: argparse.ArgumentParser, **kw) -> None:
    from ..client.settings import add_client_arguments

    add_client_arguments(p, **kw)


def _settings(args, **kw):
    s = getattr(args, "client_settings", None)
    if s is not None:  # resolved by main()
        return s
    from ..client.settings import client_settings

    return client_settings(args, **kw)


def _client(args, settings=None):
    from ..client import McuClient

    s = settings or _settings(args)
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


def _parse_fields(items: list[str]) -> dict:
    from .call import parse_arguments

    return parse_arguments(items)


def _print_json(body) -> None:
    """Pretty on a terminal, one compact line when piped."""
    import msgspec

    doc = json.loads(body) if isinstance(body, (bytes, str)) else msgspec.to_builtins(body)
    if sys.stdout.isatty():
        print(json.dumps(doc, indent=2))
    else:
        print(json.dumps(doc, separators=(", ", ": ")))
    sys.stdout.flush()


def _fail(err) -> int:
    """An McuError: the error document on stdout (scripts parse it), and for
    a bridge that cannot be reached also one plain line on stderr."""
    print(json.dumps({"error": err.code, "message": err.message}))
    if err.code in ("unreachable", "no_reply"):
        print(f"mcu-bridge: {err.message}", file=sys.stderr)
    return 1


def cmd_call(args: argparse.Namespace) -> int:
    from ..client import McuError
    from ..protocol import COMMANDS
    from .call import ArgumentError, Schedule, is_motion, parse_arguments, repeat

    if args.command not in COMMANDS:
        print(f"mcu-bridge call: unknown command {args.command!r} (known: {', '.join(COMMANDS)})", file=sys.stderr)
        return 2
    try:
        fields = parse_arguments(args.fields)
    except ArgumentError as e:
        print(f"mcu-bridge call: {e}", file=sys.stderr)
        return 2
    if (args.duration is not None or args.count is not None) and args.rate is None:
        print("mcu-bridge call: --duration and --count need --rate HZ", file=sys.stderr)
        return 2
    settings = _settings(args)
    if args.rate is not None and is_motion(args.command) and args.rate < 2:
        print(
            f"mcu-bridge call: warning: at {args.rate:g} Hz the bridge's motion watchdog (0.5 s by default) stops the robot between repeats",
            file=sys.stderr,
        )

    async def main() -> int:
        try:
            return await drive()
        except McuError as e:  # unreachable: the session did not open
            return _fail(e)

    async def drive() -> int:
        async with _client(args, settings) as client:
            if args.rate is None:
                try:
                    result = await client.call(args.command, fields)
                except McuError as e:
                    return _fail(e)
                _print_json(result if result is not None else b'{"ok": true}')
                return 0
            stop = asyncio.Event()
            _install_stop(stop)
            errors = []

            def on_reply(result, err) -> None:
                if err is not None:
                    errors.append(err)
                    return
                _print_json(result if result is not None else b'{"ok": true}')

            schedule = Schedule(args.rate, duration=args.duration, count=args.count)
            sent, ok = await repeat(client, args.command, fields, schedule, stop, on_reply)
            note = ", then a stop" if is_motion(args.command) else ""
            print(f"mcu-bridge call: sent {args.command} {sent} times at {args.rate:g} Hz{note}", file=sys.stderr)
            return _fail(errors[0]) if errors else 0

    return _run_client(main)


def _run_client(main) -> int:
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


def cmd_status(args: argparse.Namespace) -> int:
    from ..client import McuError

    async def main() -> int:
        async with _client(args) as client:
            if "*" in client.prefix:
                from ..client.discovery import statuses

                docs = await statuses(client.session, client.prefix, client.timeout)
                if not docs:
                    print(f"mcu-bridge: no bridge answered {client.prefix}/status", file=sys.stderr)
                    return 1
                for prefix in sorted(docs):
                    _print_json(json.dumps(docs[prefix]))
                return 0
            try:
                status = await client.status()
            except McuError as e:
                return _fail(e)
            _print_json(status)
            return 0

    return _run_client(main)


def cmd_watch(args: argparse.Namespace) -> int:
    from .watch import watch

    if args.live and args.key not in ("data", "status"):
        print(f"mcu-bridge watch: --live shows data or status, not {args.key!r} (JSON lines: --json)", file=sys.stderr)
        return 2
    timeout = args.timeout
    if timeout is None and args.count:
        timeout = 5.0  # waiting for samples that never come is a failure, not a hang

    async def main() -> int:
        async with _client(args) as client:
            stop = asyncio.Event()
            _install_stop(stop)
            live = args.live if args.live is not None else (sys.stdout.isatty() and args.key in ("data", "status"))
            return await watch(client, args.key, count=args.count, live=live, stop=stop, timeout=timeout)

    return _run_client(main)


def cmd_dashboard(args: argparse.Namespace) -> int:
    from .. import dashboard

    return dashboard.run(args)


# --- schema -------------------------------------------------------------------


def cmd_schema(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f"mcu-bridge schema: --out {out} is a file; give a directory", file=sys.stderr)
        return 2
    from ..common.schemas import schemas

    docs = schemas()
    try:
        out.mkdir(parents=True, exist_ok=True)
        for name, schema in docs.items():
            (out / f"{name}.json").write_text(json.dumps(schema, indent=2, sort_keys=True) + "\n")
    except OSError as e:
        print(f"mcu-bridge schema: cannot write to {out}: {e.strerror or e}", file=sys.stderr)
        return 1
    print(f"wrote {len(docs)} schemas to {out}/")
    return 0


# --- simulate -----------------------------------------------------------------


def cmd_simulate(args: argparse.Namespace) -> int:
    from ..sim import standalone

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
    from ..sim import standalone

    standalone.add_arguments(p)
    p.set_defaults(func=cmd_simulate)

    from ..client.settings import positive_number, positive_seconds

    p = sub.add_parser(
        "call",
        help="send one command (or repeat it with --rate) and print the reply",
        description="Send a command to the bridge and print its reply (JSON). Exit 0 on success, "
        "1 on an error reply or when no bridge answers, 2 for bad arguments.",
        epilog=_call_reference(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("command", metavar="COMMAND", help="command name, e.g. inverse_kinematics (listed below)")
    p.add_argument("fields", nargs="*", metavar="FIELD=VALUE", help="arguments, values parsed as JSON; or one JSON object")
    p.add_argument("--rate", type=positive_number, metavar="HZ", help="repeat at this rate until Ctrl-C, --duration or --count (a motion command ends with a stop)")
    p.add_argument("--duration", type=positive_seconds, metavar="SECONDS", help="with --rate: repeat for this long")
    p.add_argument("--count", type=_positive_int, metavar="N", help="with --rate: send this many times")
    _add_client_arguments(p)
    p.set_defaults(func=cmd_call)

    p = sub.add_parser(
        "watch",
        help="print what the bridge publishes",
        description="Print samples as JSON lines {key, value, seq, rx_ns} (liveliness keys: {key, event}), "
        "or a live view of the robot on a terminal.",
        epilog=_keys_help(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("key", nargs="?", default="**", help="key below the prefix (default: everything; listed below)")
    p.add_argument("--count", type=_positive_int, default=0, help="exit after this many samples (default: never)")
    live = p.add_mutually_exclusive_group()
    live.add_argument("--live", dest="live", action="store_const", const=True, default=None, help="live view (data or status)")
    live.add_argument("--json", dest="live", action="store_const", const=False, help="JSON lines even on a terminal")
    _add_client_arguments(p, timeout=False)
    p.add_argument(
        "--timeout",
        type=positive_seconds,
        default=None,
        metavar="SECONDS",
        help="exit 1 after this long without a sample (default: 5 with --count, else wait)",
    )
    p.set_defaults(func=cmd_watch)

    from . import tools as tools_cli

    tools_cli.add_parsers(sub)  # list, teleop, record, replay (issue 14)

    p = sub.add_parser("status", help="print the bridge status (--prefix '*': every robot)")
    _add_client_arguments(p)
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("dashboard", help="serve a web dashboard and PID tuner for one robot")
    from .. import dashboard

    dashboard.add_arguments(p)
    _add_client_arguments(p)
    p.set_defaults(func=cmd_dashboard)

    from ..fleet import certs  # issue 16: `certs` and `router`
    from ..fleet import router as zenoh_router

    p = sub.add_parser("certs", help="a fleet's CA and identities for mutual TLS (see README, Security)")
    certs.add_arguments(p)
    p.set_defaults(func=certs.run)
    p = sub.add_parser("router", help="run a Zenoh router (with --secure DIR: mTLS and access control)")
    zenoh_router.add_arguments(p)
    p.set_defaults(func=zenoh_router.run)

    p = sub.add_parser("schema", help="write JSON Schemas of every payload and command")
    p.add_argument("--out", default="schemas", help="directory (default: schemas)")
    p.set_defaults(func=cmd_schema)
    return parser


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be 1 or more, got {text!r}")
    return value


def _call_reference() -> str:
    from .call import command_reference

    return command_reference()


def _keys_help() -> str:
    from .watch import keys_help

    return keys_help()


def main(argv: list[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        from ..client.settings import resolve_client_arguments

        # Client commands get their prefix and endpoints from the same
        # sources as `run` (flags, MCU_BRIDGE_*, --config FILE) before they start.
        resolve_client_arguments(args)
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
