"""JSON Schemas for every payload and command, generated from the Structs."""

from __future__ import annotations

import msgspec

from .commands import COMMAND_TYPES
from .messages import (
    NULL_MEANS_NAN,
    McuData,
    McuMagCalibrationData,
    McuPid,
    McuSerialNumber,
)

MESSAGE_TYPES = {
    "data": McuData,
    "serial_number": McuSerialNumber,
    "pid": McuPid,
    "mag_calibration": McuMagCalibrationData,
}


def _nullable_reals(node):
    """A `Real` (a wire float32) is published as null when it is NaN or
    infinite: say so in its type. msgspec has no per-field type override,
    so the annotation's description marks the fields."""
    if isinstance(node, dict):
        if node.get("type") == "number" and node.get("description") == NULL_MEANS_NAN:
            node["type"] = ["number", "null"]
        for value in node.values():
            _nullable_reals(value)
    elif isinstance(node, list):
        for value in node:
            _nullable_reals(value)
    return node


def _with_id(schema: dict, name: str, title: str) -> dict:
    out = {"$schema": "https://json-schema.org/draft/2020-12/schema", "$id": f"mcu-bridge/{name}.json"}
    out["title"] = title
    out.update(_nullable_reals(schema))
    return out


def all_schemas(extra: dict[str, type] | None = None) -> dict[str, dict]:
    """File name (without .json) -> JSON Schema, for messages, commands and any
    extra Structs (the bridge adds its status and error documents)."""
    out: dict[str, dict] = {}
    for key, cls in MESSAGE_TYPES.items():
        out[f"message.{key}"] = _with_id(msgspec.json.schema(cls), f"message.{key}", cls.__name__)
    for cls in COMMAND_TYPES:
        out[f"command.{cls.name}"] = _with_id(
            msgspec.json.schema(cls), f"command.{cls.name}", f"arguments of {cls.name}"
        )
    for key, cls in (extra or {}).items():
        out[key] = _with_id(msgspec.json.schema(cls), key, cls.__name__)
    return out
