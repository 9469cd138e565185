"""The address a front end's own server listens on (`--listen HOST:PORT`
of `foxglove` and `exporter`): parsed once, shown once, and the one error
type for a server that cannot listen, with its exit code and its line."""

from __future__ import annotations

from .session import ConfigError


def parse_listen(text: str, default: str) -> tuple[str, int]:
    """HOST:PORT (IPv6 as [::1]:PORT). ConfigError (one line, exit 2) otherwise."""
    host, sep, port = text.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or "[" in host or "]" in host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--listen must look like HOST:PORT (e.g. {default}), got {text!r}")
    return host, int(port)


def show_address(host: str, port: int) -> str:
    """HOST:PORT as a URL has it (brackets around an IPv6 address)."""
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"


class ListenError(Exception):
    """The server could not listen: `code` is the exit code, `line` what to print."""

    def __init__(self, code: int, line: str) -> None:
        super().__init__(line)
        self.code = code
        self.line = line
