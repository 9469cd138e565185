"""Motors: the four wheels under PID control, their plant and the odometry.

Models motor.c of github yukaitung/lgdxrobot2-mcu, both revisions
("2025-11" ee6cd89, "2026-02" bd51d53): `_handle_user_velocity`,
`MOTOR_Set_Ik`, the gain interpolation, `MOTOR_PID` with the slow-down
ramp and the odometry, and the `V` command's maximum speeds (usbd_cdc_if.c).
docs/FIRMWARE.md lists every trap with file and line.

What the firmware does (motor.c of both revisions, unless noted):

- Targets are stored as given (`I` through the inverse kinematics, `M` per
  wheel) and never clamped. The sign goes to the direction pin; the desired
  velocity is a magnitude: `fabs(target)` when it is at least |actual|,
  else |actual| - 0.1 but not below |target| (`handle_user_velocity`). So a
  reversal flips the pin and takes |target| at once.
- Each tick: the encoder counts give the actual velocity; a reading beyond
  +-motors_maximum_speed is replaced by the last one ("discard anomaly"),
  then the PID: error = |desired| - |actual|, P, I by the trapezoidal rule,
  D (2025-11: low-pass filtered with tau 0.04 s and *negated*), gains
  interpolated between the three levels by the desired speed;
  CCR = round((P + I + D) / motors_maximum_speed * 9599), made positive by
  `abs()`, 0 when desired is 0, clamped to 9599 with anti-windup. No
  feed-forward. Then the slow-down ramp takes 0.1 off desired (in the same
  tick that `handle_user_velocity` already stepped it: 10 -> 2 shows
  |actual| - 0.2 in the first frame).
- A target of 0 zeroes CCR, desired, actual, target and the PID state at
  once; `V` sets the maximum speeds (the PWM scale and the anomaly filter)
  and then does `MOTOR_Set_Ik(0, 0, 0)`.
- An emergency stop only pulls the driver's STBY pin low: the PID keeps
  running, CCR stays (and winds up with Ki), the wheels coast. Releasing
  the last stop raises STBY again.

The wheel plant is not firmware: a reading of ours, described in the
opening comment of firmware.py (first-order lag, encoder of 3960 counts per
turn on a 16-bit counter, optional noise).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from mcu_bridge.protocol import McuPid

from .flash import FlashSettings
from .kinematics import (
    c_abs,
    f32,
    fdiv,
    forward_kinematics,
    inverse_kinematics,
    roundf_to_int,
)

# --- firmware constants (configuation.h, motor.c) ---------------------------
DEFAULT_MAXIMUM_SPEED = (12.8520, 12.0586, 11.7413, 10.4720)
DEFAULT_PID_SPEED = (2.0, 5.0, 10.0)
DEFAULT_KP, DEFAULT_KI, DEFAULT_KD = 1.0, 0.0, 0.0
RAMP_STEP = 0.1  # MOTOR_SPEED_RAMP 0.1f
_RAMP32 = f32(RAMP_STEP)
CCR_MAX = 9599  # htim2.Init.Period
ENCODER_PPR = 3960
ENCODER_MAX = 65535  # htim1/3/4/5.Init.Period
D_FILTER_TAU = 0.04  # motor.c (2025-11) tau 0.04f
MOTORS = 4
LEVELS = 3

# --- simulation constants (plausible, not from the firmware) ---------------
MOTOR_TIME_CONSTANT = 0.1  # s
MOTOR_NOISE = 0.01  # rad/s, standard deviation of the wheel speed while driven
STOP_THRESHOLD = 0.005  # rad/s: below this an undriven wheel stops


def _safe_unsigned_subtract(a: int, b: int, limit: int) -> int:
    """motor.c `_safe_unsigned_subtract`, bug included: with limit 65536 the
    wrap branches can never be taken for 16-bit counts."""
    limit += 1
    if a < b and b - a > limit:
        return a + limit - b
    if a > b and a - b > limit:
        return limit - a + b
    return a - b


class Motors:
    """motor.c's state and behaviour, and the wheels it drives.

    `filtered_d` is the 2025-11 derivative (low-pass filtered and negated);
    `noise(sigma)` disturbs the wheel speed while driven. Public state:
    the four `motors_*` lists, `transform` ([x, y, rotation]),
    `forward_kinematic`, `pid_speed`, `p`/`i`/`d` ([level][motor]),
    `motors_maximum_speed`, and `wheel` (the plant's true wheel speeds).
    """

    def __init__(self, noise: Callable[[float], float], *, filtered_d: bool) -> None:
        self._noise = noise
        self._filtered_d = filtered_d
        self.pid_speed = [f32(v) for v in DEFAULT_PID_SPEED]
        self.p = [[DEFAULT_KP] * MOTORS for _ in range(LEVELS)]
        self.i = [[DEFAULT_KI] * MOTORS for _ in range(LEVELS)]
        self.d = [[DEFAULT_KD] * MOTORS for _ in range(LEVELS)]
        self.motors_maximum_speed = [f32(v) for v in DEFAULT_MAXIMUM_SPEED]

        self.motors_target_velocity = [0.0] * MOTORS
        self.motors_desired_velocity = [0.0] * MOTORS
        self.motors_actual_velocity = [0.0] * MOTORS
        self.motors_ccr = [0] * MOTORS
        self._forward = [True] * MOTORS  # the direction pins
        self._last_velocity = [0.0] * MOTORS
        self._accumulate_error = [0.0] * MOTORS
        self._last_error = [0.0] * MOTORS
        self._d_filter = [0.0] * MOTORS  # 2025-11 only
        self._pid_output = [0] * MOTORS
        self._encoder_last = [0] * MOTORS
        # The plant: true wheel speeds, wheel angles in encoder counts, and
        # the drive the PWM applies until the next PID tick.
        self.wheel = [0.0] * MOTORS
        self._counts = [0.0] * MOTORS
        self._drive = [0.0] * MOTORS
        self.transform = [0.0, 0.0, 0.0]
        self.forward_kinematic = (0.0, 0.0, 0.0)
        #: The chassis velocity of the tick before (the IMU's acceleration).
        self.prev_forward_kinematic = (0.0, 0.0, 0.0)

    # --- settings (flash) and the P reply ------------------------------------

    def load(self, s: FlashSettings) -> None:
        """The motor part of the flash, as MOTOR_Init reads it."""
        self.pid_speed = [f32(v) for v in s.pid_speed]
        self.p = [[f32(v) for v in row] for row in s.p]
        self.i = [[f32(v) for v in row] for row in s.i]
        self.d = [[f32(v) for v in row] for row in s.d]
        self.motors_maximum_speed = [f32(v) for v in s.motors_maximum_speed]

    def pid_frame(self) -> McuPid:
        return McuPid(
            list(self.pid_speed),
            [list(r) for r in self.p],
            [list(r) for r in self.i],
            [list(r) for r in self.d],
            list(self.motors_maximum_speed),
        )

    # --- commands -------------------------------------------------------------

    def handle_user_velocity(self, m: int, target: float) -> None:
        # motor.c _handle_user_velocity (2025-11 lines 183-218, 2026-02 135-169)
        forward = target >= 0
        if forward != self._forward[m]:
            self._drive[m] = -self._drive[m]  # the pin flips now, the duty stays until the next tick
        self._forward[m] = forward
        target = abs(target)
        if target == 0:
            self.motors_ccr[m] = 0
            self._drive[m] = 0.0  # CCR 0 at once
            self.motors_actual_velocity[m] = 0.0
            self.motors_desired_velocity[m] = 0.0
            self._last_velocity[m] = 0.0
            self.motors_target_velocity[m] = 0.0
            self._accumulate_error[m] = 0.0
            self._d_filter[m] = 0.0
            self._last_error[m] = 0.0
            self._pid_output[m] = 0
            return
        actual = abs(self.motors_actual_velocity[m])
        if target >= actual:
            self.motors_desired_velocity[m] = target
        else:
            desired = f32(actual - _RAMP32)
            self.motors_desired_velocity[m] = target if desired < target else desired

    def set_ik(self, x: float, y: float, w: float) -> None:
        """MOTOR_Set_Ik: the chassis velocity as the four wheel targets."""
        self.motors_target_velocity = inverse_kinematics(x, y, w)
        for m in range(MOTORS):
            self.handle_user_velocity(m, self.motors_target_velocity[m])

    def set_motor(self, m: int, velocity: float) -> None:
        """`M`: one wheel's target (the firmware also takes index 4, out of
        bounds; we ignore it)."""
        if 0 <= m < MOTORS:
            v = f32(velocity)
            self.motors_target_velocity[m] = v
            self.handle_user_velocity(m, v)

    def set_pid(self, m: int, level: int, p: float, i: float, d: float) -> None:
        """`Q`: one wheel's gains at one level (out-of-range indices ignored)."""
        if 0 <= m < MOTORS and 0 <= level < LEVELS:
            self.p[level][m] = f32(p)
            self.i[level][m] = f32(i)
            self.d[level][m] = f32(d)

    def set_maximum_speed(self, speed) -> None:
        """`V`: the maximum speeds, then usbd_cdc_if.c's MOTOR_Set_Ik(0, 0, 0)."""
        self.motors_maximum_speed = [f32(v) for v in speed]
        self.set_ik(0.0, 0.0, 0.0)

    # --- the PID tick -------------------------------------------------------

    def _gains(self, m: int, speed: float) -> tuple[float, float, float]:
        # motor.c _get_pid_from_speed and get_pid_from_linear_interpolation
        ps = self.pid_speed
        p, i, d = self.p, self.i, self.d
        if speed <= ps[0]:
            return p[0][m], i[0][m], d[0][m]
        if speed >= ps[2]:
            return p[2][m], i[2][m], d[2][m]
        if speed <= ps[1]:
            lo, hi, a = 0, 1, fdiv(f32(speed - ps[0]), f32(ps[1] - ps[0]))
        else:
            lo, hi, a = 1, 2, fdiv(f32(speed - ps[1]), f32(ps[2] - ps[1]))
        if a <= 0.0:
            a = 0.0
        if a >= 1.0:
            a = 1.0

        def lerp(g):
            return f32(g[lo][m] + f32(a * f32(g[hi][m] - g[lo][m])))

        return lerp(p), lerp(i), lerp(d)

    def plant(self, dt: float, enabled: bool) -> None:
        """The wheels over the interval that ends at this tick, driven by what
        the PWM held since the previous tick (none while the driver is in
        standby: `enabled` False)."""
        for m in range(MOTORS):
            w0 = self.wheel[m]
            drive = self._drive[m] if enabled else 0.0
            if dt <= 0:
                continue
            e = math.exp(-dt / MOTOR_TIME_CONSTANT)
            w = drive + (w0 - drive) * e
            travel = drive * dt + (w0 - drive) * MOTOR_TIME_CONSTANT * (1.0 - e)
            if drive != 0.0:
                n = self._noise(MOTOR_NOISE)
                w += n
                travel += n * dt
            elif abs(w) < STOP_THRESHOLD:
                w = 0.0
            self.wheel[m] = w
            self._counts[m] += travel * ENCODER_PPR / (2 * math.pi)

    def _latch_drive(self) -> None:
        for m in range(MOTORS):
            d = self.motors_desired_velocity[m]
            if d != d or d == 0.0:
                self._drive[m] = 0.0
                continue
            d = min(abs(d), DEFAULT_MAXIMUM_SPEED[m])  # the motor's no-load speed
            self._drive[m] = d if self._forward[m] else -d

    def pid(self, ms: int) -> None:
        """MOTOR_PID for a HAL tick delta of ms milliseconds, then the odometry."""
        # motor.c MOTOR_PID (2025-11 lines 502-596, 2026-02 lines 390-480)
        dt = f32(f32(float(ms)) / 1000.0)
        nov = self._filtered_d
        target = self.motors_target_velocity
        desired = self.motors_desired_velocity
        actual = self.motors_actual_velocity
        for m in range(MOTORS):
            value = int(math.floor(self._counts[m])) & 0xFFFF
            delta = _safe_unsigned_subtract(value, self._encoder_last[m], ENCODER_MAX)
            v = f32(fdiv(float(delta), f32(ENCODER_PPR * dt)) * (2 * math.pi))
            maximum = self.motors_maximum_speed[m]
            if v > maximum or v < -maximum:
                v = self._last_velocity[m]
            actual[m] = v

            kp, ki, kd = self._gains(m, desired[m])
            error = f32(abs(desired[m]) - abs(v))
            pid_p = f32(kp * error)
            trapezoidal = f32(0.5 * f32(error + self._last_error[m]) * dt)
            self._accumulate_error[m] = f32(self._accumulate_error[m] + trapezoidal)
            pid_i = f32(ki * self._accumulate_error[m])
            derivative = fdiv(f32(error - self._last_error[m]), dt)
            if nov:
                alpha = fdiv(dt, f32(f32(D_FILTER_TAU) + dt))
                self._d_filter[m] = f32(self._d_filter[m] + f32(alpha * f32(derivative - self._d_filter[m])))
                pid_d = f32(-kd * self._d_filter[m])
            else:
                pid_d = f32(kd * derivative)
            total = f32(f32(pid_p + pid_i) + pid_d)
            out = roundf_to_int(f32(fdiv(total, maximum) * CCR_MAX))
            out = c_abs(out) if desired[m] != 0 else 0
            if out > CCR_MAX:
                out = CCR_MAX
                if ki != 0.0 and error * ki > 0.0:
                    self._accumulate_error[m] = f32(self._accumulate_error[m] - trapezoidal)
            elif out < 0:
                out = 0
                if ki != 0.0 and error * ki < 0.0:
                    self._accumulate_error[m] = f32(self._accumulate_error[m] - trapezoidal)
            if out == 0:
                self._accumulate_error[m] = 0.0
                if nov:
                    self._d_filter[m] = 0.0
            self._pid_output[m] = out

            # the slow-down ramp
            t = abs(target[m])
            if desired[m] != 0 and desired[m] > t:
                desired[m] = f32(desired[m] - _RAMP32)
                if desired[m] < t:
                    desired[m] = t

            self._last_error[m] = error
            self._encoder_last[m] = value
            self._last_velocity[m] = v
        for m in range(MOTORS):
            self.motors_ccr[m] = min(self._pid_output[m], CCR_MAX)  # _set_ccr

        # odometry
        fk = forward_kinematics(actual)
        self.prev_forward_kinematic = self.forward_kinematic
        self.forward_kinematic = fk
        x, y, theta = self.transform
        c, s = math.cos(theta), math.sin(theta)
        self.transform = [
            f32(x + (fk[0] * c - fk[1] * s) * dt),
            f32(y + (fk[0] * s + fk[1] * c) * dt),
            f32(theta + f32(fk[2] * dt)),
        ]
        self._latch_drive()
