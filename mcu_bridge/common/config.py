"""Configuration of `mcu-bridge run`: defaults < TOML file < environment < flags.

Every option has one definition here (`OPTIONS`), from which the TOML keys,
the `MCU_BRIDGE_<OPTION>` environment variables, the CLI flags and the
documentation in `config/mcu-bridge.toml` all follow.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import msgspec

from ..protocol import REVISION_2025_11, REVISION_2026_02
from .session import (
    DEFAULT_ENDPOINT,
    ENV_PREFIX,
    ConfigError,
    unreadable_tls_file,
    zenoh_config,
)

#: A watchdog that waits longer than this is no watchdog.
MAX_MOTION_TIMEOUT = 60.0


class ZenohOptions(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The `[zenoh]` table, passed through to `zenoh.Config`."""

    mode: Literal["peer", "client", "router"] = "peer"
    connect: list[str] = []
    listen: list[str] = msgspec.field(default_factory=lambda: [DEFAULT_ENDPOINT])
    #: A full Zenoh JSON5 config (TLS, access control, routers...). The
    #: options above are applied on top of it when they are set explicitly.
    config_file: str | None = None
    #: Off by default: a robot should not announce itself on every LAN it joins.
    multicast_scouting: bool = False


class Ros2Options(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    """The `[ros2]` table: the upstream agent's topics over rmw_zenoh (mcu_bridge/ros2/)."""

    enabled: bool = False
    #: Unset: $ROS_DOMAIN_ID, else 0 (resolved by load_config).
    domain_id: int = 0
    namespace: str = ""
    node_name: str = "lgdxrobot2_agent_node"
    frame_odom: str = "odom"
    frame_base: str = "base_link"
    #: Off as upstream: the nav stack's robot_localization publishes odom->base_link.
    publish_tf: bool = False
    #: cmd_vel as geometry_msgs/TwistStamped instead of Twist.
    cmd_vel_stamped: bool = False


class BridgeConfig(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    port: str = "auto"
    prefix: str = "mcu"
    motion_timeout: float = 0.5
    read_only: bool = False
    simulate: bool = False
    simulate_revision: Literal["2025-11", "2026-02"] = REVISION_2025_11
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    get_attempts: int = 3
    get_interval: float = 0.25
    write_timeout: float = 1.0
    reset_transform_on_connect: bool = False
    reconnect_max_backoff: float = 2.0
    silence_timeout: float = 0.0
    status_interval: float = 1.0
    data_congestion: Literal["drop", "block"] = "drop"
    reply_congestion: Literal["drop", "block"] = "block"
    zenoh: ZenohOptions = msgspec.field(default_factory=ZenohOptions)
    ros2: Ros2Options = msgspec.field(default_factory=Ros2Options)
    #: Options given explicitly (file, env or flag), as "name" or "zenoh.name".
    explicit: frozenset[str] = frozenset()


@dataclass(frozen=True)
class Option:
    name: str  # the TOML key; "zenoh.x" lives in the [zenoh] table, "ros2.x" in [ros2]
    kind: str  # "str", "float", "int", "bool", "list", "choice"
    help: str
    flag: str | None = None  # CLI flag, when it has one
    choices: tuple[str, ...] = ()

    @property
    def env(self) -> str:
        # Named like the flag where there is one (--zenoh-config -> MCU_BRIDGE_ZENOH_CONFIG).
        if self.name.startswith("ros2."):  # [ros2] keeps its table: MCU_BRIDGE_ROS2_DOMAIN_ID
            return ENV_PREFIX + self.name.replace(".", "_").upper()
        base = self.flag[2:] if self.flag else self.name.split(".")[-1]
        return ENV_PREFIX + base.replace("-", "_").upper()


OPTIONS: tuple[Option, ...] = (
    Option("port", "str", "serial device path, or 'auto' to find the MCU by USB id", "--port"),
    Option("prefix", "str", "Zenoh key prefix of this robot", "--prefix"),
    Option("motion_timeout", "float", "seconds without a motion command before the bridge stops the robot (0 disables)", "--motion-timeout"),
    Option("read_only", "bool", "refuse every motion and configuration command", "--read-only"),
    Option("simulate", "bool", "bridge the built-in virtual MCU instead of a serial port", "--simulate"),
    Option("simulate_revision", "choice", "firmware revision of the virtual MCU", "--simulate-revision", (REVISION_2025_11, REVISION_2026_02)),
    Option("log_level", "choice", "logging level", "--log-level", ("debug", "info", "warning", "error")),
    Option("get_attempts", "int", "requests sent for one get before it fails with timeout"),
    Option("get_interval", "float", "seconds to wait for a reply before asking again"),
    Option("write_timeout", "float", "seconds a serial write may take before the link is reset"),
    Option("reset_transform_on_connect", "bool", "send reset_transform after every (re)connect"),
    Option("reconnect_max_backoff", "float", "upper bound of the reconnect backoff (seconds)"),
    Option("silence_timeout", "float", "reopen the port after this many seconds without a frame (0 disables)"),
    Option("status_interval", "float", "seconds between periodic status publications"),
    Option("data_congestion", "choice", "Zenoh congestion control for <prefix>/data", None, ("drop", "block")),
    Option("reply_congestion", "choice", "Zenoh congestion control for reply frames (pid, serial_number, mag_calibration)", None, ("drop", "block")),
    Option("zenoh.mode", "choice", "Zenoh mode", "--mode", ("peer", "client", "router")),
    Option("zenoh.connect", "list", "Zenoh endpoint to connect to (repeatable; replaces the default)", "--connect"),
    Option("zenoh.listen", "list", "Zenoh endpoint to listen on (repeatable; replaces the default)", "--listen"),
    Option("zenoh.config_file", "str", "path of a full Zenoh JSON5 config", "--zenoh-config"),
    Option("zenoh.multicast_scouting", "bool", "enable Zenoh multicast scouting"),
    Option("ros2.enabled", "bool", "also speak ROS 2 (rmw_zenoh): the upstream agent's topics", "--ros2"),
    Option("ros2.domain_id", "int", "ROS domain id (default: $ROS_DOMAIN_ID, else 0)", "--ros2-domain-id"),
    Option("ros2.namespace", "str", "ROS namespace of the node and its topics (empty: none)", "--ros2-namespace"),
    Option("ros2.node_name", "str", "ROS node name"),
    Option("ros2.frame_odom", "str", "frame_id of agent/odom (and of tf)"),
    Option("ros2.frame_base", "str", "child_frame_id of agent/odom (and of tf), frame_id of agent/imu and agent/mag"),
    Option("ros2.publish_tf", "bool", "publish odom->base_link on /tf"),
    Option("ros2.cmd_vel_stamped", "bool", "cmd_vel is geometry_msgs/TwistStamped instead of Twist"),
)
OPTIONS_BY_NAME = {o.name: o for o in OPTIONS}

_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def _from_env(opt: Option, raw: str) -> Any:
    """Environment values are strings: convert by kind (lists are comma-separated)."""
    if opt.kind == "bool":
        low = raw.strip().lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ConfigError(f"{opt.env}={raw!r}: expected true or false")
    if opt.kind == "list":
        return [x.strip() for x in raw.split(",") if x.strip()]
    if opt.kind == "float":
        try:
            return float(raw)
        except ValueError:
            raise ConfigError(f"{opt.env}={raw!r}: expected a number") from None
    if opt.kind == "int":
        try:
            return int(raw)
        except ValueError:
            raise ConfigError(f"{opt.env}={raw!r}: expected an integer") from None
    return raw


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of `mcu-bridge run`; unset flags stay None so lower layers show through."""
    parser.add_argument("--config", metavar="FILE", help="TOML config file (default: $MCU_BRIDGE_CONFIG)")
    defaults = build_config({})
    for opt in OPTIONS:
        if not opt.flag:
            continue
        dest = opt.name.replace(".", "__")
        default = _default_of(defaults, opt.name)
        text = f"{opt.help} (default: {_show(default)}; env {opt.env})"
        if opt.kind == "bool":
            parser.add_argument(opt.flag, dest=dest, action="store_const", const=True, default=None, help=text)
        elif opt.kind == "list":
            parser.add_argument(opt.flag, dest=dest, action="append", default=None, metavar="ENDPOINT", help=text)
        elif opt.kind == "choice":
            parser.add_argument(opt.flag, dest=dest, choices=opt.choices, default=None, help=text)
        else:
            conv = {"float": float, "int": int}.get(opt.kind, str)
            metavar = {"float": "SECONDS" if "timeout" in opt.name else "NUMBER", "int": "N"}.get(opt.kind, "FILE" if "file" in opt.name else "VALUE")
            if opt.name == "port":
                metavar = "PATH|auto"
            elif opt.name == "prefix":
                metavar = "KEY"
            parser.add_argument(opt.flag, dest=dest, type=conv, default=None, metavar=metavar, help=text)


def _default_of(cfg: BridgeConfig, name: str):
    obj = cfg
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _show(value) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, list):
        return " ".join(value) if value else "none"
    return "none" if value is None else str(value)


def _flatten_toml(data: dict, source: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key in ("zenoh", "ros2"):
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: [{key}] must be a table")
            for sub, subval in value.items():
                out[f"{key}.{sub}"] = subval
        else:
            out[key] = value
    for name in out:
        if name not in OPTIONS_BY_NAME:
            raise ConfigError(f"{source}: unknown option {name!r}")
    return out


def load_config(
    args: argparse.Namespace | None = None,
    env: dict[str, str] | None = None,
    *,
    only: frozenset[str] | None = None,
) -> BridgeConfig:
    """Build the configuration from the layers. Raises ConfigError.
    `only`: the options a command uses (a router: its endpoints); the
    others keep their defaults, whatever the layers say of them (a robot's
    file or environment), though a name no option has is still an error."""
    env = dict(os.environ if env is None else env)
    values = _layered_values(args, env, only)
    if only is not None:
        values = {k: v for k, v in values.items() if k in only}
    return build_config(values)


def _layered_values(args: argparse.Namespace | None, env: dict[str, str], only: frozenset[str] | None) -> dict[str, Any]:
    values: dict[str, Any] = {}

    path = getattr(args, "config", None) or env.get(ENV_PREFIX + "CONFIG")
    if path:
        try:
            with open(path, "rb") as f:
                values.update(_flatten_toml(tomllib.load(f), path))
        except OSError as e:
            raise ConfigError(f"cannot read config file {path}: {e.strerror}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML: {e}") from None

    _check_env_names(env)
    for opt in OPTIONS:
        raw = env.get(opt.env)
        if raw is not None and raw != "" and (only is None or opt.name in only):
            values[opt.name] = _from_env(opt, raw)

    if args is not None:
        for opt in OPTIONS:
            value = getattr(args, opt.name.replace(".", "__"), None)
            if value is not None:
                values[opt.name] = value

    if "ros2.domain_id" not in values and env.get("ROS_DOMAIN_ID", "").strip():
        # As a ROS node would: the domain of the environment it runs in.
        raw = env["ROS_DOMAIN_ID"]
        try:
            values["ros2.domain_id"] = int(raw)
        except ValueError:
            raise ConfigError(f"ROS_DOMAIN_ID={raw!r}: expected an integer") from None
    return values


#: MCU_BRIDGE_* variables that are not options of `run`.
OTHER_ENV = frozenset({ENV_PREFIX + "CONFIG"})


def _check_env_names(env: dict[str, str]) -> None:
    """A misspelt MCU_BRIDGE_MOTION_TIMEOUT must not silently mean 'the
    default': unknown names are an error, like unknown TOML keys."""
    known = {o.env for o in OPTIONS} | OTHER_ENV
    unknown = sorted(k for k in env if k.startswith(ENV_PREFIX) and k not in known)
    if unknown:
        raise ConfigError(
            f"unknown environment variable {unknown[0]} (options are set with: {', '.join(sorted(known))})"
        )


def _check_finite(values: dict[str, Any]) -> None:
    # inf would silently disable a timeout (the watchdog among them) and
    # nan compares false with everything: neither is a setting.
    for name, value in values.items():
        opt = OPTIONS_BY_NAME.get(name)
        if opt is not None and opt.kind == "float" and isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"invalid configuration: {name} must be a finite number, got {value!r}")


def build_config(values: dict[str, Any]) -> BridgeConfig:
    """A validated BridgeConfig from flat option values ("zenoh.mode" style keys)."""
    _check_finite(values)
    top = {k: v for k, v in values.items() if not k.startswith(("zenoh.", "ros2."))}
    zen = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("zenoh.")}
    ros2 = {k.split(".", 1)[1]: v for k, v in values.items() if k.startswith("ros2.")}
    if ros2:
        top["ros2"] = ros2
    if zen.get("mode") == "client" and "listen" not in zen:
        # A client connects out and accepts no one: the default listener would
        # only collide with the next client-mode bridge on the same machine.
        zen["listen"] = []
    if zen:
        top["zenoh"] = zen
    try:
        cfg = msgspec.convert(top, BridgeConfig, strict=True)
    except msgspec.ValidationError as e:
        raise ConfigError(f"invalid configuration: {_readable(str(e))}") from None
    _check_ranges(cfg)
    return msgspec.structs.replace(cfg, explicit=frozenset(values))


