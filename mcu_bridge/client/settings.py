"""Where the client commands (call, watch, status, list, teleop, record,
replay, dashboard, foxglove, exporter) find the bridge: the same sources as `mcu-bridge run`.

`--config FILE` / `MCU_BRIDGE_CONFIG`, `MCU_BRIDGE_PREFIX`,
`MCU_BRIDGE_CONNECT`, `MCU_BRIDGE_ZENOH_CONFIG`, then the flags, in the
bridge's precedence (flags over environment over the file). A robot's own
config file therefore points its clients at it: the bridge's `connect`
endpoints when it runs in client mode (the router), else its `listen`
endpoints (a wildcard host read as this machine).

`replay` stands in for a bridge (`serve=True`): it reads the `[zenoh]`
table as `run` does (`mode`, `listen`, `connect`, also `MCU_BRIDGE_MODE`
and `MCU_BRIDGE_LISTEN`), and takes a prefix only when one is given (flag,
environment or file), else it keeps the recorded ones. `mcu-bridge router`
takes its `listen`, `connect` and Zenoh config file from these sources too
(`bridge_sources`); it has no prefix.
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass

from ..common.config import BridgeConfig, load_config, valid_prefix
from ..common.session import DEFAULT_ENDPOINT, ENV_PREFIX, ConfigError
from ..common.zenoh_errors import EndpointError, check_endpoint


@dataclass(frozen=True)
class ClientSettings:
    prefix: str | None  # None only when serving: the recorded prefixes
    connect: list[str] | None  # None: the default endpoint, or the Zenoh config file's
    mode: str | None
    config_file: str | None
    timeout: float
    #: When serving (replay): the sources layered as `run` reads them; its
    #: [zenoh] table is the command's own (common.config.bridge_zenoh_config).
    bridge: BridgeConfig | None = None
    #: When serving: where the prefix came from ("flag", "environment", "config file"), None if nowhere.
    prefix_from: str | None = None


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0, the value named on error."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of seconds, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number of seconds > 0, got {text!r}")
    return value


def positive_number(text: str) -> float:
    """argparse type: a finite number > 0 (a rate, a speed), the value named on error."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"must be a number > 0, got {text!r}")
    return value


def add_client_arguments(
    p: argparse.ArgumentParser,
    *,
    prefix_help: str | None = None,
    timeout: bool = True,
    default_prefix: str | None = None,
    serve: bool = False,
) -> None:
    """The client flags. `main()` resolves them with the other sources
    (`resolve_client_arguments`) before the command runs, so a command can
    read `args.prefix`, `args.connect`, ... as final values. `serve`: the
    command stands in for a bridge (replay): also `--listen`, and the
    `[zenoh]` sources are its own (`client_settings`)."""
    p.set_defaults(_client_sources=True, _default_prefix=default_prefix, _serve=serve)
    if "--config" not in p._option_string_actions:  # a command may have its own --config
        p.add_argument("--config", metavar="FILE", help="the bridge's TOML config file: its prefix and endpoints (default: $MCU_BRIDGE_CONFIG)")
    p.add_argument(
        "--prefix",
        default=None,
        metavar="KEY",
        help=prefix_help or "key prefix of the robot (default: $MCU_BRIDGE_PREFIX, the config file's, or mcu)",
    )
    if serve:
        p.add_argument(
            "--listen", action="append", metavar="ENDPOINT",
            help=f"Zenoh endpoint to listen on, repeatable (default: $MCU_BRIDGE_LISTEN, the config file's, or {DEFAULT_ENDPOINT} in peer mode)",
        )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="Zenoh endpoint to connect to (a router), repeatable (default: $MCU_BRIDGE_CONNECT, the config file's, or none)"
        if serve
        else f"Zenoh endpoint of the bridge or a router, repeatable (default: $MCU_BRIDGE_CONNECT, the config file's, or {DEFAULT_ENDPOINT})",
    )
    mode_help = "$MCU_BRIDGE_MODE, the config file's, or peer, like the bridge" if serve else "client"
    p.add_argument("--mode", choices=("client", "peer"), default=None, help=f"Zenoh mode (default: {mode_help})")
    p.add_argument("--zenoh-config", metavar="FILE", help="full Zenoh JSON5 config (TLS, ...; default: $MCU_BRIDGE_ZENOH_CONFIG)")
    if timeout:
        p.add_argument("--timeout", type=positive_seconds, default=5.0, metavar="SECONDS", help="seconds to wait for a reply (default: 5)")


