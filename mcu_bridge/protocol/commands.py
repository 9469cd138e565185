"""Host -> MCU commands: one msgspec Struct each, validation, and encoding.

The Struct annotations are the single source of every rule: the validator
below reads them through `msgspec.inspect`, and `msgspec.json.schema` turns
the same annotations into the JSON Schema other clients validate against.
Validation runs before any byte exists, because the firmware's own checks
are off by one (motor 4, level 3 write past its arrays) and it accepts NaN.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping
from typing import Annotated, Any, ClassVar

import msgspec
import msgspec.inspect as mi
import msgspec.structs

from .messages import McuMagCalibrationData, McuPid, McuSerialNumber
from .wire import FLOAT32_MAX, HEADER

MOTOR_COUNT = 4
PID_LEVELS = 3

MotorIndex = Annotated[int, msgspec.Meta(ge=0, le=MOTOR_COUNT - 1, description="motor 0..3")]
PidLevel = Annotated[int, msgspec.Meta(ge=0, le=PID_LEVELS - 1, description="PID level 0..2")]
Float32 = Annotated[float, msgspec.Meta(ge=-FLOAT32_MAX, le=FLOAT32_MAX)]
Float3 = Annotated[list[Float32], msgspec.Meta(min_length=3, max_length=3)]
Float4 = Annotated[list[Float32], msgspec.Meta(min_length=4, max_length=4)]
Float9 = Annotated[list[Float32], msgspec.Meta(min_length=9, max_length=9)]


class CommandError(ValueError):
    """An invalid command: `field` names the argument (None for the command
    itself), `rule` says what it broke. The message says both."""

    def __init__(self, command: str | None, field: str | None, rule: str) -> None:
        self.command = command
        self.field = field
        self.rule = rule
        where = f"field '{field}'" if field else "command"
        prefix = f"{command}: " if command else ""
        super().__init__(f"{prefix}{where}: {rule}")


class Command(msgspec.Struct, forbid_unknown_fields=True, frozen=True, gc=False):
    """Base of every command. Subclasses set the class variables."""

    name: ClassVar[str]
    code: ClassVar[bytes]
    layout: ClassVar[struct.Struct]
    #: The frame the MCU answers with, for the three gets.
    reply: ClassVar[type | None] = None
    #: "motion", "configuration" or "get" (read-only mode refuses the first two).
    kind: ClassVar[str] = "configuration"

    def encode(self) -> bytes:
        """Validate, then return the wire bytes. Raises CommandError."""
        if valid_as_is(self):  # the usual case: a command parsed from a request
            return self._pack()
        return validate_command(self)._pack()

    def _pack(self) -> bytes:
        values = msgspec.structs.astuple(self)
        if _HAS_LISTS[type(self)]:
            flat: list[Any] = []
            for value in values:
                if isinstance(value, list):
                    flat.extend(value)
                else:
                    flat.append(value)
            values = flat
        return _PREFIXES[type(self)] + self.layout.pack(*values)

    @property
    def is_motion(self) -> bool:
        return self.kind == "motion"


class SoftwareEmergencyStop(Command):
    """Enable or release the software emergency stop."""

    name: ClassVar[str] = "software_emergency_stop"
    code: ClassVar[bytes] = b"E"
    layout: ClassVar[struct.Struct] = struct.Struct("<?")
    enabled: bool


class InverseKinematics(Command):
    """Drive the chassis: x, y (m/s) and rotation (rad/s)."""

    name: ClassVar[str] = "inverse_kinematics"
    code: ClassVar[bytes] = b"I"
    layout: ClassVar[struct.Struct] = struct.Struct("<3f")
    kind: ClassVar[str] = "motion"
    x: Float32
    y: Float32
    rotation: Float32


class Motor(Command):
    """Set one wheel's target velocity (rad/s)."""

    name: ClassVar[str] = "motor"
    code: ClassVar[bytes] = b"M"
    layout: ClassVar[struct.Struct] = struct.Struct("<Bf")
    kind: ClassVar[str] = "motion"
    motor: MotorIndex
    velocity: Float32