def _readable(msg: str) -> str:
    # msgspec says "... - at `$.zenoh.mode`"; users know the option by its name.
    if " - at `$." in msg:
        text, _, where = msg.partition(" - at `$.")
        where = where.rstrip("`")
        opt = OPTIONS_BY_NAME.get(where)
        if opt is not None and opt.choices:
            text += f" (choices: {', '.join(opt.choices)})"
        return f"{where}: {text}"
    return msg


def _check_ranges(cfg: BridgeConfig) -> None:
    def need(cond: bool, what: str) -> None:
        if not cond:
            raise ConfigError(f"invalid configuration: {what}")

    need(
        cfg.motion_timeout == 0 or 0 < cfg.motion_timeout <= MAX_MOTION_TIMEOUT,
        f"motion_timeout must be 0 (off) or in (0, {MAX_MOTION_TIMEOUT:g}] seconds, got {cfg.motion_timeout:g}",
    )
    need(cfg.get_attempts >= 1, "get_attempts must be >= 1")
    need(cfg.get_interval > 0, "get_interval must be > 0")
    need(cfg.write_timeout > 0, "write_timeout must be > 0")
    need(cfg.reconnect_max_backoff > 0, "reconnect_max_backoff must be > 0")
    need(cfg.silence_timeout >= 0, "silence_timeout must be >= 0")
    need(cfg.status_interval > 0, "status_interval must be > 0")
    need(bool(cfg.port), "port must not be empty")
    need(valid_prefix(cfg.prefix), f"prefix {cfg.prefix!r} is not a valid Zenoh key (no '*', '$', '?', '#', empty chunks or leading/trailing '/')")
    if cfg.zenoh.config_file and not Path(cfg.zenoh.config_file).is_file():
        raise ConfigError(f"zenoh config file not found: {cfg.zenoh.config_file}")
    if problem := unreadable_tls_file(cfg.zenoh.config_file, cfg.zenoh.listen, cfg.zenoh.connect):
        raise ConfigError(problem)
    _check_ros2(cfg.ros2, need)


