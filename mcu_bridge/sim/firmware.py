"""FirmwareModel: the LGDXRobot2 firmware's state machine, pure (no I/O, no asyncio).

`tick(dt)` is one TIM9 interrupt (main.c: `MOTOR_PID()` then
`Handling_Mcu_Data()`); it returns the McuData frame the firmware sends on
that tick. `handle(cmd)` is one `CDC_Receive_FS` case (usbd_cdc_if.c) for a
command decoded by `CommandDecoder` (wire values, unvalidated); it returns
the reply frame for `P`, `S` and `X`, None otherwise.

The model follows the firmware source of github yukaitung/lgdxrobot2-mcu
revision by revision: "2025-11" is ee6cd89 (9 Nov 2025: motor.c, main.c),
"2026-02" is the current main bd51d53 (motor.c, estop.c, power.c, imu.c,
flash.c, main.c). docs/FIRMWARE.md lists every trap with file and line.
Single-precision arithmetic is rounded to float32 after each C operation
(`f32`), double-precision expressions (`0.5 *`, `2 * M_PI`, `cos()`, the IMU
scale factors) are computed in double and rounded when stored, so the state
read from the model is what goes on the wire.

What the firmware does (motor.c of both revisions, unless noted):

- Targets are stored as given (`I` through the inverse kinematics, `M` per
  wheel) and never clamped. The sign goes to the direction pin; the desired
  velocity is a magnitude: `fabs(target)` when it is at least |actual|,
  else |actual| - 0.1 but not below |target| (`_handle_user_velocity`). So a
  reversal flips the pin and takes |target| at once.
- Each tick: the encoder counts give the actual velocity; a reading beyond
  +-motors_maximum_speed is replaced by the last one ("discard anomaly"),
  then the PID: error = |desired| - |actual|, P, I by the trapezoidal rule,
  D (2025-11: low-pass filtered with tau 0.04 s and *negated*), gains
  interpolated between the three levels by the desired speed;
  CCR = round((P + I + D) / motors_maximum_speed * 9599), made positive by
  `abs()`, 0 when desired is 0, clamped to 9599 with anti-windup. No
  feed-forward. Then the slow-down ramp takes 0.1 off desired (in the same
  tick that `_handle_user_velocity` already stepped it: 10 -> 2 shows
  |actual| - 0.2 in the first frame).
- A target of 0 zeroes CCR, desired, actual, target and the PID state at
  once; `V` sets the maximum speeds (the PWM scale and the anomaly filter)
  and then does `MOTOR_Set_Ik(0, 0, 0)`.
- An emergency stop only pulls the driver's STBY pin low: the PID keeps
  running, CCR stays (and winds up with Ki), the wheels coast. Releasing
  the last stop raises STBY again.
- 2025-11 power (main.c, INA226-style monitors over I2C): voltages in
  1.25 mV steps, currents in 1 mA steps; a current above 15 A is reported
  as 0. The hardware e-stop flag is the over-current stop only (there is no
  e-stop input): the average over a 20-entry history of battery2 currents
  above 15 A, but the index wraps at 10 (main.c:163), so half the history
  stays 0 and the real limit is a mean above 30 A over the last 10 samples
  (a firmware bug, modelled). The monitor reads one value per I2C transfer,
  round-robin over 4 values; we take `I2C_READ_TIME` per transfer (an
  estimate from the 100 kHz bus), so about 5 current samples per tick.
- 2026-02 power (power.c): voltages from a 12-bit ADC (0.00628571428 V per
  count), currents never measured (always 0); battery-low and the hardware
  e-stop (ADC e-stop input >= 2.8 V) are evaluated in the ADC callback that
  runs after each tick, so a frame reports what was sampled after the
  previous tick (the first frame reads 0 V). No over-current check.
- 2026-02 IMU (imu.c): read after each tick (reported one frame later);
  accelerometer/gyro offsets and the "covariance" fields come from 500
  samples taken at boot; the covariance fields carry a standard deviation
  (sqrtf of the variance), computed once. The soft-iron correction uses the
  same axis reading in all three terms (`_get_mag`: hardX, hardY and hardZ
  all start from `value`): a firmware bug, modelled.
- Flash: `R` writes the settings struct of the revision (2025-11: 173 bytes,
  PID and maximum speeds; 2026-02: 233 bytes, plus the magnetometer
  calibration). 2026-02 reading a flash written by 2025-11 finds the
  "modified" byte set and takes the magnetometer fields from erased bytes
  (0xFFFFFFFF: NaN). In a `FlashSettings`, `mag_calibration=None` stands for
  those erased bytes.
- 2026-02 boot: the motor settings are loaded from flash only after the IMU
  calibration (`booting=True` defers them to `finish_boot()`, which also
  runs `MOTOR_Reset_Transform()` and `MOTOR_Set_Ik(0, 0, 0)` as main.c
  does): commands sent during the boot window act on the compile-time
  defaults, and a `R` then saves the defaults.

Readings where the source leaves room (documented, kept stable):

- The wheel plant (no firmware here): while the driver is enabled, a wheel
  follows sign * desired (capped at the default maximum speed, the motor's
  no-load speed) through a first-order lag (tau 0.1 s), starting from the
  drive latched at the previous tick (the PWM only changes in the PID
  tick), so the first frame after a command still reads 0. The plant does
  not depend on CCR, so a silly gain cannot make the simulator diverge.
  Encoder: 3960 counts per wheel turn on a 16-bit counter (the firmware's
  wrap handling never triggers: a wrap reads as an anomaly); optional
  Gaussian noise (`noise`) disturbs the wheel travel.
- Motor index 4 and PID level 3 pass the firmware's bound checks (`>`
  instead of `>=`) and write out of bounds; the model ignores them.
- The 2026-02 e-stop input: the button (`hardware_estop`) reads full scale
  (4095 counts) when pressed, 0 released; `estop_input_voltage` overrides.
  2025-11 has no e-stop input: the button does nothing there.
- Battery sag and currents come from the plant: 0.08 A idle, 2 A per motor
  at CCR 9599, plus `actuator_load`; logic 0.42 A.
- IMU raw values: accelerometer 2 g range, gyro 500 dps, magnetometer
  0.15 uT per count (imu.c, imu.h), the chassis at rest during the boot
  calibration, a 20 uT horizontal field turning with the heading and
  -40 uT vertical.
- `dt` of the PID is the firmware's HAL tick delta in whole milliseconds
  (`elapsed_ms`, default round(dt * 1000)); the shell passes a different
  one after a flash-write stall, when the HAL tick stood still.
"""

