"""Imu: the 2026-02 board's accelerometer, gyroscope and magnetometer.

Models imu.c and imu.h of github yukaitung/lgdxrobot2-mcu, revision
2026-02 (bd51d53; 2025-11 has no IMU): the raw readings and their scale
factors, the boot calibration (`_cablicate`, `_covariance_matrix`), the
magnetometer correction (`_get_mag`) and its calibration (the `W` and `X`
commands, kept in flash by flash.c). docs/FIRMWARE.md lists every trap with
file and line.

- The IMU is read after each tick (reported one frame later);
  accelerometer/gyro offsets and the "covariance" fields come from 500
  samples taken at boot; the covariance fields carry a standard deviation
  (sqrtf of the variance), computed once. The soft-iron correction uses the
  same axis reading in all three terms (`_get_mag`: hardX, hardY and hardZ
  all start from `value`): a firmware bug, modelled.
- Reading a flash written by 2025-11 finds the "modified" byte set and takes
  the magnetometer fields from erased bytes (0xFFFFFFFF: NaN). In a
  `FlashSettings`, `mag_calibration=None` stands for those erased bytes.

The raw values of a chassis in motion (the field, the noise) are readings
of ours, described in the opening comment of firmware.py.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable

from mcu_bridge.protocol import McuAxis, McuImuData, McuMagCalibrationData

from .flash import FlashSettings, MagCalibration
from .kinematics import f32

# --- firmware constants (imu.h, imu.c) --------------------------------------
G_TO_MS2 = 9.80665
DEG_TO_RAD = 0.017453292519943295
ACCEL_SCALE = 2 / 32768.0 * G_TO_MS2  # ACCEL_2G
GYRO_SCALE = 500 / 32768.0 * DEG_TO_RAD  # GYRO_500_DPS
MAG_SCALE = 0.15  # TO_M_TESLA
IMU_CALIBRATION_SAMPLES = 500  # CABLICATE_COUNT
#: The 0xFFFFFFFF of erased flash read as a float.
ERASED_FLOAT = struct.unpack("<f", b"\xff\xff\xff\xff")[0]

# --- simulation constants (plausible, not from the firmware) ---------------
MAG_HORIZONTAL = 20.0  # uT
MAG_VERTICAL = -40.0  # uT
ACCEL_NOISE = 0.02  # m/s^2
GYRO_NOISE = 0.002  # rad/s
MAG_NOISE = 0.3  # uT


class Imu:
    """imu.c's state: the magnetometer calibration, the boot offsets and the
    reading the next frame carries. `noise(sigma)` disturbs the raw values.
    Public state: `hard_iron_max`, `hard_iron_min`, `soft_iron_matrix`,
    `data` (the McuImuData of the next frame)."""

    def __init__(self, noise: Callable[[float], float]) -> None:
        self._noise = noise
        self.hard_iron_max = [0.0, 0.0, 0.0]
        self.hard_iron_min = [0.0, 0.0, 0.0]
        self.soft_iron_matrix = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        self._accel_offset = [0.0, 0.0, 0.0]
        self._gyro_offset = [0.0, 0.0, 0.0]
        self._cov = (McuAxis(0.0, 0.0, 0.0),) * 3
        self.data = McuImuData(*(McuAxis(0.0, 0.0, 0.0),) * 6)

    # --- the magnetometer calibration (flash, W, X) -------------------------

    def load(self, s: FlashSettings) -> None:
        """The magnetometer part of the flash, as IMU_Init reads it."""
        m = s.mag_calibration
        if m is None:  # written by 2025-11: erased bytes after its 173
            self.hard_iron_max = [ERASED_FLOAT] * 3
            self.hard_iron_min = [ERASED_FLOAT] * 3
            self.soft_iron_matrix = [ERASED_FLOAT] * 9
        else:
            self.hard_iron_max = [f32(v) for v in m.hard_iron_max]
            self.hard_iron_min = [f32(v) for v in m.hard_iron_min]
            self.soft_iron_matrix = [f32(v) for v in m.soft_iron_matrix]

    def calibration(self) -> MagCalibration:
        """The magnetometer part of what `R` writes to flash."""
        return MagCalibration(list(self.hard_iron_max), list(self.hard_iron_min), list(self.soft_iron_matrix))

    def set_calibration(self, hard_iron_max, hard_iron_min, soft_iron_matrix) -> None:
        """`W`: the new calibration, held in float."""
        self.hard_iron_max = [f32(v) for v in hard_iron_max]
        self.hard_iron_min = [f32(v) for v in hard_iron_min]
        self.soft_iron_matrix = [f32(v) for v in soft_iron_matrix]

    def mag_frame(self) -> McuMagCalibrationData:
        return McuMagCalibrationData(
            list(self.hard_iron_max), list(self.hard_iron_min), list(self.soft_iron_matrix)
        )

    # --- readings -------------------------------------------------------------

    def _raw(
        self, dt: float, fk, prev_fk, theta: float, at_rest: bool = False
    ) -> tuple[list[int], list[int], list[int]]:
        n = self._noise
        if at_rest:
            accel = (0.0, 0.0, G_TO_MS2)
            gyro = (0.0, 0.0, 0.0)
        else:
            vx, vy, vw = fk
            px, py, _ = prev_fk
            accel = ((vx - px) / dt if dt > 0 else 0.0, (vy - py) / dt if dt > 0 else 0.0, G_TO_MS2)
            gyro = (0.0, 0.0, vw)
        mag = (MAG_HORIZONTAL * math.cos(theta), -MAG_HORIZONTAL * math.sin(theta), MAG_VERTICAL)

        def counts(v: float, scale: float) -> int:
            if not math.isfinite(v):
                return 0
            return min(32767, max(-32768, round(v / scale)))

        return (
            [counts(a + n(ACCEL_NOISE), ACCEL_SCALE) for a in accel],
            [counts(g + n(GYRO_NOISE), GYRO_SCALE) for g in gyro],
            [counts(b + n(MAG_NOISE), MAG_SCALE) for b in mag],
        )

    def _scaled(self, raw) -> tuple[list[float], list[float], list[float]]:
        a, g, b = raw
        accel = [f32(a[k] * ACCEL_SCALE - self._accel_offset[k]) for k in range(3)]
        gyro = [f32(g[k] * GYRO_SCALE - self._gyro_offset[k]) for k in range(3)]
        return accel, gyro, [self._get_mag(b[k], k) for k in range(3)]

    def _get_mag(self, count: int, axis: int) -> float:
        # imu.c:135-155, bug included: all three terms start from this axis's value
        value = f32(count * MAG_SCALE)
        hi, lo, sm = self.hard_iron_max, self.hard_iron_min, self.soft_iron_matrix
        hard = [value - (hi[k] + lo[k]) / 2.0 for k in range(3)]
        return f32(sm[3 * axis] * hard[0] + sm[3 * axis + 1] * hard[1] + sm[3 * axis + 2] * hard[2])

    def read(self, dt: float, fk, prev_fk, theta: float) -> None:
        """IMU_Read_Start after a tick: the chassis moving at fk (prev_fk a
        tick before, dt ago) and heading theta; the next frame carries it."""
        accel, gyro, mag = self._scaled(self._raw(dt, fk, prev_fk, theta))
        ca, cg, cm = self._cov
        self.data = McuImuData(McuAxis(*accel), ca, McuAxis(*gyro), cg, McuAxis(*mag), cm)

    def calibrate(self, theta: float) -> None:
        """imu.c _cablicate (lines 228-271) with _covariance_matrix (157-226):
        500 samples at rest, heading theta; offsets from their means, the
        covariance fields from their standard deviations, in float."""
        self._accel_offset = [0.0, 0.0, 0.0]
        self._gyro_offset = [0.0, 0.0, 0.0]
        count = IMU_CALIBRATION_SAMPLES
        hist: list[list[list[float]]] = [[[], [], []], [[], [], []], [[], [], []]]
        acc = [[0.0] * 3, [0.0] * 3]
        for _ in range(count):
            sample = self._scaled(self._raw(0.0, None, None, theta, at_rest=True))
            for s in range(3):
                for k in range(3):
                    hist[s][k].append(sample[s][k])
            for k in range(3):
                acc[0][k] = f32(acc[0][k] + sample[0][k])
                acc[1][k] = f32(acc[1][k] + sample[1][k])
        stds = []
        for s in range(3):
            axis_std = []
            for k in range(3):
                mean = 0.0
                for v in hist[s][k]:
                    mean = f32(mean + v)
                mean = f32(mean / count)
                var = 0.0
                for v in hist[s][k]:
                    diff = f32(v - mean)
                    var = f32(var + f32(diff * diff))
                axis_std.append(f32(math.sqrt(f32(var / count))))
            stds.append(McuAxis(*axis_std))
        self._cov = tuple(stds)
        self._accel_offset = [f32(acc[0][k] / count) for k in range(3)]
        self._accel_offset[2] = f32(self._accel_offset[2] - G_TO_MS2)
        self._gyro_offset = [f32(acc[1][k] / count) for k in range(3)]
        self.data = McuImuData(
            McuAxis(0.0, 0.0, 0.0), stds[0], McuAxis(0.0, 0.0, 0.0), stds[1], McuAxis(0.0, 0.0, 0.0), stds[2]
        )