def _check_ros2(r: Ros2Options, need) -> None:
    # ROS's own rules for names, so that the graph tools accept the node.
    ros_name = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
    need(0 <= r.domain_id <= 232, "ros2.domain_id must be 0..232 (ROS domain ids)")
    need(bool(ros_name.match(r.node_name)), f"ros2.node_name {r.node_name!r} is not a ROS name (letters, digits, _; not starting with a digit)")
    parts = [p for p in r.namespace.split("/") if p]
    need(all(ros_name.match(p) for p in parts), f"ros2.namespace {r.namespace!r} is not a ROS namespace (/a/b, each part letters, digits, _)")
    need(bool(r.frame_odom) and bool(r.frame_base), "ros2.frame_odom and ros2.frame_base must not be empty")
    if r.enabled:
        import importlib.util

        missing = [m for m in ("rosbags", "xxhash") if importlib.util.find_spec(m) is None]
        need(not missing, f"ros2.enabled needs the ros2 extra ({', '.join(missing)} missing): pip install 'mcu-bridge[ros2]' (from a checkout: pip install '.[ros2]')")


def valid_prefix(prefix: str) -> bool:
    if not prefix or prefix.startswith("/") or prefix.endswith("/"):
        return False
    if any(c in prefix for c in "*$?#"):
        return False
    return all(prefix.split("/"))


def bridge_zenoh_config(cfg: BridgeConfig):
    z = cfg.zenoh
    explicit = frozenset(n for n in cfg.explicit if n.startswith("zenoh."))
    return zenoh_config(
        mode=z.mode,
        connect=z.connect,
        listen=z.listen,
        config_file=z.config_file,
        multicast_scouting=z.multicast_scouting,
        explicit=explicit,
    )