from __future__ import annotations

import math
import random
import struct
from collections.abc import Callable

from mcu_bridge.protocol import (
    REVISION_2025_11,
    REVISION_2026_02,
    Command,
    GetMagCalibration,
    GetPid,
    GetSerialNumber,
    InverseKinematics,
    McuAxis,
    McuData,
    McuDof,
    McuImuData,
    McuMagCalibrationData,
    McuPid,
    McuPower,
    McuSerialNumber,
    Motor,
    ResetTransform,
    SavePid,
    SetMagCalibration,
    SetMotorMaximumSpeed,
    SetPid,
    SetPidSpeed,
    SoftwareEmergencyStop,
    serial_number_string,
)
from mcu_bridge.protocol.messages import Frame

from .flash import FlashSettings, MagCalibration

_F32 = struct.Struct("<f")


def f32(x: float) -> float:
    """x rounded to the nearest float32, as the firmware would hold it
    (values beyond float32 range become infinities, like a C cast)."""
    try:
        return _F32.unpack(_F32.pack(x))[0]
    except OverflowError:
        return math.copysign(math.inf, x)


# --- firmware constants (configuation.h, motor.c, power.h, imu.h, main.c) ----
WHEEL_RADIUS = 0.0375
LX = 0.082
LY = 0.104
K = LX + LY
_R32 = f32(WHEEL_RADIUS)
_K32 = f32(f32(LX) + f32(LY))
_INV_R32 = f32(1.0 / _R32)  # (1 / WHEEL_RADIUS)
_FK_XY32 = f32(_R32 / 4.0)  # (WHEEL_RADIUS / 4)
_FK_W32 = f32(_R32 / f32(4.0 * _K32))  # (WHEEL_RADIUS / (4 * (LX + LY)))
DEFAULT_MAXIMUM_SPEED = (12.8520, 12.0586, 11.7413, 10.4720)
DEFAULT_PID_SPEED = (2.0, 5.0, 10.0)
DEFAULT_KP, DEFAULT_KI, DEFAULT_KD = 1.0, 0.0, 0.0
RAMP_STEP = 0.1  # MOTOR_SPEED_RAMP 0.1f
_RAMP32 = f32(RAMP_STEP)
CCR_MAX = 9599  # htim2.Init.Period
ENCODER_PPR = 3960
ENCODER_MAX = 65535  # htim1/3/4/5.Init.Period
D_FILTER_TAU = 0.04  # motor.c (2025-11) tau 0.04f
BATTERY_LOW_VOLTAGE = 12.0  # POWER_MINIMUM_VOLTAGE
OVERCURRENT_LIMIT = 15.0  # POWER_MAXIMUM_CURRENT (2025-11)
CURRENT_HISTORY_SIZE = 20  # actuator_battery_current_history_size (2025-11)
CURRENT_HISTORY_WRAP = 10  # the index's "% 10" (2025-11 bug)
INA_VOLTAGE_LSB = 0.00125  # V per count (2025-11 main.c)
INA_CURRENT_LSB = 0.001  # A per count (2025-11 main.c)
ADC_VOLTS_PER_COUNT = 0.00628571428  # VOLTAGE_PER_VALUE (2026-02 power.h)
ADC_MAX = 4095
ESTOP_VOLTAGE_THRESHOLD = 2.8  # 2026-02 power.h
G_TO_MS2 = 9.80665
DEG_TO_RAD = 0.017453292519943295
ACCEL_SCALE = 2 / 32768.0 * G_TO_MS2  # ACCEL_2G
GYRO_SCALE = 500 / 32768.0 * DEG_TO_RAD  # GYRO_500_DPS
MAG_SCALE = 0.15  # TO_M_TESLA
IMU_CALIBRATION_SAMPLES = 500  # CABLICATE_COUNT
MOTORS = 4
LEVELS = 3
#: The 0xFFFFFFFF of erased flash read as a float.
ERASED_FLOAT = _F32.unpack(b"\xff\xff\xff\xff")[0]

