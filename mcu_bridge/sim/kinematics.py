"""The firmware's float arithmetic and the mecanum kinematics.

Models motor.c's `MOTOR_Set_Ik` (the inverse kinematics) and the forward
kinematics at the end of `MOTOR_PID`, with the geometry of configuation.h,
for both revisions of github yukaitung/lgdxrobot2-mcu (2025-11 ee6cd89,
2026-02 bd51d53). Single-precision arithmetic is rounded to float32 after
each C operation (`f32`), so the values are what goes on the wire; the other
helpers are the Cortex-M4's float division and float-to-int conversion.
"""

from __future__ import annotations

import math
import struct

_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """x rounded to the nearest float32, as the firmware would hold it
    (values beyond float32 range become infinities, like a C cast)."""
    try:
        return _F32.unpack(_F32.pack(x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


def fdiv(a: float, b: float) -> float:
    """a / b in IEEE arithmetic (no exception on zero), rounded to float32."""
    if b == 0.0:
        if a == 0.0 or a != a:
            return math.nan
        return math.copysign(math.inf, a) * math.copysign(1.0, b)
    return f32(a / b)


def roundf_to_int(x: float) -> int:
    """`int v = roundf(x)` on the Cortex-M4: round half away from zero, then
    the saturating float-to-int conversion (NaN -> 0)."""
    if x != x:
        return 0
    if x >= 2147483647.0:
        return 2147483647
    if x <= -2147483648.0:
        return -2147483648
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def c_abs(v: int) -> int:
    """C's `abs()` on an int32: INT_MIN stays INT_MIN."""
    return v if v == -2147483648 else abs(v)


# --- the chassis (configuation.h) ---------------------------------------------
WHEEL_RADIUS = 0.0375
LX = 0.082
LY = 0.104
K = LX + LY
_R32 = f32(WHEEL_RADIUS)
_K32 = f32(f32(LX) + f32(LY))
_INV_R32 = f32(1.0 / _R32)  # (1 / WHEEL_RADIUS)
_FK_XY32 = f32(_R32 / 4.0)  # (WHEEL_RADIUS / 4)
_FK_W32 = f32(_R32 / f32(4.0 * _K32))  # (WHEEL_RADIUS / (4 * (LX + LY)))


def inverse_kinematics(x: float, y: float, w: float) -> list[float]:
    """Wheel targets (rad/s) for a chassis velocity, as MOTOR_Set_Ik computes
    them in float (motor.c: 2025-11 lines 360-363, 2026-02 lines 294-297)."""
    x, y, w = f32(x), f32(y), f32(w)
    kw = f32(_K32 * w)
    return [
        f32(_INV_R32 * f32(f32(x - y) - kw)),
        f32(_INV_R32 * f32(f32(x + y) + kw)),
        f32(_INV_R32 * f32(f32(x + y) - kw)),
        f32(_INV_R32 * f32(f32(x - y) + kw)),
    ]


def forward_kinematics(a: list[float]) -> tuple[float, float, float]:
    """Chassis velocity from the four actual wheel speeds (motor.c: 2025-11
    lines 590-592, 2026-02 lines 474-476)."""
    a0, a1, a2, a3 = a
    return (
        f32(f32(f32(f32(a0 + a1) + a2) + a3) * _FK_XY32),
        f32(f32(f32(f32(-a0 + a1) + a2) - a3) * _FK_XY32),
        f32(f32(f32(f32(-a0 + a1) - a2) + a3) * _FK_W32),
    )