class SetPidSpeed(Command):
    """Wheel speeds (rad/s) at which the three PID levels apply."""

    name: ClassVar[str] = "set_pid_speed"
    code: ClassVar[bytes] = b"L"
    layout: ClassVar[struct.Struct] = struct.Struct("<3f")
    pid_speed: Float3


class GetPid(Command):
    """Ask for the PID settings; the MCU answers with a `P` frame."""

    name: ClassVar[str] = "get_pid"
    code: ClassVar[bytes] = b"P"
    layout: ClassVar[struct.Struct] = struct.Struct("<")
    reply: ClassVar[type | None] = McuPid
    kind: ClassVar[str] = "get"


class SetPid(Command):
    """Set the gains of one motor at one PID level."""

    name: ClassVar[str] = "set_pid"
    code: ClassVar[bytes] = b"Q"
    layout: ClassVar[struct.Struct] = struct.Struct("<BB3f")
    motor: MotorIndex
    level: PidLevel
    p: Float32
    i: Float32
    d: Float32


class SavePid(Command):
    """Write PID settings and maximum speeds to flash."""

    name: ClassVar[str] = "save_pid"
    code: ClassVar[bytes] = b"R"
    layout: ClassVar[struct.Struct] = struct.Struct("<")


class SetMotorMaximumSpeed(Command):
    """Maximum wheel speeds (rad/s). The firmware also zeroes the targets."""

    name: ClassVar[str] = "set_motor_maximum_speed"
    code: ClassVar[bytes] = b"V"
    layout: ClassVar[struct.Struct] = struct.Struct("<4f")
    speed: Float4


class GetSerialNumber(Command):
    """Ask for the serial number; the MCU answers with an `S` frame."""

    name: ClassVar[str] = "get_serial_number"
    code: ClassVar[bytes] = b"S"
    layout: ClassVar[struct.Struct] = struct.Struct("<")
    reply: ClassVar[type | None] = McuSerialNumber
    kind: ClassVar[str] = "get"


class ResetTransform(Command):
    """Zero the integrated odometry."""

    name: ClassVar[str] = "reset_transform"
    code: ClassVar[bytes] = b"T"
    layout: ClassVar[struct.Struct] = struct.Struct("<")


class SetMagCalibration(Command):
    """Set the magnetometer calibration (2026-02 firmware)."""

    name: ClassVar[str] = "set_mag_calibration"
    code: ClassVar[bytes] = b"W"
    layout: ClassVar[struct.Struct] = struct.Struct("<15f")
    hard_iron_max: Float3
    hard_iron_min: Float3
    soft_iron_matrix: Float9


class GetMagCalibration(Command):
    """Ask for the magnetometer calibration; answered with a `G` frame."""

    name: ClassVar[str] = "get_mag_calibration"
    code: ClassVar[bytes] = b"X"
    layout: ClassVar[struct.Struct] = struct.Struct("<")
    reply: ClassVar[type | None] = McuMagCalibrationData
    kind: ClassVar[str] = "get"


COMMAND_TYPES: tuple[type[Command], ...] = (
    SoftwareEmergencyStop,
    InverseKinematics,
    Motor,
    SetPidSpeed,
    GetPid,
    SetPid,
    SavePid,
    SetMotorMaximumSpeed,
    GetSerialNumber,
    ResetTransform,
    GetMagCalibration,
    SetMagCalibration,
)
#: Command classes by their contract name.
COMMANDS: dict[str, type[Command]] = {c.name: c for c in COMMAND_TYPES}
#: Command classes by their wire code byte.
COMMANDS_BY_CODE: dict[int, type[Command]] = {c.code[0]: c for c in COMMAND_TYPES}


# --- validation -----------------------------------------------------------

