"""What the server advertises, named after the project's JSON Schemas: the
schema of each published key, and the request and reply schema of each
command. A schema is named as `mcu-bridge schema` names its file
(`message.data`, `status`, `command.get_pid`, `reply.ok`, ...), and its
text is that document."""

from __future__ import annotations

import json

import foxglove

from ..common.schemas import schemas
from ..protocol import COMMANDS, FRAME_KEY

#: Key below a bridge's prefix -> the schema of what it publishes there.
KEY_SCHEMAS: dict[str, str] = {**{key: f"message.{key}" for key in FRAME_KEY.values()}, "status": "status"}


def request_schema_name(command: str) -> str:
    return f"command.{command}"


def reply_schema_name(command: str) -> str:
    """A get replies with the frame it asked for; every other command with `{"ok": true}`."""
    reply = COMMANDS[command].reply
    return "reply.ok" if reply is None else f"message.{FRAME_KEY[reply]}"


class Catalog:
    """The project's schemas as Foxglove `Schema`s (encoding `jsonschema`)."""

    def __init__(self) -> None:
        self._docs = schemas()
        self._made: dict[str, foxglove.Schema] = {}

    def schema(self, name: str) -> foxglove.Schema:
        made = self._made.get(name)
        if made is None:
            data = json.dumps(self._docs[name], sort_keys=True, separators=(",", ":")).encode()
            made = self._made[name] = foxglove.Schema(name=name, encoding="jsonschema", data=data)
        return made
