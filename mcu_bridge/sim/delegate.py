"""`Delegate`: an attribute of a part, read and written through its owner.

Models no firmware source. The simulator's `FirmwareModel` and `VirtualMcu`
are each made of parts (the motors, the power monitor, the IMU; the pty
port, the clock), but tests and controls read and set their state on the
whole (`model.actuator_load = 5.0`, `mcu.frames_dropped`): a `Delegate`
keeps those names on the whole and forwards them to the part that owns
them, so a write still takes effect.
"""

from __future__ import annotations


class Delegate:
    """`name = Delegate("part")` on a class: `obj.name` is `obj.part.name`
    (or `obj.part.attr` with `Delegate("part", "attr")`), for reading and
    writing alike."""

    __slots__ = ("attr", "part")

    def __init__(self, part: str, attr: str | None = None) -> None:
        self.part = part
        self.attr = attr

    def __set_name__(self, owner: type, name: str) -> None:
        if self.attr is None:
            self.attr = name

    def __get__(self, obj, objtype=None):
        if obj is None:
            return self
        return getattr(getattr(obj, self.part), self.attr)

    def __set__(self, obj, value) -> None:
        setattr(getattr(obj, self.part), self.attr, value)