_FLOAT32 = struct.Struct("<f")


def _type_name(value: Any) -> str:
    """The JSON type of a value, and the value itself, so the message shows what was given."""
    if value is None:
        return "null"
    kind = {str: "string", bool: "boolean", int: "integer", float: "number", list: "list", tuple: "list", dict: "object"}.get(
        type(value), type(value).__name__
    )
    try:
        text = msgspec.json.encode(value).decode()
    except (TypeError, ValueError, msgspec.EncodeError):
        text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{kind} {text}"


def _check_float(cmd: str, field: str, value: Any, info: mi.FloatType) -> float:
    if type(value) not in (int, float):  # bool is an int subclass: refused on purpose
        raise CommandError(cmd, field, f"must be a number, got {_type_name(value)}")
    try:
        result = float(value)
    except OverflowError:
        raise CommandError(cmd, field, "must fit in a float32, got an integer too large") from None
    if not math.isfinite(result):
        raise CommandError(cmd, field, f"must be a finite number, got {result!r}")
    # The annotation's bounds (|x| <= FLOAT32_MAX), as the schema states them:
    # struct.pack alone would round values just above FLOAT32_MAX down to it.
    # Compare `value`, not `result`: an int just above the bound rounds down to it.
    if (info.ge is not None and value < info.ge) or (info.le is not None and value > info.le):
        raise CommandError(cmd, field, f"must fit in a float32 (|x| <= {FLOAT32_MAX:.7g}), got {result!r}")
    try:
        _FLOAT32.pack(result)
    except OverflowError:
        raise CommandError(cmd, field, f"must fit in a float32 (|x| <= {FLOAT32_MAX:.7g}), got {result!r}") from None
    return result


def _check_int(cmd: str, field: str, value: Any, info: mi.IntType) -> int:
    if type(value) is not int:
        raise CommandError(cmd, field, f"must be an integer, got {_type_name(value)}")
    if (info.ge is not None and value < info.ge) or (info.le is not None and value > info.le):
        raise CommandError(cmd, field, f"must be between {info.ge} and {info.le}, got {value}")
    return value


def _check_bool(cmd: str, field: str, value: Any, info: mi.BoolType) -> bool:
    if type(value) is not bool:
        raise CommandError(cmd, field, f"must be a boolean (true or false), got {_type_name(value)}")
    return value


def _check_list(cmd: str, field: str, value: Any, info: mi.ListType) -> list:
    if not isinstance(value, (list, tuple)):
        raise CommandError(cmd, field, f"must be a list of {info.min_length} numbers, got {_type_name(value)}")
    if len(value) != info.min_length:
        raise CommandError(cmd, field, f"must have exactly {info.min_length} items, got {len(value)}")
    item_type = _unwrap(info.item_type)
    check = _CHECKS[type(item_type)]
    return [check(cmd, f"{field}[{i}]", item, item_type) for i, item in enumerate(value)]


_CHECKS = {
    mi.FloatType: _check_float,
    mi.IntType: _check_int,
    mi.BoolType: _check_bool,
    mi.ListType: _check_list,
}

def _unwrap(info):
    # Meta(description=...) wraps the type in Metadata; the rules are inside.
    return info.type if isinstance(info, mi.Metadata) else info


# Field specs read once from the annotations: (name, check, type info).
_FIELDS: dict[type[Command], tuple[tuple[str, Any, Any], ...]] = {
    cls: tuple(
        (f.name, _CHECKS[type(_unwrap(f.type))], _unwrap(f.type)) for f in mi.type_info(cls).fields
    )
    for cls in COMMAND_TYPES
}


# The same annotations as plain (type, low, high, length) rules, for
# `valid_as_is`: a length for a list of float32s, else None.
def _plain_rule(info) -> tuple:
    if isinstance(info, mi.ListType):
        item = _unwrap(info.item_type)
        return (float, item.ge, item.le, info.min_length)
    lo, hi = getattr(info, "ge", None), getattr(info, "le", None)
    return ({mi.FloatType: float, mi.IntType: int, mi.BoolType: bool}[type(info)], lo, hi, None)


