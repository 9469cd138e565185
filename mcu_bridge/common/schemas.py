"""Every JSON Schema the project publishes, by name: the protocol's messages
and commands, the status document and the two reply documents."""

from __future__ import annotations


def schemas() -> dict[str, dict]:
    from ..protocol import all_schemas
    from .requests import ErrorReply, OkReply
    from .status import BridgeStatus

    return all_schemas({"status": BridgeStatus, "reply.error": ErrorReply, "reply.ok": OkReply})
