"""The sans-IO core: MCU frames and commands as bytes <-> msgspec Structs.

Nothing here does I/O; the serial link, the Zenoh side and the simulator are
thin shells around these functions and classes.
"""

from .command_decoder import CommandDecoder, UsbPacketParser, decode_command_at
from .commands import (
    COMMAND_TYPES,
    COMMANDS,
    COMMANDS_BY_CODE,
    Command,
    CommandError,
    GetMagCalibration,
    GetPid,
    GetSerialNumber,
    InverseKinematics,
    Motor,
    ResetTransform,
    SavePid,
    SetMagCalibration,
    SetMotorMaximumSpeed,
    SetPid,
    SetPidSpeed,
    SoftwareEmergencyStop,
    command_type,
    encode_command,
    parse_command,
    valid_as_is,
    validate_command,
)
from .decoder import FrameDecoder
from .frames import encode_frame
from .messages import (
    FRAME_KEY,
    Frame,
    McuAxis,
    McuData,
    McuDof,
    McuImuData,
    McuMagCalibrationData,
    McuPid,
    McuPower,
    McuSerialNumber,
    decode_frame_json,
    serial_number_string,
)
from .schema import all_schemas
from .wire import REVISION_2025_11, REVISION_2026_02

__all__ = [
    "COMMAND_TYPES",
    "COMMANDS",
    "COMMANDS_BY_CODE",
    "Command",
    "CommandDecoder",
    "UsbPacketParser",
    "CommandError",
    "FRAME_KEY",
    "Frame",
    "FrameDecoder",
    "GetMagCalibration",
    "GetPid",
    "GetSerialNumber",
    "InverseKinematics",
    "McuAxis",
    "McuData",
    "McuDof",
    "McuImuData",
    "McuMagCalibrationData",
    "McuPid",
    "McuPower",
    "McuSerialNumber",
    "Motor",
    "REVISION_2025_11",
    "REVISION_2026_02",
    "ResetTransform",
    "SavePid",
    "SetMagCalibration",
    "SetMotorMaximumSpeed",
    "SetPid",
    "SetPidSpeed",
    "SoftwareEmergencyStop",
    "all_schemas",
    "command_type",
    "decode_command_at",
    "decode_frame_json",
    "encode_command",
    "encode_frame",
    "parse_command",
    "serial_number_string",
    "valid_as_is",
    "validate_command",
]
