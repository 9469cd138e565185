"""The virtual MCU: a simulator of the LGDXRobot2 firmware on a pseudo-terminal.

- `FirmwareModel` (firmware.py): the firmware's behaviour, pure and tickable,
  composed of its subsystems: kinematics.py, motors.py, power.py, imu.py,
  and the flash page (flash.py).
- `VirtualMcu`, `Faults` (device.py): the asyncio shell on a pty, with
  controls and fault injection; `async with VirtualMcu() as mcu: mcu.path`.
  Its parts: the pty and USB I/O (pty_port.py), the tick, boot and
  flash-write timing (timing.py).
- standalone.py: `mcu-bridge simulate` (also `python -m mcu_bridge.sim`).
"""

from .device import Faults, VirtualMcu
from .firmware import DEFAULT_SERIAL, FirmwareModel
from .flash import FlashError, FlashSettings, load_flash, save_flash

__all__ = [
    "DEFAULT_SERIAL",
    "Faults",
    "FirmwareModel",
    "FlashError",
    "FlashSettings",
    "VirtualMcu",
    "load_flash",
    "save_flash",
]