# --- simulation constants (plausible, not from the firmware) ---------------
MOTOR_TIME_CONSTANT = 0.1  # s
MOTOR_NOISE = 0.01  # rad/s, standard deviation of the wheel speed while driven
STOP_THRESHOLD = 0.005  # rad/s: below this an undriven wheel stops
MOTOR_CURRENT_FULL_DUTY = 2.0  # A per motor at CCR 9599
DRIVER_IDLE_CURRENT = 0.08  # A, battery2, driver enabled
LOGIC_CURRENT = 0.42  # A, battery1
BATTERY1_RESISTANCE = 0.05  # ohm, voltage sag per amp
BATTERY2_RESISTANCE = 0.04
DEFAULT_BATTERY1_VOLTAGE = 12.4
DEFAULT_BATTERY2_VOLTAGE = 15.6
I2C_READ_TIME = 0.0005  # s per INA register read at 100 kHz (2025-11), estimated
MAG_HORIZONTAL = 20.0  # uT
MAG_VERTICAL = -40.0  # uT
ACCEL_NOISE = 0.02  # m/s^2
GYRO_NOISE = 0.002  # rad/s
MAG_NOISE = 0.3  # uT

#: A fixed, stable STM32-style unique ID (three 32-bit words).
DEFAULT_SERIAL = (0x0034002B, 0x3432510D, 0x30333838)

REVISIONS = (REVISION_2025_11, REVISION_2026_02)

#: Seconds from USB up to the first telemetry frame (main.c: USB starts
#: before IMU_Init, TIM9 after it). 2026-02: imu.c's HAL_Delay calls (100 +
#: 10 at 390/395, 390 ms in _init_mag, 500 x 10 in _cablicate) sum to 5.5 s;
#: HAL_Delay waits one tick more than asked (stm32f4xx_hal.c:396-399), so 510
#: calls take up to 6.01 s. 2025-11 starts TIM9 right after the I2C setup.
BOOT_DELAY = {REVISION_2025_11: 0.0, REVISION_2026_02: 6.010}
#: Bytes `R` programs one at a time: sizeof(_pid_save) (2025-11 motor.c:54-59)
#: and sizeof(flash_data) (2026-02 flash.h:16-26).
FLASH_DATA_SIZE = {REVISION_2025_11: 173, REVISION_2026_02: 233}
#: STM32F411 datasheet: 128 KB sector erase, x32 parallelism: 1 s typical
#: (2 s max); byte programming 16 us typical.
FLASH_SECTOR_ERASE_TIME = 1.0
FLASH_BYTE_PROGRAM_TIME = 16e-6
#: How long `R` holds the CPU (erase of sector 6 plus byte programming,
#: inside the USB interrupt).
FLASH_WRITE_TIME = {r: FLASH_SECTOR_ERASE_TIME + n * FLASH_BYTE_PROGRAM_TIME for r, n in FLASH_DATA_SIZE.items()}


def _fdiv(a: float, b: float) -> float:
    """a / b in IEEE arithmetic (no exception on zero), rounded to float32."""
    if b == 0.0:
        if a == 0.0 or a != a:
            return math.nan
        return math.copysign(math.inf, a) * math.copysign(1.0, b)
    return f32(a / b)