_PLAIN_RULES: dict[type[Command], tuple[tuple, ...]] = {
    cls: tuple(_plain_rule(info) for _, _, info in specs) for cls, specs in _FIELDS.items()
}
_HAS_LISTS = {cls: any(rule[3] is not None for rule in rules) for cls, rules in _PLAIN_RULES.items()}
_PREFIXES = {cls: HEADER + cls.code for cls in COMMAND_TYPES}


def _in(value: Any, typ: type, lo: Any, hi: Any) -> bool:
    if type(value) is not typ:
        return False
    if lo is None:
        return True
    if typ is float:
        # Strictly inside: a float at exactly +-FLOAT32_MAX may have been an
        # integer just above it (JSON integers widen to floats), which the
        # validator refuses; such a value goes the long way.
        return lo < value < hi
    return lo <= value <= hi


def valid_as_is(cmd: Any) -> bool:
    """Whether `validate_command` would return `cmd` exactly as it is: a
    known command whose every field already has its normalized type
    (float, int, bool, list of floats) well inside the annotation's bounds.
    A strict subset of what the validator accepts, and cheap, so the usual
    command skips the long way; any other value (an int for a float, a
    tuple, NaN, a bound itself, a subclass) is left to the validator, which
    normalizes it or raises."""
    rules = _PLAIN_RULES.get(type(cmd))
    if rules is None:
        return False
    for value, (typ, lo, hi, length) in zip(msgspec.structs.astuple(cmd), rules):
        if length is None:
            if not _in(value, typ, lo, hi):
                return False
        elif type(value) is not list or len(value) != length or not all(_in(v, typ, lo, hi) for v in value):
            return False
    return True


def command_type(name: Any) -> type[Command]:
    """The command class for a contract name; CommandError if there is none."""
    cls = COMMANDS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise CommandError(None, None, f"unknown command {name!r} (known: {', '.join(COMMANDS)})")
    return cls


def parse_command(name: str, args: Mapping[str, Any] | None = None) -> Command:
    """A validated command from its contract name and a mapping of arguments.

    Exactly the command's fields must be present; JSON integers are accepted
    for floats, booleans are not numbers. Raises CommandError (a ValueError).
    """
    cls = command_type(name)
    if args is None:
        args = {}
    if not isinstance(args, Mapping):
        raise CommandError(cls.name, None, f"arguments must be an object, got {_type_name(args)}")
    specs = _FIELDS[cls]
    expected = [spec[0] for spec in specs]
    unknown = [k for k in args if k not in expected]
    if unknown:
        allowed = ", ".join(expected) if expected else "none"
        raise CommandError(cls.name, str(unknown[0]), f"unknown field (allowed: {allowed})")
    values = {}
    for field, check, info in specs:
        if field not in args:
            raise CommandError(cls.name, field, "missing required field")
        values[field] = check(cls.name, field, args[field], info)
    return cls(**values)


def validate_command(cmd: Command) -> Command:
    """Check a command built with its typed constructor; returns it normalized
    (ints widened to floats, tuples to lists). Raises CommandError."""
    if type(cmd) not in _FIELDS:
        raise CommandError(None, None, f"not a command: {type(cmd).__name__}")
    return parse_command(cmd.name, {f: getattr(cmd, f) for f in cmd.__struct_fields__})


def encode_command(name: str, args: Mapping[str, Any] | None = None) -> bytes:
    """The wire bytes of one command, from its contract name and arguments.
    Raises CommandError (a ValueError) on any invalid argument."""
    return parse_command(name, args)._pack()


def command_to_args(cmd: Command) -> dict[str, Any]:
    """The arguments of a command as a plain dict (the queryable's JSON)."""
    return msgspec.to_builtins(cmd)
