"""Zenoh query -> validated Command, and the error document. Sans-IO.

Kept apart from the Zenoh shell so the parser can be tested and fuzzed on
plain bytes and strings.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

import msgspec

from ..protocol import COMMANDS, Command, CommandError, parse_command, valid_as_is

#: Larger payloads are refused before parsing: no command needs more than ~200 bytes.
MAX_PAYLOAD = 64 * 1024

ErrorCode = Literal["invalid_request", "not_connected", "timeout", "read_only", "shutting_down", "busy", "internal"]


class ErrorReply(msgspec.Struct):
    """Body of every error reply (`reply_err`)."""

    error: ErrorCode
    message: str


class OkReply(msgspec.Struct):
    """Body of the reply to every command that has no frame to return."""

    ok: bool = True


class RequestError(Exception):
    """A request that fails with one of the contract's error codes."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message

    def to_json(self) -> bytes:
        return msgspec.json.encode(ErrorReply(self.code, self.message))


_json = msgspec.json.Decoder()


def _decode_json(data: bytes | str, what: str):
    try:
        return _json.decode(data)
    except msgspec.DecodeError as e:
        raise RequestError("invalid_request", f"{what} is not valid JSON: {e}") from None
    except RecursionError:
        raise RequestError("invalid_request", f"{what} is nested too deeply") from None


def request_arguments(payload: bytes | None, parameters: Mapping[str, str] | None) -> dict:
    """The argument object of a query: its JSON payload if non-empty, else its
    selector parameters with each value parsed as JSON."""
    if payload:
        if len(payload) > MAX_PAYLOAD:
            raise RequestError("invalid_request", f"payload too large ({len(payload)} bytes, limit {MAX_PAYLOAD})")
        try:
            text = payload.decode("utf-8")
        except UnicodeDecodeError as e:
            raise RequestError("invalid_request", f"payload is not UTF-8 (byte {e.start})") from None
        if not text.strip():
            raise RequestError("invalid_request", "payload is blank: send a JSON object, or nothing")
        value = _decode_json(text, "payload")
        if not isinstance(value, dict):
            raise RequestError("invalid_request", f"payload must be a JSON object, got {_json_type(value)}")
        return value
    args: dict = {}
    for key, raw in (parameters or {}).items():
        if key.startswith("_"):
            continue  # Zenoh reserves "_"-prefixed parameters (e.g. _time)
        if len(raw) > MAX_PAYLOAD:
            raise RequestError("invalid_request", f"parameter '{key}' too large")
        try:
            args[key] = _json.decode(raw)
        except msgspec.DecodeError as e:
            raise RequestError("invalid_request", f"parameter '{key}': {raw[:40]!r} is not a JSON value ({e})") from None
        except RecursionError:
            raise RequestError("invalid_request", f"parameter '{key}' is nested too deeply") from None
    return args


def _json_type(value) -> str:
    return {list: "an array", str: "a string", bool: "a boolean", int: "a number", float: "a number"}.get(
        type(value), "null" if value is None else type(value).__name__
    )


#: A decoder straight into each command's Struct: the usual request in one
#: C call, instead of JSON -> dict -> the validator's checks -> Struct.
_decoders = {name: msgspec.json.Decoder(cls) for name, cls in COMMANDS.items()}


def parse_request(name: str, payload: bytes | None, parameters: Mapping[str, str] | None) -> Command:
    """The validated command for a query on `<prefix>/cmd/<name>`. Raises RequestError."""
    if payload and len(payload) <= MAX_PAYLOAD and name in _decoders:
        # The short way, for a payload that decodes straight into the
        # command and needs nothing of the validator (`valid_as_is`).
        # Anything else, a mistake included, goes the long way below, which
        # decides alike and words the error.
        try:
            cmd = _decoders[name].decode(payload)
        except (msgspec.DecodeError, RecursionError):  # (ValidationError is a DecodeError)
            pass
        else:
            if valid_as_is(cmd):
                return cmd
    args = request_arguments(payload, parameters)
    try:
        return parse_command(name, args)
    except CommandError as e:
        raise RequestError("invalid_request", str(e)) from None
