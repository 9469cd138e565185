"""The relay baseline's view of a McuData frame: the 2025-11 body's layout
as the relay unpacks it with `struct`, and the plain dict (the contract's
JSON shape) it makes of the values.

It sits below both of its users, so imports run one way: `_bare.py` (the
relay itself) and `codec.py` (which times the encoders on the relay's
dicts). It is written apart from `mcu_bridge.protocol` on purpose: the
relay is the shortest honest bridge, not the daemon's code reused; a test
(tests/test_benchmarks_baselines.py) checks its payload is byte for byte
the bridge's.
"""

from __future__ import annotations

import struct

RELAY_BODY = struct.Struct("<I3f3f4f4f4f4I2f2f???")  # McuData 2025-11 body (PROTOCOL.md)


def relay_dict(v: tuple) -> dict:
    """The McuData fields `RELAY_BODY` unpacked, in the contract's JSON shape."""
    return {
        "response_time": v[0],
        "transform": {"x": v[1], "y": v[2], "rotation": v[3]},
        "forward_kinematic": {"x": v[4], "y": v[5], "rotation": v[6]},
        "motors_target_velocity": list(v[7:11]),
        "motors_desired_velocity": list(v[11:15]),
        "motors_actual_velocity": list(v[15:19]),
        "motors_ccr": list(v[19:23]),
        "battery1": {"voltage": v[23], "current": v[24]},
        "battery2": {"voltage": v[25], "current": v[26]},
        "software_emergency_stop_enabled": v[27],
        "hardware_emergency_stop_enabled": v[28],
        "battery_low_emergency_stop_enabled": v[29],
        "imu": None,
    }
