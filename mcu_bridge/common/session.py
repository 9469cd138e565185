"""The Zenoh session every part of mcu-bridge opens the same way: the
default endpoint, the environment prefix, the one error type of bad
configuration, and `zenoh_config`, which builds a `zenoh.Config` from a file
and options with multicast scouting off unless asked for."""

from __future__ import annotations

import json

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_PREFIX = "MCU_BRIDGE_"


class ConfigError(ValueError):
    """Bad configuration: the CLI prints the message on one line and exits 2."""


def zenoh_config(
    *,
    mode: str = "peer",
    connect: list[str] | None = None,
    listen: list[str] | None = None,
    config_file: str | None = None,
    multicast_scouting: bool = False,
    explicit: frozenset[str] | None = None,
):
    """A `zenoh.Config`. With a config file, only explicitly given options
    override it (None for `explicit` means all given ones do); scouting
    follows `multicast_scouting` always, so a partial file cannot turn on
    multicast by leaving it out."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    except Exception as e:  # zenoh raises its own ZError with a readable message
        raise ConfigError(f"zenoh config file {config_file}: {e}") from None
    if problem := unreadable_tls_file(config_file, listen or [], connect or []):  # clients too
        raise ConfigError(problem)

    def wanted(name: str) -> bool:
        return not config_file or explicit is None or f"zenoh.{name}" in explicit

    try:
        if wanted("mode"):
            conf.insert_json5("mode", json.dumps(mode))
        if connect is not None and wanted("connect"):
            conf.insert_json5("connect/endpoints", json.dumps(connect))
        if listen is not None and wanted("listen"):
            conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(multicast_scouting))
    except Exception as e:
        raise ConfigError(f"invalid zenoh option: {e}") from None
    return conf



_TLS_FILES = {
    "root_ca_certificate": None,
    "listen_certificate": "listen",
    "listen_private_key": "listen",
    "connect_certificate": "connect",
    "connect_private_key": "connect",
}


def unreadable_tls_file(config_file: str | None, listen: list[str] = (), connect: list[str] = ()) -> str | None:
    """One line naming the first TLS certificate or key the Zenoh config
    file points at that cannot be read, when a tls/ or quic/ endpoint will
    use it; None when all is well (or the file has no TLS). Zenoh itself
    would fail later, with a message full of Rust source paths."""
    if not config_file:
        return None
    import zenoh

    try:
        conf = zenoh.Config.from_file(config_file)
        tls = json.loads(conf.get_json("transport/link/tls"))
        ends = {
            "listen": list(listen) + _endpoints(conf, "listen/endpoints"),
            "connect": list(connect) + _endpoints(conf, "connect/endpoints"),
        }
    except Exception:
        return None  # not our question: the config loader reports a bad file
    secure = {side: any(e.split("/", 1)[0] in ("tls", "quic") for e in es) for side, es in ends.items()}
    for key, side in _TLS_FILES.items():
        path = tls.get(key)
        if not path or not (secure["listen"] or secure["connect"]) or (side and not secure[side]):
            continue
        try:
            with open(path, "rb") as f:
                f.read(1)
        except OSError as e:
            return f"TLS {key.replace('_', ' ')} {path} (from {config_file}) cannot be read: {e.strerror}"
    return None


def _endpoints(conf, key: str) -> list[str]:
    value = json.loads(conf.get_json(key))
    if isinstance(value, dict):  # per-mode endpoints: {"router": [...], "peer": [...]}
        return [e for v in value.values() for e in v]
    return list(value or [])
