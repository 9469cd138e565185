"""msgspec Structs for every frame the MCU sends.

These classes are the single definition of each message: the decoder builds
them, `msgspec.json.encode` turns them into the contract's JSON shapes, and
`msgspec.json.schema` turns them into JSON Schemas for other languages.
Field names follow the public reference page (see PROTOCOL.md).
"""

from __future__ import annotations

import math
from typing import Annotated

import msgspec

#: A float32 from the wire. The firmware can send NaN or infinity (a failed
#: sensor, an uninitialised flash field); JSON has neither, so msgspec writes
#: `null`, and the schema says so. Decoders of published JSON turn null back
#: into NaN (`decode_frame_json`), so a Struct always holds a float.
NULL_MEANS_NAN = "null: NaN or infinity on the wire"
Real = Annotated[float, msgspec.Meta(description=NULL_MEANS_NAN)]  # schema.py adds "null" to its type

# Fixed lengths, stated for the JSON Schema (and for clients that decode
# payloads with these Structs); the decoder builds them from the wire layout.
Floats3 = Annotated[list[Real], msgspec.Meta(min_length=3, max_length=3)]
Floats4 = Annotated[list[Real], msgspec.Meta(min_length=4, max_length=4)]
Floats9 = Annotated[list[Real], msgspec.Meta(min_length=9, max_length=9)]
Ccr4 = Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(min_length=4, max_length=4)]
Gains = Annotated[list[Floats4], msgspec.Meta(min_length=3, max_length=3, description="[level][motor]")]

# gc=False: frames hold only floats, ints, bools and lists of those, so they
# can never be part of a reference cycle; skipping GC tracking makes the
# 100 Hz stream cheaper to allocate and free.


class McuDof(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """A planar pose or velocity: x, y (m or m/s) and rotation (rad or rad/s)."""

    x: Real
    y: Real
    rotation: Real


class McuPower(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """One battery: voltage (V) and current (A)."""

    voltage: Real
    current: Real


class McuAxis(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """A three-axis IMU reading."""

    x: Real
    y: Real
    z: Real


class McuImuData(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """The IMU block of the 2026-02 McuData frame."""

    accelerometer: McuAxis
    accelerometer_covariance: McuAxis
    gyroscope: McuAxis
    gyroscope_covariance: McuAxis
    magnetometer: McuAxis
    magnetometer_covariance: McuAxis


class McuData(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """Telemetry, sent unsolicited on every PID tick (100 Hz)."""

    response_time: int
    transform: McuDof
    forward_kinematic: McuDof
    motors_target_velocity: Floats4
    motors_desired_velocity: Floats4
    motors_actual_velocity: Floats4
    motors_ccr: Ccr4
    battery1: McuPower
    battery2: McuPower
    software_emergency_stop_enabled: bool
    hardware_emergency_stop_enabled: bool
    battery_low_emergency_stop_enabled: bool
    # None on the 2025-11 firmware, which sends no IMU block.
    imu: McuImuData | None = None


class McuSerialNumber(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """Reply to `get_serial_number`."""

    serial_number: Annotated[str, msgspec.Meta(pattern="^[0-9A-F]{24}$")]
    serial_number1: int
    serial_number2: int
    serial_number3: int


class McuPid(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """Reply to `get_pid`. `p`, `i`, `d` are indexed [level][motor]."""

    pid_speed: Floats3
    p: Gains
    i: Gains
    d: Gains
    motors_maximum_speed: Floats4


class McuMagCalibrationData(msgspec.Struct, gc=False, forbid_unknown_fields=True):
    """Reply to `get_mag_calibration` (2026-02 firmware)."""

    hard_iron_max: Floats3
    hard_iron_min: Floats3
    soft_iron_matrix: Floats9


Frame = McuData | McuSerialNumber | McuPid | McuMagCalibrationData

#: The type byte of each frame class, and its Zenoh key below the prefix.
FRAME_TYPE_BYTE: dict[type, bytes] = {
    McuData: b"D",
    McuSerialNumber: b"S",
    McuPid: b"P",
    McuMagCalibrationData: b"G",
}
FRAME_KEY: dict[type, str] = {
    McuData: "data",
    McuSerialNumber: "serial_number",
    McuPid: "pid",
    McuMagCalibrationData: "mag_calibration",
}


def serial_number_string(word1: int, word2: int, word3: int) -> str:
    """The printable serial number: three words as 8 upper-case hex digits each."""
    return f"{word1:08X}{word2:08X}{word3:08X}"


_typed_decoders: dict[type, msgspec.json.Decoder] = {}


def _nan_for_null(obj):
    if obj is None:
        return math.nan
    if isinstance(obj, list):
        return [_nan_for_null(v) for v in obj]
    if isinstance(obj, dict):
        return {k: (v if k == "imu" and v is None else _nan_for_null(v)) for k, v in obj.items()}
    return obj


def decode_frame_json(data: bytes, type: type):
    """A published frame (JSON) back into its Struct. A `null` where the
    wire had NaN or infinity becomes NaN; the fast path is one typed decode,
    the slow one runs only for the rare frame that carries a null."""
    dec = _typed_decoders.get(type)
    if dec is None:
        dec = _typed_decoders[type] = msgspec.json.Decoder(type)
    try:
        return dec.decode(data)
    except msgspec.ValidationError:
        raw = msgspec.json.decode(data)
        return msgspec.convert(_nan_for_null(raw), type)