def _roundf_to_int(x: float) -> int:
    """`int v = roundf(x)` on the Cortex-M4: round half away from zero, then
    the saturating float-to-int conversion (NaN -> 0)."""
    if x != x:
        return 0
    if x >= 2147483647.0:
        return 2147483647
    if x <= -2147483648.0:
        return -2147483648
    return int(math.copysign(math.floor(abs(x) + 0.5), x))


def _c_abs(v: int) -> int:
    return v if v == -2147483648 else abs(v)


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


def _safe_unsigned_subtract(a: int, b: int, limit: int) -> int:
    """motor.c `_safe_unsigned_subtract`, bug included: with limit 65536 the
    wrap branches can never be taken for 16-bit counts."""
    limit += 1
    if a < b and b - a > limit:
        return a + limit - b
    if a > b and a - b > limit:
        return limit - a + b
    return a - b


class FirmwareModel:
    """The firmware's state and behaviour. No I/O: `on_save` is called with
    the FlashSettings when an `R` command arrives (the shell writes the file).

    Public state (read and write freely from tests and controls):
    `motors_target_velocity`, `motors_desired_velocity`,
    `motors_actual_velocity`, `motors_ccr`, `transform` ([x, y, rotation]),
    `forward_kinematic`, `pid_speed`, `p`/`i`/`d` ([level][motor]),
    `motors_maximum_speed`, `software_estop`, `hardware_estop` (the button,
    2026-02), `estop_input_voltage` (2026-02, overrides the button),
    `battery_low_estop`, `overcurrent_estop` (2025-11's hardware flag),
    `battery1_voltage`/`battery2_voltage` (source voltages, before sag),
    `actuator_load` (extra battery2 amps, e.g. a stalled wheel),
    `hard_iron_max`, `hard_iron_min`, `soft_iron_matrix`, `serial`,
    `sequence_mode`, `noise`.
    """

    def __init__(
        self,
        *,
        revision: str = REVISION_2025_11,
        serial: tuple[int, int, int] = DEFAULT_SERIAL,
        seed: int | None = None,
        sequence_mode: bool = False,
        battery1_voltage: float = DEFAULT_BATTERY1_VOLTAGE,
        battery2_voltage: float = DEFAULT_BATTERY2_VOLTAGE,
        hardware_estop: bool = False,
        settings: FlashSettings | None = None,
        noise: bool = True,
        on_save: Callable[[FlashSettings], None] | None = None,
        booting: bool = False,
    ) -> None:
        if revision not in REVISIONS:
            raise ValueError(f"unknown revision {revision!r} (known: {', '.join(REVISIONS)})")
        serial = tuple(serial)
        if len(serial) != 3 or not all(isinstance(w, int) and 0 <= w <= 0xFFFFFFFF for w in serial):
            raise ValueError("serial must be three integers 0..0xFFFFFFFF")
        self.revision = revision
        self.serial: tuple[int, int, int] = serial  # type: ignore[assignment]
        self.rng = random.Random(seed)
        self.sequence_mode = sequence_mode
        self.noise = noise
        self.on_save = on_save
        #: The flash content (the settings of the last `R`), None when blank.
        self.saved: FlashSettings | None = settings

        self.pid_speed = [f32(v) for v in DEFAULT_PID_SPEED]
        self.p = [[DEFAULT_KP] * MOTORS for _ in range(LEVELS)]
        self.i = [[DEFAULT_KI] * MOTORS for _ in range(LEVELS)]
        self.d = [[DEFAULT_KD] * MOTORS for _ in range(LEVELS)]
        self.motors_maximum_speed = [f32(v) for v in DEFAULT_MAXIMUM_SPEED]
        self.hard_iron_max = [0.0, 0.0, 0.0]
        self.hard_iron_min = [0.0, 0.0, 0.0]
        self.soft_iron_matrix = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]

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
        self._wheel = [0.0] * MOTORS
        self._counts = [0.0] * MOTORS
        self._drive = [0.0] * MOTORS
        self.transform = [0.0, 0.0, 0.0]
        self.forward_kinematic = (0.0, 0.0, 0.0)
        self._prev_fk = (0.0, 0.0, 0.0)

        self.software_estop = False
        self.hardware_estop = hardware_estop  # the button (2026-02 input)
        self.estop_input_voltage: float | None = None
        self._hw_input_estop = False  # the ADC's verdict on the e-stop input
        self.battery_low_estop = False
        self.overcurrent_estop = False
        self.battery1_voltage = battery1_voltage
        self.battery2_voltage = battery2_voltage
        self.actuator_load = 0.0
        self._current2 = 0.0  # the physical battery2 current
        self._current_history = [0.0] * CURRENT_HISTORY_SIZE
        self._current_index = 0
        self._battery1 = McuPower(0.0, 0.0)
        self._battery2 = McuPower(0.0, 0.0)

        self._accel_offset = [0.0, 0.0, 0.0]
        self._gyro_offset = [0.0, 0.0, 0.0]
        self._imu_cov = (McuAxis(0.0, 0.0, 0.0),) * 3
        self._imu = McuImuData(*(McuAxis(0.0, 0.0, 0.0),) * 6)

        #: True until `finish_boot()` (only when constructed with booting=True).
        self.booting = bool(booting)
        # IMU_Init reads the flash first (2026-02), MOTOR_Init after the IMU
        # calibration; 2025-11 reads it in MOTOR_Init, before TIM9 starts.
        if settings is not None and self.has_imu:
            self._load_mag(settings)
        if not self.booting:
            self._init_after_boot()
        else:
            self._booted = False

        if self.revision == REVISION_2025_11:
            self._sample_power(0.0)  # the I2C monitor runs from the start

        #: PID ticks run so far (also the next sequence number).
        self.ticks = 0

    # --- derived state ----------------------------------------------------

    @property
    def has_imu(self) -> bool:
        return self.revision == REVISION_2026_02

    @property
    def emergency_stop(self) -> bool:
        """True while any stop holds the motor driver in standby."""
        return self.software_estop or self._hardware_flag or self.battery_low_estop

    @property
    def _hardware_flag(self) -> bool:
        # The firmware's hardware_emergency_stop slot: the over-current stop on
        # 2025-11 (main.c:171-174), the e-stop input on 2026-02 (power.c:29-36).
        return self.overcurrent_estop if not self.has_imu else self._hw_input_estop

    def _noise(self, sigma: float) -> float:
        return self.rng.gauss(0.0, sigma) if self.noise else 0.0

    # --- boot and flash ----------------------------------------------------

    def finish_boot(self) -> None:
        """The end of the boot window (2026-02: after the IMU calibration):
        MOTOR_Init loads the flash, ESTOP_Init, TIM9 starts, then main.c does
        MOTOR_Reset_Transform() and MOTOR_Set_Ik(0, 0, 0)."""
        if not self.booting:
            return
        self.booting = False
        self._init_after_boot()
        self.transform = [0.0, 0.0, 0.0]
        self._set_ik(0.0, 0.0, 0.0)

    def _init_after_boot(self) -> None:
        if self.saved is not None:
            self._load_motor(self.saved)
        if self.has_imu:
            self._calibrate_imu()
        self._booted = True

    def _load_motor(self, s: FlashSettings) -> None:
        self.pid_speed = [f32(v) for v in s.pid_speed]
        self.p = [[f32(v) for v in row] for row in s.p]
        self.i = [[f32(v) for v in row] for row in s.i]
        self.d = [[f32(v) for v in row] for row in s.d]
        self.motors_maximum_speed = [f32(v) for v in s.motors_maximum_speed]

    def _load_mag(self, s: FlashSettings) -> None:
        m = s.mag_calibration
        if m is None:  # written by 2025-11: erased bytes after its 173
            self.hard_iron_max = [ERASED_FLOAT] * 3
            self.hard_iron_min = [ERASED_FLOAT] * 3
            self.soft_iron_matrix = [ERASED_FLOAT] * 9
        else:
            self.hard_iron_max = [f32(v) for v in m.hard_iron_max]
            self.hard_iron_min = [f32(v) for v in m.hard_iron_min]
            self.soft_iron_matrix = [f32(v) for v in m.soft_iron_matrix]

    def apply_settings(self, s: FlashSettings) -> None:
        """Load settings as the firmware does from flash at reset."""
        self._load_motor(s)
        if self.has_imu:
            self._load_mag(s)

    def settings(self) -> FlashSettings:
        """What `R` writes to flash (2025-11: no magnetometer fields)."""
        mag = None
        if self.has_imu:
            mag = MagCalibration(list(self.hard_iron_max), list(self.hard_iron_min), list(self.soft_iron_matrix))
        return FlashSettings(
            pid_speed=list(self.pid_speed),
            p=[list(r) for r in self.p],
            i=[list(r) for r in self.i],
            d=[list(r) for r in self.d],
            motors_maximum_speed=list(self.motors_maximum_speed),
            mag_calibration=mag,
        )

    # --- replies ----------------------------------------------------------

    def pid_frame(self) -> McuPid:
        return McuPid(
            list(self.pid_speed),
            [list(r) for r in self.p],
            [list(r) for r in self.i],
            [list(r) for r in self.d],
            list(self.motors_maximum_speed),
        )

    def serial_frame(self) -> McuSerialNumber:
        a, b, c = self.serial
        return McuSerialNumber(serial_number_string(a, b, c), a, b, c)

    def mag_frame(self) -> McuMagCalibrationData:
        return McuMagCalibrationData(
            list(self.hard_iron_max), list(self.hard_iron_min), list(self.soft_iron_matrix)
        )

    # --- commands ---------------------------------------------------------

    def handle(self, cmd: Command) -> Frame | None:
        """Apply one decoded command; the reply frame for P, S and X (None otherwise).
        Out-of-range motor or level indices are ignored; never raises for any
        command the CommandDecoder can produce."""
        method = _HANDLERS.get(type(cmd))
        return method(self, cmd) if method is not None else None

    def _handle_user_velocity(self, m: int, target: float) -> None:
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

    def _set_ik(self, x: float, y: float, w: float) -> None:
        self.motors_target_velocity = inverse_kinematics(x, y, w)
        for m in range(MOTORS):
            self._handle_user_velocity(m, self.motors_target_velocity[m])

    def _on_estop(self, cmd: SoftwareEmergencyStop) -> None:
        self.software_estop = bool(cmd.enabled)

    def _on_ik(self, cmd: InverseKinematics) -> None:
        self._set_ik(cmd.x, cmd.y, cmd.rotation)

    def _on_motor(self, cmd: Motor) -> None:
        if 0 <= cmd.motor < MOTORS:  # the firmware also takes 4 (out of bounds); we ignore it
            v = f32(cmd.velocity)
            self.motors_target_velocity[cmd.motor] = v
            self._handle_user_velocity(cmd.motor, v)

    def _on_pid_speed(self, cmd: SetPidSpeed) -> None:
        self.pid_speed = [f32(v) for v in cmd.pid_speed]

    def _on_set_pid(self, cmd: SetPid) -> None:
        if 0 <= cmd.motor < MOTORS and 0 <= cmd.level < LEVELS:
            self.p[cmd.level][cmd.motor] = f32(cmd.p)
            self.i[cmd.level][cmd.motor] = f32(cmd.i)
            self.d[cmd.level][cmd.motor] = f32(cmd.d)

    def _on_save(self, cmd: SavePid) -> None:
        # 2025-11 erases the sector and programs only its 173 bytes: the
        # magnetometer fields a 2026-02 build would read are erased.
        settings = self.settings()
        self.saved = settings
        if self.on_save is not None:
            self.on_save(settings)

    def _on_max_speed(self, cmd: SetMotorMaximumSpeed) -> None:
        self.motors_maximum_speed = [f32(v) for v in cmd.speed]
        self._set_ik(0.0, 0.0, 0.0)  # usbd_cdc_if.c: MOTOR_Set_Ik(0, 0, 0) right after

    def _on_reset_transform(self, cmd: ResetTransform) -> None:
        self.transform = [0.0, 0.0, 0.0]

    def _on_set_mag(self, cmd: SetMagCalibration) -> None:
        if self.has_imu:
            self.hard_iron_max = [f32(v) for v in cmd.hard_iron_max]
            self.hard_iron_min = [f32(v) for v in cmd.hard_iron_min]
            self.soft_iron_matrix = [f32(v) for v in cmd.soft_iron_matrix]

    def _on_get_mag(self, cmd: GetMagCalibration) -> McuMagCalibrationData | None:
        return self.mag_frame() if self.has_imu else None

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
            lo, hi, a = 0, 1, _fdiv(f32(speed - ps[0]), f32(ps[1] - ps[0]))
        else:
            lo, hi, a = 1, 2, _fdiv(f32(speed - ps[1]), f32(ps[2] - ps[1]))
        if a <= 0.0:
            a = 0.0
        if a >= 1.0:
            a = 1.0

        def lerp(g):
            return f32(g[lo][m] + f32(a * f32(g[hi][m] - g[lo][m])))

        return lerp(p), lerp(i), lerp(d)

    def _plant(self, dt: float) -> None:
        """The wheels over the interval that ends at this tick, driven by what
        the PWM held since the previous tick."""
        enabled = not self.emergency_stop
        for m in range(MOTORS):
            w0 = self._wheel[m]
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
            self._wheel[m] = w
            self._counts[m] += travel * ENCODER_PPR / (2 * math.pi)

    def _latch_drive(self) -> None:
        for m in range(MOTORS):
            d = self.motors_desired_velocity[m]
            if d != d or d == 0.0:
                self._drive[m] = 0.0
                continue
            d = min(abs(d), DEFAULT_MAXIMUM_SPEED[m])  # the motor's no-load speed
            self._drive[m] = d if self._forward[m] else -d

    def _motor_pid(self, ms: int) -> None:
        # motor.c MOTOR_PID (2025-11 lines 502-596, 2026-02 lines 390-480)
        dt = f32(f32(float(ms)) / 1000.0)
        nov = not self.has_imu
        target = self.motors_target_velocity
        desired = self.motors_desired_velocity
        actual = self.motors_actual_velocity
        for m in range(MOTORS):
            value = int(math.floor(self._counts[m])) & 0xFFFF
            delta = _safe_unsigned_subtract(value, self._encoder_last[m], ENCODER_MAX)
            v = f32(_fdiv(float(delta), f32(ENCODER_PPR * dt)) * (2 * math.pi))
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
            derivative = _fdiv(f32(error - self._last_error[m]), dt)
            if nov:
                alpha = _fdiv(dt, f32(f32(D_FILTER_TAU) + dt))
                self._d_filter[m] = f32(self._d_filter[m] + f32(alpha * f32(derivative - self._d_filter[m])))
                pid_d = f32(-kd * self._d_filter[m])
            else:
                pid_d = f32(kd * derivative)
            total = f32(f32(pid_p + pid_i) + pid_d)
            out = _roundf_to_int(f32(_fdiv(total, maximum) * CCR_MAX))
            out = _c_abs(out) if desired[m] != 0 else 0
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
        self._prev_fk = self.forward_kinematic
        self.forward_kinematic = fk
        x, y, theta = self.transform
        c, s = math.cos(theta), math.sin(theta)
        self.transform = [
            f32(x + (fk[0] * c - fk[1] * s) * dt),
            f32(y + (fk[0] * s + fk[1] * c) * dt),
            f32(theta + f32(fk[2] * dt)),
        ]
        self._latch_drive()

    def _physical_current2(self) -> float:
        enabled = not self.emergency_stop
        current = 0.0
        if enabled:
            current = DRIVER_IDLE_CURRENT + sum(MOTOR_CURRENT_FULL_DUTY * c / CCR_MAX for c in self.motors_ccr)
            current += self._noise(0.01)
        return max(0.0, current + self.actuator_load)

    def _sample_power(self, dt: float) -> None:
        """The power monitor: 2025-11 INA over I2C, 2026-02 the ADC."""
        current2 = self._current2 = self._physical_current2()
        current1 = max(0.0, LOGIC_CURRENT + self._noise(0.005))
        v1 = self.battery1_voltage - BATTERY1_RESISTANCE * current1 + self._noise(0.002)
        v2 = self.battery2_voltage - BATTERY2_RESISTANCE * current2 + self._noise(0.002)
        if self.has_imu:
            # power.c:14-37; currents are never written (stay 0)
            def adc(volts: float) -> float:
                count = min(ADC_MAX, max(0, round(volts / ADC_VOLTS_PER_COUNT)))
                return f32(count * f32(ADC_VOLTS_PER_COUNT))

            b1, b2 = adc(v1), adc(v2)
            self._battery1 = McuPower(b1, 0.0)
            self._battery2 = McuPower(b2, 0.0)
            self.battery_low_estop = b2 < BATTERY_LOW_VOLTAGE
            estop_in = self.estop_input_voltage
            if estop_in is None:
                estop_in = ADC_MAX * ADC_VOLTS_PER_COUNT if self.hardware_estop else 0.0
            self._hw_input_estop = adc(estop_in) >= f32(ESTOP_VOLTAGE_THRESHOLD)
            return

        # 2025-11 main.c:132-190
        def ina(value: float, lsb: float) -> float:
            return f32(min(65535, max(0, round(value / lsb))) * lsb)

        c1 = ina(current1, INA_CURRENT_LSB)
        b1 = McuPower(ina(v1, INA_VOLTAGE_LSB), 0.0 if c1 > OVERCURRENT_LIMIT else c1)
        voltage2 = ina(v2, INA_VOLTAGE_LSB)
        self.battery_low_estop = voltage2 < BATTERY_LOW_VOLTAGE
        current = ina(current2, INA_CURRENT_LSB)
        samples = max(1, round(dt / (4 * I2C_READ_TIME)))
        history = self._current_history
        for _ in range(samples):
            history[self._current_index] = current
            self._current_index = (self._current_index + 1) % CURRENT_HISTORY_WRAP
        average = f32(sum(history) / CURRENT_HISTORY_SIZE)
        self.overcurrent_estop = average > OVERCURRENT_LIMIT
        self._battery1 = b1
        self._battery2 = McuPower(voltage2, 0.0 if current > OVERCURRENT_LIMIT else current)

    def tick(self, dt: float, elapsed_ms: int | None = None) -> McuData:
        """Advance one PID tick that ends dt seconds after the previous one;
        the McuData frame of that tick. elapsed_ms is the firmware's HAL tick
        delta (default round(dt * 1000))."""
        dt = max(0.0, dt)
        if self.booting:
            raise RuntimeError("the firmware is booting: TIM9 has not started yet")
        # The HAL tick counts whole ms; faster tick rates than the firmware's
        # (the simulator allows up to 10 kHz) keep 1 ms rather than divide by 0.
        ms = max(1, int(round(dt * 1000))) if elapsed_ms is None else int(elapsed_ms)
        ms = max(0, min(0xFFFFFFFF, ms))
        self._plant(dt)
        if not self.has_imu:
            self._sample_power(dt)
        self._motor_pid(ms)

        response_time = (self.ticks & 0xFFFFFFFF) if self.sequence_mode else ms
        self.ticks += 1
        frame = McuData(
            response_time,
            McuDof(*self.transform),
            McuDof(*self.forward_kinematic),
            list(self.motors_target_velocity),
            list(self.motors_desired_velocity),
            list(self.motors_actual_velocity),
            list(self.motors_ccr),
            self._battery1,
            self._battery2,
            self.software_estop,
            self._hardware_flag,
            self.battery_low_estop,
            self._imu if self.has_imu else None,
        )
        if self.has_imu:
            # main.c:124 IMU_Read_Start() after the frame; the SPI read ends
            # with POWER_Read_Start() (imu.c:327): both show in the next frame.
            self._imu = self._read_imu(dt)
            self._sample_power(dt)
        return frame

    # --- IMU (2026-02) ---------------------------------------------------------

    def _raw_imu(self, dt: float, at_rest: bool = False) -> tuple[list[int], list[int], list[int]]:
        n = self._noise
        if at_rest:
            accel = (0.0, 0.0, G_TO_MS2)
            gyro = (0.0, 0.0, 0.0)
            theta = self.transform[2]
        else:
            vx, vy, vw = self.forward_kinematic
            px, py, _ = self._prev_fk
            accel = ((vx - px) / dt if dt > 0 else 0.0, (vy - py) / dt if dt > 0 else 0.0, G_TO_MS2)
            gyro = (0.0, 0.0, vw)
            theta = self.transform[2]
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

    def _read_imu(self, dt: float) -> McuImuData:
        accel, gyro, mag = self._scaled(self._raw_imu(dt))
        ca, cg, cm = self._imu_cov
        return McuImuData(McuAxis(*accel), ca, McuAxis(*gyro), cg, McuAxis(*mag), cm)

    def _calibrate_imu(self) -> None:
        """imu.c _cablicate (lines 228-271) with _covariance_matrix (157-226):
        500 samples at rest; offsets from their means, the covariance fields
        from their standard deviations, in float."""
        self._accel_offset = [0.0, 0.0, 0.0]
        self._gyro_offset = [0.0, 0.0, 0.0]
        count = IMU_CALIBRATION_SAMPLES
        hist: list[list[list[float]]] = [[[], [], []], [[], [], []], [[], [], []]]
        acc = [[0.0] * 3, [0.0] * 3]
        for _ in range(count):
            sample = self._scaled(self._raw_imu(0.0, at_rest=True))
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
        self._imu_cov = tuple(stds)
        self._accel_offset = [f32(acc[0][k] / count) for k in range(3)]
        self._accel_offset[2] = f32(self._accel_offset[2] - G_TO_MS2)
        self._gyro_offset = [f32(acc[1][k] / count) for k in range(3)]
        self._imu = McuImuData(
            McuAxis(0.0, 0.0, 0.0), stds[0], McuAxis(0.0, 0.0, 0.0), stds[1], McuAxis(0.0, 0.0, 0.0), stds[2]
        )


_HANDLERS: dict[type, Callable] = {
    SoftwareEmergencyStop: FirmwareModel._on_estop,
    InverseKinematics: FirmwareModel._on_ik,
    Motor: FirmwareModel._on_motor,
    SetPidSpeed: FirmwareModel._on_pid_speed,
    GetPid: lambda self, cmd: self.pid_frame(),
    SetPid: FirmwareModel._on_set_pid,
    SavePid: FirmwareModel._on_save,
    SetMotorMaximumSpeed: FirmwareModel._on_max_speed,
    GetSerialNumber: lambda self, cmd: self.serial_frame(),
    ResetTransform: FirmwareModel._on_reset_transform,
    SetMagCalibration: FirmwareModel._on_set_mag,
    GetMagCalibration: FirmwareModel._on_get_mag,
}
