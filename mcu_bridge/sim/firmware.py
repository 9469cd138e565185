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
This module models main.c (the boot order, the tick, the serial number),
usbd_cdc_if.c (the command dispatch) and flash.c (what `R` saves); the
subsystems are parts it composes, each modelling its own source files:

- kinematics.py: the float32 arithmetic and the inverse/forward kinematics;
- motors.py (`Motors`): motor.c, the PID, the ramp, the wheel plant, odometry;
- power.py (`Power`): the battery monitor and the emergency stops;
- imu.py (`Imu`): imu.c, the raw IMU, the boot calibration, the magnetometer;
- flash.py: the flash page as a JSON file.

What main.c and flash.c do:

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

import random
from collections.abc import Callable

from mcu_bridge.protocol import (
    REVISION_2025_11,
    REVISION_2026_02,
    Command,
    GetMagCalibration,
    GetPid,
    GetSerialNumber,
    InverseKinematics,
    McuData,
    McuDof,
    McuMagCalibrationData,
    McuPid,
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

from .delegate import Delegate
from .flash import FlashSettings
from .imu import (
    ACCEL_NOISE,
    ACCEL_SCALE,
    DEG_TO_RAD,
    ERASED_FLOAT,
    G_TO_MS2,
    GYRO_NOISE,
    GYRO_SCALE,
    IMU_CALIBRATION_SAMPLES,
    MAG_HORIZONTAL,
    MAG_NOISE,
    MAG_SCALE,
    MAG_VERTICAL,
    Imu,
)
from .kinematics import (
    LX,
    LY,
    WHEEL_RADIUS,
    K,
    f32,
    forward_kinematics,
    inverse_kinematics,
)
from .motors import (
    CCR_MAX,
    D_FILTER_TAU,
    DEFAULT_KD,
    DEFAULT_KI,
    DEFAULT_KP,
    DEFAULT_MAXIMUM_SPEED,
    DEFAULT_PID_SPEED,
    ENCODER_MAX,
    ENCODER_PPR,
    LEVELS,
    MOTOR_NOISE,
    MOTOR_TIME_CONSTANT,
    MOTORS,
    RAMP_STEP,
    STOP_THRESHOLD,
    Motors,
)
from .power import (
    ADC_MAX,
    ADC_VOLTS_PER_COUNT,
    BATTERY1_RESISTANCE,
    BATTERY2_RESISTANCE,
    BATTERY_LOW_VOLTAGE,
    CURRENT_HISTORY_SIZE,
    CURRENT_HISTORY_WRAP,
    DEFAULT_BATTERY1_VOLTAGE,
    DEFAULT_BATTERY2_VOLTAGE,
    DRIVER_IDLE_CURRENT,
    ESTOP_VOLTAGE_THRESHOLD,
    I2C_READ_TIME,
    INA_CURRENT_LSB,
    INA_VOLTAGE_LSB,
    LOGIC_CURRENT,
    MOTOR_CURRENT_FULL_DUTY,
    OVERCURRENT_LIMIT,
    Power,
)

# The subsystems' constants and helpers stay importable from here, where
# they were defined before the split (tests and benchmarks import them).
__all__ = [
    "ACCEL_NOISE",
    "ACCEL_SCALE",
    "ADC_MAX",
    "ADC_VOLTS_PER_COUNT",
    "BATTERY1_RESISTANCE",
    "BATTERY2_RESISTANCE",
    "BATTERY_LOW_VOLTAGE",
    "BOOT_DELAY",
    "CCR_MAX",
    "CURRENT_HISTORY_SIZE",
    "CURRENT_HISTORY_WRAP",
    "DEFAULT_BATTERY1_VOLTAGE",
    "DEFAULT_BATTERY2_VOLTAGE",
    "DEFAULT_KD",
    "DEFAULT_KI",
    "DEFAULT_KP",
    "DEFAULT_MAXIMUM_SPEED",
    "DEFAULT_PID_SPEED",
    "DEFAULT_SERIAL",
    "DEG_TO_RAD",
    "DRIVER_IDLE_CURRENT",
    "D_FILTER_TAU",
    "ENCODER_MAX",
    "ENCODER_PPR",
    "ERASED_FLOAT",
    "ESTOP_VOLTAGE_THRESHOLD",
    "FLASH_BYTE_PROGRAM_TIME",
    "FLASH_DATA_SIZE",
    "FLASH_SECTOR_ERASE_TIME",
    "FLASH_WRITE_TIME",
    "GYRO_NOISE",
    "GYRO_SCALE",
    "G_TO_MS2",
    "I2C_READ_TIME",
    "IMU_CALIBRATION_SAMPLES",
    "INA_CURRENT_LSB",
    "INA_VOLTAGE_LSB",
    "LEVELS",
    "LOGIC_CURRENT",
    "LX",
    "LY",
    "MAG_HORIZONTAL",
    "MAG_NOISE",
    "MAG_SCALE",
    "MAG_VERTICAL",
    "MOTORS",
    "MOTOR_CURRENT_FULL_DUTY",
    "MOTOR_NOISE",
    "MOTOR_TIME_CONSTANT",
    "OVERCURRENT_LIMIT",
    "RAMP_STEP",
    "REVISIONS",
    "STOP_THRESHOLD",
    "WHEEL_RADIUS",
    "FirmwareModel",
    "K",
    "f32",
    "forward_kinematics",
    "inverse_kinematics",
]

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


class FirmwareModel:
    """The firmware's state and behaviour. No I/O: `on_save` is called with
    the FlashSettings when an `R` command arrives (the shell writes the file).

    The state lives in the parts (`motors`, `power`, `imu`); the model keeps
    each public name of it, for reading and writing alike (read and write
    freely from tests and controls):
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

    # --- the parts' state, under the model's names --------------------------
    motors_target_velocity = Delegate("motors")
    motors_desired_velocity = Delegate("motors")
    motors_actual_velocity = Delegate("motors")
    motors_ccr = Delegate("motors")
    transform = Delegate("motors")
    forward_kinematic = Delegate("motors")
    pid_speed = Delegate("motors")
    p = Delegate("motors")
    i = Delegate("motors")
    d = Delegate("motors")
    motors_maximum_speed = Delegate("motors")
    _wheel = Delegate("motors", "wheel")  # the plant's true wheel speeds
    software_estop = Delegate("power")
    hardware_estop = Delegate("power")
    estop_input_voltage = Delegate("power")
    battery_low_estop = Delegate("power")
    overcurrent_estop = Delegate("power")
    battery1_voltage = Delegate("power")
    battery2_voltage = Delegate("power")
    actuator_load = Delegate("power")
    _current2 = Delegate("power", "current2")  # the physical battery2 current
    hard_iron_max = Delegate("imu")
    hard_iron_min = Delegate("imu")
    soft_iron_matrix = Delegate("imu")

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

        # One random source for all parts, drawn in the firmware's order.
        self.motors = Motors(self._noise, filtered_d=not self.has_imu)
        self.power = Power(
            self._noise,
            adc=self.has_imu,
            battery1_voltage=battery1_voltage,
            battery2_voltage=battery2_voltage,
            hardware_estop=hardware_estop,
        )
        self.imu = Imu(self._noise)

        #: True until `finish_boot()` (only when constructed with booting=True).
        self.booting = bool(booting)
        # IMU_Init reads the flash first (2026-02), MOTOR_Init after the IMU
        # calibration; 2025-11 reads it in MOTOR_Init, before TIM9 starts.
        if settings is not None and self.has_imu:
            self.imu.load(settings)
        if not self.booting:
            self._init_after_boot()
        else:
            self._booted = False

        if self.revision == REVISION_2025_11:
            self.power.sample(0.0, self.motors.motors_ccr)  # the I2C monitor runs from the start

        #: PID ticks run so far (also the next sequence number).
        self.ticks = 0

    # --- derived state ----------------------------------------------------

    @property
    def has_imu(self) -> bool:
        return self.revision == REVISION_2026_02

    @property
    def emergency_stop(self) -> bool:
        """True while any stop holds the motor driver in standby."""
        return self.power.emergency_stop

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
        self.motors.transform = [0.0, 0.0, 0.0]
        self.motors.set_ik(0.0, 0.0, 0.0)

    def _init_after_boot(self) -> None:
        if self.saved is not None:
            self.motors.load(self.saved)
        if self.has_imu:
            self.imu.calibrate(self.motors.transform[2])
        self._booted = True

    def apply_settings(self, s: FlashSettings) -> None:
        """Load settings as the firmware does from flash at reset."""
        self.motors.load(s)
        if self.has_imu:
            self.imu.load(s)

    def settings(self) -> FlashSettings:
        """What `R` writes to flash (2025-11: no magnetometer fields)."""
        m = self.motors
        return FlashSettings(
            pid_speed=list(m.pid_speed),
            p=[list(r) for r in m.p],
            i=[list(r) for r in m.i],
            d=[list(r) for r in m.d],
            motors_maximum_speed=list(m.motors_maximum_speed),
            mag_calibration=self.imu.calibration() if self.has_imu else None,
        )

    # --- replies ----------------------------------------------------------

    def pid_frame(self) -> McuPid:
        return self.motors.pid_frame()

    def serial_frame(self) -> McuSerialNumber:
        a, b, c = self.serial
        return McuSerialNumber(serial_number_string(a, b, c), a, b, c)

    def mag_frame(self) -> McuMagCalibrationData:
        return self.imu.mag_frame()

    # --- commands ---------------------------------------------------------

    def handle(self, cmd: Command) -> Frame | None:
        """Apply one decoded command; the reply frame for P, S and X (None otherwise).
        Out-of-range motor or level indices are ignored; never raises for any
        command the CommandDecoder can produce."""
        method = _HANDLERS.get(type(cmd))
        return method(self, cmd) if method is not None else None

    def _on_estop(self, cmd: SoftwareEmergencyStop) -> None:
        self.power.software_estop = bool(cmd.enabled)

    def _on_ik(self, cmd: InverseKinematics) -> None:
        self.motors.set_ik(cmd.x, cmd.y, cmd.rotation)

    def _on_motor(self, cmd: Motor) -> None:
        self.motors.set_motor(cmd.motor, cmd.velocity)

    def _on_pid_speed(self, cmd: SetPidSpeed) -> None:
        self.motors.pid_speed = [f32(v) for v in cmd.pid_speed]

    def _on_set_pid(self, cmd: SetPid) -> None:
        self.motors.set_pid(cmd.motor, cmd.level, cmd.p, cmd.i, cmd.d)

    def _on_save(self, cmd: SavePid) -> None:
        # 2025-11 erases the sector and programs only its 173 bytes: the
        # magnetometer fields a 2026-02 build would read are erased.
        settings = self.settings()
        self.saved = settings
        if self.on_save is not None:
            self.on_save(settings)

    def _on_max_speed(self, cmd: SetMotorMaximumSpeed) -> None:
        self.motors.set_maximum_speed(cmd.speed)

    def _on_reset_transform(self, cmd: ResetTransform) -> None:
        self.motors.transform = [0.0, 0.0, 0.0]

    def _on_set_mag(self, cmd: SetMagCalibration) -> None:
        if self.has_imu:
            self.imu.set_calibration(cmd.hard_iron_max, cmd.hard_iron_min, cmd.soft_iron_matrix)

    def _on_get_mag(self, cmd: GetMagCalibration) -> McuMagCalibrationData | None:
        return self.mag_frame() if self.has_imu else None

    # --- the PID tick -------------------------------------------------------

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
        motors, power = self.motors, self.power
        motors.plant(dt, not power.emergency_stop)
        if not self.has_imu:
            power.sample(dt, motors.motors_ccr)
        motors.pid(ms)

        response_time = (self.ticks & 0xFFFFFFFF) if self.sequence_mode else ms
        self.ticks += 1
        frame = McuData(
            response_time,
            McuDof(*motors.transform),
            McuDof(*motors.forward_kinematic),
            list(motors.motors_target_velocity),
            list(motors.motors_desired_velocity),
            list(motors.motors_actual_velocity),
            list(motors.motors_ccr),
            power.battery1,
            power.battery2,
            power.software_estop,
            power.hardware_flag,
            power.battery_low_estop,
            self.imu.data if self.has_imu else None,
        )
        if self.has_imu:
            # main.c:124 IMU_Read_Start() after the frame; the SPI read ends
            # with POWER_Read_Start() (imu.c:327): both show in the next frame.
            self.imu.read(dt, motors.forward_kinematic, motors.prev_forward_kinematic, motors.transform[2])
            power.sample(dt, motors.motors_ccr)
        return frame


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
