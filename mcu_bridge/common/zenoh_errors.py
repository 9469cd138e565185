"""Zenoh's errors in the words of a user: one plain line each, and an exit code.

Zenoh raises `ZError` (or a `Json5Err` inside a config error) whose text
ends in a Rust source path. The common cases have a cause the user can act
on; this module names it. Pure functions over strings: no Zenoh import.
"""

from __future__ import annotations

import re

#: Exit codes of the CLI: a runtime failure, a usage error.
RUNTIME, USAGE = 1, 2

#: Link protocols whose address is HOST:PORT.
_HOST_PORT = {"tcp", "udp", "tls", "quic", "ws"}
_OTHER = {"unixsock-stream", "unixpipe", "serial", "vsock"}

_RUST_TAIL = re.compile(r"\s+at /\S+\.rs:\d+\.?")


class EndpointError(ValueError):
    """A malformed Zenoh endpoint (a usage error)."""


def check_endpoint(endpoint: str) -> str:
    """`endpoint` if it looks like `tcp/HOST:PORT` (or another Zenoh link
    protocol); EndpointError naming the value otherwise."""
    text = str(endpoint)
    proto, sep, rest = text.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or not address:
        raise EndpointError(f"endpoint must look like tcp/HOST:PORT, got {text!r}")
    if proto in _OTHER:
        return text
    if proto not in _HOST_PORT:
        raise EndpointError(
            f"endpoint {text!r}: unknown protocol {proto!r} (use tcp/HOST:PORT; also {', '.join(sorted(_HOST_PORT - {'tcp'}))})"
        )
    host, colon, port = address.rpartition(":")
    if not colon or not host:
        raise EndpointError(f"endpoint must look like {proto}/HOST:PORT, got {text!r}")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise EndpointError(f"endpoint {text!r}: port must be a number 1..65535, got {port!r}")
    return text


def strip_rust(text: str) -> str:
    """The message without Zenoh's ` at /root/.cargo/...rs:N` tails."""
    return _RUST_TAIL.sub("", text).strip()


#: A second bridge on one machine needs its own port and its own prefix: the
#: same prefix on two ports looks like one robot to a fleet router.
_SECOND_BRIDGE = "(for a second bridge: --listen another port and --prefix another name)"


def plain_error(exc: BaseException, *, connect: list[str] | None = None) -> tuple[int, str]:
    """(exit code, one line) for an exception from opening or using Zenoh."""
    text = str(exc)
    m = re.search(r"Unable to connect to any of \[(.*?)\]", text)
    if m:
        eps = re.findall(r"(?:Single\()?([a-z-]+/[^\s,()\]]+)\)?", m.group(1)) or list(connect or [])
        return RUNTIME, f"no bridge reachable at {', '.join(eps)} (is `mcu-bridge run` running there? check --connect)"
    m = re.search(r"bound to ([a-z]+/\S+?):? \[.*Address already in use", text, re.S)
    if m:
        ep = m.group(1)
        return RUNTIME, f"port {ep.rsplit(':', 1)[-1]} already in use ({ep}): is another bridge running? {_SECOND_BRIDGE}"
    if "Address already in use" in text:
        return RUNTIME, f"a listen port is already in use: is another bridge running? {_SECOND_BRIDGE}"
    m = re.search(r"bound to ([a-z]+/\S+?):? \[.*Cannot assign requested address", text, re.S)
    if m:
        return USAGE, f"cannot listen on {m.group(1)}: no such address on this machine"
    m = re.search(r"Endpoints must be of the form [^:]*: (\S+)", text)
    if m:
        return USAGE, f"endpoint must look like tcp/HOST:PORT, got {m.group(1)!r}"
    if "Json5Err" in text or "json5" in text.lower():
        m = re.search(r'msg: "(.*?)"', text, re.S)
        inner = strip_rust(m.group(1)) if m else strip_rust(text)
        return USAGE, f"invalid Zenoh configuration: {inner}"
    if isinstance(exc, EndpointError):
        return USAGE, text
    name = type(exc).__name__
    line = strip_rust(text).splitlines()[0] if text.strip() else name
    return RUNTIME, line if name in ("ZError", "ConfigError") else f"{name}: {line}"
