"""Where the client commands (call, watch, status, list, teleop, record,
replay, dashboard, foxglove, exporter) find the bridge: the same sources as `mcu-bridge run`.

`--config FILE` / `MCU_BRIDGE_CONFIG`, `MCU_BRIDGE_PREFIX`,
`MCU_BRIDGE_CONNECT`, `MCU_BRIDGE_ZENOH_CONFIG`, then the flags, in the
bridge's precedence (flags over environment over the file). A robot's own
config file therefore points its clients at it: the bridge's `connect`
endpoints when it runs in client mode (the router), else its `listen`
endpoints (a wildcard host read as this machine).
"""

from __future__ import annotations

import argparse
import math
import os
from dataclasses import dataclass

from ..common.config import load_config
from ..common.session import DEFAULT_ENDPOINT, ENV_PREFIX, ConfigError
from ..common.zenoh_errors import EndpointError, check_endpoint


@dataclass(frozen=True)
class ClientSettings:
    prefix: str
    connect: list[str] | None  # None: the default endpoint, or the Zenoh config file's
    mode: str | None
    config_file: str | None
    timeout: float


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
    p: argparse.ArgumentParser, *, prefix_help: str | None = None, timeout: bool = True, default_prefix: str | None = None
) -> None:
    """The client flags. `main()` resolves them with the other sources
    (`resolve_client_arguments`) before the command runs, so a command can
    read `args.prefix`, `args.connect`, ... as final values."""
    p.set_defaults(_client_sources=True, _default_prefix=default_prefix)
    if "--config" not in p._option_string_actions:  # a command may have its own --config
        p.add_argument("--config", metavar="FILE", help="the bridge's TOML config file: its prefix and endpoints (default: $MCU_BRIDGE_CONFIG)")
    p.add_argument(
        "--prefix",
        default=None,
        metavar="KEY",
        help=prefix_help or "key prefix of the robot (default: $MCU_BRIDGE_PREFIX, the config file's, or mcu)",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint of the bridge or a router, repeatable (default: $MCU_BRIDGE_CONNECT, the config file's, or {DEFAULT_ENDPOINT})",
    )
    p.add_argument("--mode", choices=("client", "peer"), default=None, help="Zenoh mode (default: client)")
    p.add_argument("--zenoh-config", metavar="FILE", help="full Zenoh JSON5 config (TLS, ...; default: $MCU_BRIDGE_ZENOH_CONFIG)")
    if timeout:
        p.add_argument("--timeout", type=positive_seconds, default=5.0, metavar="SECONDS", help="seconds to wait for a reply (default: 5)")


def _local(endpoint: str) -> str:
    # A bridge listening on every interface is reached here on loopback.
    for wild in ("0.0.0.0", "[::]"):
        endpoint = endpoint.replace(f"/{wild}:", "/127.0.0.1:")
    return endpoint


def client_settings(args: argparse.Namespace, env: dict[str, str] | None = None, *, default_prefix: str | None = None) -> ClientSettings:
    """Resolve the sources. Raises ConfigError (a usage error, exit 2)."""
    env = dict(os.environ if env is None else env)
    # The prefix is resolved here, not by load_config: a client may name a
    # fleet with a wildcard, which a bridge's own prefix may not contain.
    env_prefix = env.pop(ENV_PREFIX + "PREFIX", None) or None
    ns = argparse.Namespace(
        config=getattr(args, "config", None),
        zenoh__connect=getattr(args, "connect", None),
        zenoh__config_file=getattr(args, "zenoh_config", None),
    )
    cfg = load_config(ns, env)
    explicit = cfg.explicit
    prefix = getattr(args, "prefix", None) or env_prefix
    if prefix is None:
        prefix = cfg.prefix if "prefix" in explicit or default_prefix is None else default_prefix
    if not prefix or prefix.startswith("/") or prefix.endswith("/") or "//" in prefix:
        raise ConfigError(f"prefix {prefix!r} is not a valid Zenoh key")

    connect: list[str] | None = None
    if "zenoh.connect" in explicit and cfg.zenoh.connect:
        connect = list(cfg.zenoh.connect)
    elif "zenoh.listen" in explicit and cfg.zenoh.listen and cfg.zenoh.mode != "client":
        connect = [_local(e) for e in cfg.zenoh.listen]
    for ep in connect or []:
        try:
            check_endpoint(ep)
        except EndpointError as e:
            raise ConfigError(str(e)) from None
    return ClientSettings(
        prefix=prefix,
        connect=connect,
        mode=getattr(args, "mode", None),
        config_file=cfg.zenoh.config_file,
        timeout=getattr(args, "timeout", None) or 5.0,
    )


def resolve_client_arguments(args: argparse.Namespace) -> argparse.Namespace:
    """Write the resolved settings back into `args` (and keep them as
    `args.client_settings`). Raises ConfigError."""
    if getattr(args, "client_settings", None) is None and getattr(args, "_client_sources", False):
        s = client_settings(args, default_prefix=getattr(args, "_default_prefix", None))
        args.client_settings = s
        args.prefix, args.connect, args.zenoh_config = s.prefix, s.connect, s.config_file
    return args