def _local(endpoint: str) -> str:
    # A bridge listening on every interface is reached here on loopback.
    for wild in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(f"/{wild}:", "/127.0.0.1:")
    return endpoint


#: The args attribute of each [zenoh] option's flag.
_ZENOH_FLAGS = {"mode": "mode", "listen": "listen", "connect": "connect", "config_file": "zenoh_config"}


def bridge_sources(
    args: argparse.Namespace,
    env: dict[str, str] | None = None,
    *,
    zenoh: tuple[str, ...] = ("connect", "config_file"),
    only_zenoh: bool = False,
) -> tuple[BridgeConfig, str | None]:
    """`run`'s layers (the --config file < MCU_BRIDGE_* < flags), with the
    flags in `args` of the [zenoh] options named in `zenoh`; and
    $MCU_BRIDGE_PREFIX, for the caller to resolve: a client may name a fleet
    with a wildcard, which a bridge's own prefix may not contain.
    `only_zenoh`: those options alone are read (a router: a robot's file or
    environment may say what it likes of the rest). Raises ConfigError (a
    usage error, exit 2)."""
    env = dict(os.environ if env is None else env)
    env_prefix = env.pop(ENV_PREFIX + "PREFIX", None) or None
    flags = {f"zenoh__{name}": getattr(args, _ZENOH_FLAGS[name], None) for name in zenoh}
    only = frozenset(f"zenoh.{name}" for name in zenoh) if only_zenoh else None
    return load_config(argparse.Namespace(config=getattr(args, "config", None), **flags), env, only=only), env_prefix


def _check_endpoints(endpoints) -> None:
    for ep in endpoints:
        try:
            check_endpoint(ep)
        except EndpointError as e:
            raise ConfigError(str(e)) from None


def client_settings(
    args: argparse.Namespace, env: dict[str, str] | None = None, *, default_prefix: str | None = None, serve: bool = False
) -> ClientSettings:
    """Resolve the sources. Raises ConfigError (a usage error, exit 2)."""
    cfg, env_prefix = bridge_sources(args, env, zenoh=tuple(_ZENOH_FLAGS) if serve else ("connect", "config_file"))
    explicit = cfg.explicit
    prefix = getattr(args, "prefix", None) or env_prefix
    timeout = getattr(args, "timeout", None) or 5.0
    if serve:
        # Only a prefix given somewhere replaces the recorded ones, not the
        # default `mcu`; where it came from is the command's to weigh (an
        # environment made for watching a fleet may hold a pattern).
        source = "flag" if getattr(args, "prefix", None) else "environment" if env_prefix else None
        if prefix is None and "prefix" in explicit:
            prefix, source = cfg.prefix, "config file"
        if source == "flag" and not valid_prefix(prefix):
            raise ConfigError(f"prefix {prefix!r} is not a Zenoh key to publish under (no '*', '$', '?', '#', empty chunks or leading/trailing '/')")
        z = cfg.zenoh
        _check_endpoints([*z.listen, *z.connect])
        return ClientSettings(prefix, list(z.connect), z.mode, z.config_file, timeout, bridge=cfg, prefix_from=source)
    if prefix is None:
        prefix = cfg.prefix if "prefix" in explicit or default_prefix is None else default_prefix
    if not prefix or prefix.startswith("/") or prefix.endswith("/") or "//" in prefix:
        raise ConfigError(f"prefix {prefix!r} is not a valid Zenoh key")

    connect: list[str] | None = None
    if "zenoh.connect" in explicit and cfg.zenoh.connect:
        connect = list(cfg.zenoh.connect)
    elif "zenoh.listen" in explicit and cfg.zenoh.listen and cfg.zenoh.mode != "client":
        connect = [_local(e) for e in cfg.zenoh.listen]
    _check_endpoints(connect or [])
    return ClientSettings(
        prefix=prefix,
        connect=connect,
        mode=getattr(args, "mode", None),
        config_file=cfg.zenoh.config_file,
        timeout=timeout,
    )


def resolve_client_arguments(args: argparse.Namespace) -> argparse.Namespace:
    """Write the resolved settings back into `args` (and keep them as
    `args.client_settings`). Raises ConfigError."""
    if getattr(args, "client_settings", None) is None and getattr(args, "_client_sources", False):
        s = client_settings(args, default_prefix=getattr(args, "_default_prefix", None), serve=getattr(args, "_serve", False))
        args.client_settings = s
        args.prefix, args.connect, args.zenoh_config = s.prefix, s.connect, s.config_file
    return args
