"""Issue 13, row by row: the virtual MCU against the firmware source, through the pty.

Every expected number is derived here from the firmware of github
yukaitung/lgdxrobot2-mcu, revision ee6cd89 (9 Nov 2025, "2025-11") and the
current main bd51d53 ("2026-02"); each test cites file and line. Commands
are written with the codec's bytes, frames read with the codec's decoder.
The simulator runs with noise off, so the plant is deterministic and the
firmware arithmetic gives exact values.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
import termios
import time

import pytest
from harness import truth
from test_sim import Client, send

from mcu_bridge.protocol import (
    McuData,
    McuMagCalibrationData,
    McuPid,
    McuSerialNumber,
    Motor,
    SavePid,
    SoftwareEmergencyStop,
    encode_command,
)
from mcu_bridge.sim import VirtualMcu
from mcu_bridge.sim.firmware import BOOT_DELAY, FLASH_WRITE_TIME

BOTH = pytest.mark.parametrize("revision", ["2025-11", "2026-02"])


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


# configuation.h (both revisions, lines 7-9, 14, 21) and main.c htim2 Period 9599
R32 = f32(0.0375)
K32 = f32(f32(0.082) + f32(0.104))
INV_R = f32(1 / R32)
MAX = [f32(12.8520), f32(12.0586), f32(11.7413), f32(10.4720)]
RAMP = f32(0.1)
PWM = 9599


def ik(x: float, y: float, w: float) -> list[float]:
    """MOTOR_Set_Ik in float (ee6cd89 motor.c:360-363, bd51d53 motor.c:294-297)."""
    x, y, w = f32(x), f32(y), f32(w)
    kw = f32(K32 * w)
    return [
        f32(INV_R * f32(f32(x - y) - kw)),
        f32(INV_R * f32(f32(x + y) + kw)),
        f32(INV_R * f32(f32(x + y) - kw)),
        f32(INV_R * f32(f32(x - y) + kw)),
    ]


def ccr(total: float, maximum: float) -> int:
    """roundf((P + I + D) / motor_max_speed * pwm_counter_max), then abs()
    (ee6cd89 motor.c:541-542, bd51d53 motor.c:426-427), clamped to 9599."""
    v = f32(f32(total / maximum) * PWM)
    return min(PWM, abs(int(math.copysign(math.floor(abs(v) + 0.5), v))))


@contextlib.asynccontextmanager
async def sim(revision: str = "2025-11", **kw):
    kw.setdefault("noise", False)
    kw.setdefault("seed", 0)
    kw.setdefault("boot_delay", 0)
    kw.setdefault("flash_write_time", 0)
    async with VirtualMcu(revision=revision, **kw) as mcu:
        c = Client(mcu.path)
        try:
            yield mcu, c
        finally:
            c.close()


async def cmd(mcu, c, name, args=None):
    return await send(mcu, c, encode_command(name, args))


async def first_after(mcu, c, name, args=None, *, last=None, timeout=2.0):
    """Send a command; the last frame made before it took effect (None if not
    seen) and the first after (the firmware applies commands between ticks).
    Needs sequence_mode; `last` is the newest frame the test already took."""
    marks: list[int] = []
    hook = lambda _cmd: marks.append(mcu.model.ticks)  # noqa: E731
    mcu.on_command.append(hook)
    try:
        await cmd(mcu, c, name, args)
    finally:
        mcu.on_command.remove(hook)
    tick = marks[0]  # frames 0..tick-1 were made before the command
    frames = [last] if last is not None else []
    deadline = time.monotonic() + timeout
    while not frames or frames[-1].response_time < tick:
        frames.append(await c.frame(timeout=max(0.1, deadline - time.monotonic())))
    before = next((f for f in frames if f.response_time == tick - 1), None)
    after = frames[-1]
    assert after.response_time == tick
    return before, after


async def until(cond, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not truth(cond()):
        assert time.monotonic() < deadline, "condition not met in time"
        await asyncio.sleep(0.005)


# --- row 1: desired is a magnitude ---------------------------------------------------


@BOTH
async def test_row1_desired_velocity_is_a_magnitude(revision):
    # ee6cd89 motor.c:185-186 / bd51d53 motor.c:137-138: the sign goes to the
    # direction pin, target_velocity = fabs(target_velocity); 203-206 / 154-157:
    # desired = that magnitude.
    async with sim(revision, sequence_mode=True) as (mcu, c):
        _, f = await first_after(mcu, c, "inverse_kinematics", {"x": 0.1, "y": 0.05, "rotation": 0.5})
        expected = ik(0.1, 0.05, 0.5)
        assert expected[0] == pytest.approx(-1.1467, abs=1e-4)
        assert f.motors_target_velocity == expected
        assert f.motors_desired_velocity == [abs(v) for v in expected]
        assert f.motors_desired_velocity[0] == pytest.approx(1.1467, abs=1e-4)


# --- row 2: targets are never clamped -----------------------------------------------


@BOTH
async def test_row2_targets_are_never_clamped(revision):
    # MOTOR_Set_Ik (ee6cd89 motor.c:358-368, bd51d53 motor.c:292-302) has no
    # clamp; only the encoder reading is filtered against the maximum
    # (ee6cd89 motor.c:518-519, bd51d53 motor.c:406-407).
    async with sim(revision, sequence_mode=True) as (mcu, c):
        _, f = await first_after(mcu, c, "inverse_kinematics", {"x": 1.0, "y": 0.0, "rotation": 0.0})
        assert f.motors_target_velocity == [f32(INV_R * 1.0)] * 4
        assert f.motors_target_velocity[0] == pytest.approx(26.667, abs=1e-3)
        assert f.motors_desired_velocity == f.motors_target_velocity
        frames = [await c.frame() for _ in range(60)]
        assert all(abs(a) <= m for fr in frames for a, m in zip(fr.motors_actual_velocity, MAX))


# --- row 3: a reversal takes |target| at once -------------------------------------------


@BOTH
async def test_row3_reversal_takes_the_new_magnitude_at_once(revision):
    # _handle_user_velocity: |-5| >= |actual| (about 2) -> desired = 5 at once
    # (ee6cd89 motor.c:203-206, bd51d53 motor.c:154-157).
    async with sim(revision, sequence_mode=True) as (mcu, c):
        await cmd(mcu, c, "motor", {"motor": 0, "velocity": 2.0})
        last = await c.frame(pred=lambda f: f.motors_actual_velocity[0] > 1.8, timeout=3)
        before, f = await first_after(mcu, c, "motor", {"motor": 0, "velocity": -5.0}, last=last)
        assert before.motors_desired_velocity[0] == 2.0
        assert f.motors_target_velocity[0] == -5.0
        assert f.motors_desired_velocity[0] == 5.0


# --- row 4: a slow-down starts from |actual| - 0.1 and steps again in the tick -------------


@BOTH
async def test_row4_slow_down_starts_from_the_actual_speed_and_steps_in_the_same_tick(revision):
    # _handle_user_velocity: desired = |actual| - MOTOR_SPEED_RAMP (ee6cd89
    # motor.c:211, bd51d53 motor.c:162); then MOTOR_PID's "speed down" step
    # takes another 0.1f (ee6cd89 motor.c:571-576, bd51d53 motor.c:455-460).
    async with sim(revision, sequence_mode=True) as (mcu, c):
        await cmd(mcu, c, "motor", {"motor": 0, "velocity": 10.0})
        last = await c.frame(pred=lambda f: f.motors_actual_velocity[0] > 9.9, timeout=3)
        before, f = await first_after(mcu, c, "motor", {"motor": 0, "velocity": 2.0}, last=last)
        a = abs(before.motors_actual_velocity[0])
        assert f.motors_desired_velocity[0] == f32(f32(a - RAMP) - RAMP)
        nxt = await c.frame()
        assert nxt.motors_desired_velocity[0] == f32(f.motors_desired_velocity[0] - RAMP)


# --- row 5: CCR is the PID only, gains interpolated, D per revision -----------------------


@BOTH
async def test_row5_ccr_is_the_pid_scaled_by_the_maximum_speed(revision):
    # bd51d53 motor.c:414-426 / ee6cd89 motor.c:526-541 with Kp 1, Ki 0, Kd 0
    # (configuation.h:18-20): desired 5, actual 0 on the first tick.
    async with sim(revision, sequence_mode=True) as (mcu, c):
        _, f = await first_after(mcu, c, "motor", {"motor": 0, "velocity": 5.0})
        assert f.motors_actual_velocity[0] == 0.0
        assert f.motors_ccr[0] == ccr(5.0, MAX[0]) == 3734


@BOTH
async def test_row5_gains_are_interpolated_between_levels(revision):
    # _get_pid_from_speed (ee6cd89 motor.c:470-500, bd51d53 motor.c:358-388):
    # 3.5 lies half way between pid_speed 2 and 5, so Kp = 1 + 0.5 * (3 - 1).
    async with sim(revision, sequence_mode=True) as (mcu, c):
        await cmd(mcu, c, "set_pid", {"motor": 1, "level": 1, "p": 3.0, "i": 0.0, "d": 0.0})
        _, f = await first_after(mcu, c, "motor", {"motor": 1, "velocity": 3.5})
        a = f32(f32(3.5 - 2.0) / f32(5.0 - 2.0))
        kp = f32(1.0 + f32(a * f32(3.0 - 1.0)))
        assert kp == 2.0
        assert f.motors_ccr[1] == ccr(f32(kp * 3.5), MAX[1]) == 5572


@BOTH
async def test_row5_derivative_term_per_revision(revision):
    # Kd only (0.001 on every level), desired 5, first tick: error 5, last 0, dt 0.01.
    # bd51d53 motor.c:423: D = Kd * (e - e_last) / dt.
    # ee6cd89 motor.c:535-539: filtered with tau 0.04 (alpha = dt / (tau + dt))
    # and negated; abs() at 542 makes the CCR positive again.
    async with sim(revision, sequence_mode=True) as (mcu, c):
        for level in range(3):
            await cmd(mcu, c, "set_pid", {"motor": 0, "level": level, "p": 0.0, "i": 0.0, "d": 0.001})
        _, f = await first_after(mcu, c, "motor", {"motor": 0, "velocity": 5.0})
        dt = f32(f32(10.0) / 1000.0)
        kd = f32(0.001)
        derivative = f32(f32(5.0 - 0.0) / dt)
        if revision == "2026-02":
            d = f32(kd * derivative)
            assert f.motors_ccr[0] == ccr(d, MAX[0]) == 373
        else:
            alpha = f32(dt / f32(f32(0.04) + dt))
            filtered = f32(0.0 + f32(alpha * f32(derivative - 0.0)))
            d = f32(-kd * filtered)
            assert f.motors_ccr[0] == ccr(d, MAX[0]) == 75


# --- row 6: e-stop keeps the PID running ----------------------------------------------


@BOTH
async def test_row6_emergency_stop_keeps_the_pid_running_and_winding_up(revision):
    # ee6cd89 motor.c:434-450 / bd51d53 estop.c:34-51: only DRxSTBY goes low;
    # MOTOR_PID still runs every tick (main.c TIM9 callback) and sets CCR.
    async with sim(revision) as (mcu, c):
        await cmd(mcu, c, "motor", {"motor": 0, "velocity": 5.0})
        await c.frame(pred=lambda f: f.motors_actual_velocity[0] > 4.5, timeout=3)
        await cmd(mcu, c, "software_emergency_stop", {"enabled": True})
        await until(lambda: mcu.model._wheel[0] == 0.0)  # coasted to a stop
        c.drain()
        await c.frame(pred=lambda f: f.motors_actual_velocity[0] == 0.0)
        f = await c.frame()
        assert f.software_emergency_stop_enabled and f.motors_desired_velocity[0] == 5.0
        assert f.motors_actual_velocity[0] == 0.0
        assert f.motors_ccr[0] == ccr(5.0, MAX[0]) == 3734  # error 5 - 0, Kp 1
        # The integral has been summing the error all along (trapezoidal rule,
        # ee6cd89 motor.c:530-532, bd51d53 motor.c:418-420; it is only cleared
        # when the output is 0, 563-567 / 448-451): Ki 2 at level 1 (desired 5
        # = pid_speed[1]) saturates the output at once.
        await cmd(mcu, c, "set_pid", {"motor": 0, "level": 1, "p": 1.0, "i": 2.0, "d": 0.0})
        f = await c.frame(pred=lambda f: f.motors_ccr[0] == PWM, timeout=3)
        assert f.motors_actual_velocity[0] == 0.0 and f.software_emergency_stop_enabled


# --- row 7: V changes the PWM scale and the anomaly filter and zeroes the state -------------


@BOTH
async def test_row7_set_maximum_speed_rescales_and_zeroes(revision):
    # usbd_cdc_if.c (ee6cd89 323-328, bd51d53 333-338): set the maximum speeds,
    # then MOTOR_Set_Ik(0, 0, 0): _handle_user_velocity(0) zeroes CCR, actual,
    # desired, target and the PID state at once (ee6cd89 motor.c:188-200,
    # bd51d53 motor.c:140-151).
    async with sim(revision, sequence_mode=True) as (mcu, c):
        wheel_at: dict[int, float] = {}  # the wheel's own speed at the tick that made each frame
        mcu.on_frame.append(lambda f: wheel_at.__setitem__(f.response_time, mcu.model._wheel[0]))
        await cmd(mcu, c, "motor", {"motor": 0, "velocity": 5.0})
        last = await c.frame(pred=lambda f: f.motors_actual_velocity[0] > 4.5, timeout=3)
        _, f = await first_after(mcu, c, "set_motor_maximum_speed", {"speed": [4.0, 4.0, 4.0, 4.0]}, last=last)
        assert f.motors_target_velocity[0] == f.motors_desired_velocity[0] == 0.0 and f.motors_ccr[0] == 0
        # the coasting wheel still turns above 4: the filter keeps the zeroed last reading
        # (the wheel as it was at that frame's tick: by now it may have coasted on)
        assert f.motors_actual_velocity[0] == 0.0 and wheel_at[f.response_time] > 4.0
        # The PWM scale is the new maximum (motor.c 541 / 426): 2 / 4 * 9599.
        await until(lambda: mcu.model._wheel[0] == 0.0)
        _, f = await first_after(mcu, c, "motor", {"motor": 0, "velocity": 2.0})
        assert f.motors_ccr[0] == ccr(2.0, f32(4.0)) == 4800
        # The anomaly filter (518-519 / 406-407): a wheel turning at 5 rad/s
        # reads above the new maximum, so the reading stays at the last one <= 4.
        await cmd(mcu, c, "motor", {"motor": 0, "velocity": 5.0})
        frames = [await c.frame() for _ in range(60)]
        assert all(f.motors_actual_velocity[0] <= 4.0 for f in frames)
        assert frames[-1].motors_actual_velocity[0] == frames[-10].motors_actual_velocity[0] > 3.0
        assert mcu.model._wheel[0] > 4.5  # while the wheel itself turns faster


# --- row 8: battery current per revision ----------------------------------------------


async def test_row8_current_revision_reports_no_current():
    # bd51d53 main.c:109-110 sets only the voltages; mcu_data is static (all 0).
    async with sim("2026-02") as (mcu, c):
        await cmd(mcu, c, "inverse_kinematics", {"x": 0.3, "y": 0.0, "rotation": 0.0})
        mcu.model.actuator_load = 5.0
        frames = [await c.frame() for _ in range(20)]
        assert all(f.battery1.current == 0.0 and f.battery2.current == 0.0 for f in frames)
        assert frames[-1].battery2.voltage > 15.0


async def test_row8_nov_2025_reports_more_than_15_amps_as_zero():
    # ee6cd89 main.c:157-179: current = register * 0.001; if (current > 15) current = 0.
    async with sim("2025-11") as (mcu, c):
        mcu.model.actuator_load = 14.0
        f = await c.frame(pred=lambda f: f.battery2.current > 13.0)
        assert f.battery2.current == pytest.approx(14.0 + 0.08, abs=0.002)  # + the idle driver
        mcu.model.actuator_load = 16.0
        f = await c.frame(pred=lambda f: f.battery2.current == 0.0)
        assert mcu.model._current2 > 15.0  # the physical current
        assert f.battery1.current == pytest.approx(0.42, abs=0.001)


# --- row 9: the hardware e-stop per revision ---------------------------------------------


async def test_row9_nov_2025_trips_on_over_current_only_at_about_30_amps():
    # ee6cd89 main.c:162-174: history of 20, index "%= 10", average over 20:
    # ten samples of I give I / 2, so it trips when I > 30 A. There is no
    # e-stop input (no EXTI or ADC for it in ee6cd89).
    async with sim("2025-11") as (mcu, c):
        mcu.set_hardware_estop(True)
        mcu.model.actuator_load = 29.0
        frames = [await c.frame() for _ in range(50)]
        assert not any(f.hardware_emergency_stop_enabled for f in frames)
        assert frames[-1].battery2.current == 0.0  # above 15 A: reported as 0
        mcu.model.actuator_load = 31.0
        f = await c.frame(pred=lambda f: f.hardware_emergency_stop_enabled)
        mcu.model.actuator_load = 0.0
        f = await c.frame(pred=lambda f: not f.hardware_emergency_stop_enabled)


async def test_row9_current_revision_reads_the_estop_input_against_2_8_volts():
    # bd51d53 power.c:18 and 29-36: estop_voltage = ADC count * 0.00628571428
    # (power.h:5) >= 2.8 (power.h:6). 2.80 V is count 445 -> 2.7971 V: no
    # stop; 2.81 V is count 447 -> 2.8097 V: stop. No over-current check.
    assert f32(445 * f32(0.00628571428)) < 2.8 <= f32(446 * f32(0.00628571428))
    async with sim("2026-02") as (mcu, c):
        mcu.model.actuator_load = 100.0
        mcu.model.estop_input_voltage = 2.80
        frames = [await c.frame() for _ in range(30)]
        assert not any(f.hardware_emergency_stop_enabled for f in frames)
        mcu.model.estop_input_voltage = 2.81
        await c.frame(pred=lambda f: f.hardware_emergency_stop_enabled)
        mcu.model.estop_input_voltage = None
        await c.frame(pred=lambda f: not f.hardware_emergency_stop_enabled)
        mcu.set_hardware_estop(True)  # the button: full scale on the input
        await c.frame(pred=lambda f: f.hardware_emergency_stop_enabled)


# --- row 10: the soft-iron bug ----------------------------------------------------


async def test_row10_soft_iron_uses_the_same_axis_reading_in_all_terms():
    # bd51d53 imu.c:135-155: hardX, hardY and hardZ are all computed from the
    # one axis's `value`. At heading 0 the field is (20, 0, -40) uT: counts
    # (133, 0, -267) of 0.15 uT (imu.h:69).
    matrix = [1.0, 0.5, 0.0, 0.0, 1.0, 0.0, 0.25, 0.0, 1.0]
    async with sim("2026-02") as (mcu, c):
        await cmd(mcu, c, "set_mag_calibration", {"hard_iron_max": [0, 0, 0], "hard_iron_min": [0, 0, 0], "soft_iron_matrix": matrix})
        f = await c.frame(pred=lambda f: f.imu.magnetometer.x not in (0.0, f32(133 * 0.15)))  # read after the command
        v = [f32(133 * 0.15), f32(0 * 0.15), f32(-267 * 0.15)]
        bug = [f32(sum(matrix[3 * a + k] * v[a] for k in range(3))) for a in range(3)]
        product = [f32(sum(matrix[3 * a + k] * v[k] for k in range(3))) for a in range(3)]
        got = [f.imu.magnetometer.x, f.imu.magnetometer.y, f.imu.magnetometer.z]
        assert got == bug
        assert got != product and got[0] == pytest.approx(29.925, abs=1e-4)


# --- row 11: "covariance" is a standard deviation from the boot ---------------------------


async def test_row11_covariance_fields_carry_a_standard_deviation_from_boot():
    # bd51d53 imu.c:208-213: sqrtf(sum of squares / 500) -> a standard
    # deviation; computed only in _cablicate (imu.c:259) at boot.
    async with sim("2026-02", noise=True, seed=5) as (mcu, c):
        await cmd(mcu, c, "inverse_kinematics", {"x": 0.2, "y": 0.0, "rotation": 0.5})
        frames = [await c.frame() for _ in range(30)]
        covs = [(f.imu.accelerometer_covariance, f.imu.gyroscope_covariance, f.imu.magnetometer_covariance) for f in frames]
        assert all(c_ == covs[0] for c_ in covs)  # the same in every frame, moving or not
        accel, gyro, mag = covs[0]
        # noise of 0.02 m/s^2, 0.002 rad/s, 0.3 uT (the simulator's): the
        # fields are near these (standard deviations), not their squares.
        assert all(0.015 < v < 0.025 for v in (accel.x, accel.y, accel.z))
        assert all(0.0015 < v < 0.0025 for v in (gyro.x, gyro.y, gyro.z))
        assert all(0.22 < v < 0.38 for v in (mag.x, mag.y, mag.z))
    async with sim("2026-02") as (mcu, c):  # a noiseless sensor: sqrtf(0)
        f = await c.frame()
        assert f.imu.accelerometer_covariance.x == f.imu.gyroscope_covariance.z == f.imu.magnetometer_covariance.y == 0.0


# --- row 12: boot window, flash stall, busy transmitter, one command per packet -----------


def test_row12_default_boot_delay_and_flash_write_time_follow_the_source():
    # bd51d53 imu.c HAL_Delay calls: 100 + 10 (390, 395), _init_mag 100 + 10 +
    # 10 + 10 + 10 + 100 + 50 + 100 (282-310), _cablicate 500 x 10 (262): 5500 ms
    # in 510 calls, each one tick longer (stm32f4xx_hal.c:396-399).
    assert BOOT_DELAY["2026-02"] == pytest.approx((100 + 10 + 390 + 500 * 10 + 510) / 1000)
    assert BOOT_DELAY["2025-11"] == 0.0  # ee6cd89 main.c:242-253: TIM9 starts right after the I2C setup
    assert VirtualMcu(revision="2026-02").boot_delay == BOOT_DELAY["2026-02"]
    assert VirtualMcu().boot_delay == 0.0
    # R: FLASH_Erase_Sector(6) (128 KB, 1 s typical) plus byte programming of
    # sizeof(_pid_save) = 1 + 12 * 12 + 12 + 16 = 173 (ee6cd89 motor.c:53-60)
    # or sizeof(flash_data) = 173 + 60 = 233 (bd51d53 flash.h:16-26) at 16 us.
    assert FLASH_WRITE_TIME["2025-11"] == pytest.approx(1.0 + 173 * 16e-6)
    assert FLASH_WRITE_TIME["2026-02"] == pytest.approx(1.0 + 233 * 16e-6)


async def test_row12_boot_window_sends_no_telemetry_and_resets_motion(tmp_path):
    # bd51d53 main.c:166 starts USB, 171 IMU_Init (the calibration), 173
    # MOTOR_Init loads the flash, 176 starts TIM9, 178-179 reset the transform
    # and the targets. The USB interrupt answers meanwhile.
    flash = tmp_path / "flash.json"
    async with sim("2026-02", flash=flash) as (mcu, c):
        await cmd(mcu, c, "set_pid", {"motor": 0, "level": 0, "p": 4.0, "i": 0.0, "d": 0.0})
        await cmd(mcu, c, "save_pid")
    t0 = time.monotonic()
    async with sim("2026-02", flash=flash, boot_delay=1.0) as (mcu, c):
        assert mcu.booting
        c.write(encode_command("get_pid"))
        pid = await c.frame(McuPid)
        assert pid.p[0][0] == 1.0  # MOTOR_Init has not loaded the flash yet
        await cmd(mcu, c, "motor", {"motor": 0, "velocity": 3.0})
        c.write(encode_command("get_serial_number"))
        await c.frame(McuSerialNumber)
        assert c.decoder.revision is None  # no McuData yet
        f = await c.frame(timeout=3)
        assert time.monotonic() - t0 >= 1.0
        assert f.motors_target_velocity == [0.0] * 4  # MOTOR_Set_Ik(0, 0, 0) after the boot
        c.write(encode_command("get_pid"))
        assert (await c.frame(McuPid)).p[0][0] == 4.0


@BOTH
async def test_row12_save_pid_stalls_the_firmware(revision, tmp_path):
    # usbd_cdc_if.c (ee6cd89 320-322, bd51d53 330-332): R erases and programs
    # the flash inside CDC_Receive_FS, the USB interrupt (priority 0, usbd_conf.c:94);
    # TIM9 has the same priority (stm32f4xx_hal_msp.c) and SysTick the lowest
    # (stm32f4xx_hal_conf.h:151): no tick, no frame, no command meanwhile,
    # and HAL_GetTick() stands still, so the next response_time covers only
    # the time before the R and the odometry misses the motion of the stall.
    stall = 0.5
    async with sim(revision, flash=tmp_path / "flash.json", flash_write_time=stall) as (mcu, c):
        await cmd(mcu, c, "inverse_kinematics", {"x": 0.2, "y": 0.0, "rotation": 0.0})
        await c.frame(pred=lambda f: f.forward_kinematic.x > 0.19, timeout=10)
        made: list[tuple[float, McuData]] = []
        mcu.on_frame.append(lambda f: made.append((time.monotonic(), f)))
        c.write(encode_command("save_pid"))
        await mcu.wait_for_command(lambda x: x.code == b"R", timeout=2)
        c.write(encode_command("software_emergency_stop", {"enabled": False}))
        await mcu.wait_for_command(lambda x: x.code == b"E", timeout=3)
        assert mcu.stalls == 1 and mcu.flash_writes == 1
        (t_r, _), (t_e, _) = mcu.commands[-2:]
        assert t_e - t_r >= stall  # the E waited: the USB interrupt was busy
        await until(lambda: any(t >= t_r + stall for t, _ in made))
        # no tick during the stall (one that was already due when the R came
        # may run as it starts, when the simulator's loop was late)
        assert len([t for t, _ in made if t_r <= t < t_r + stall]) <= 1
        first = next(f for t, f in made if t >= t_r + stall)
        await c.frame(pred=lambda f: f == first)  # the host gets that frame...
        data = [f for _, f in c.arrivals if isinstance(f, McuData)]
        before = data[data.index(first) - 1]  # ...right after the last one before the R
        assert first.response_time <= 20  # the HAL tick stood still: not ~500
        # 0.2 m/s for 0.5 s is 0.1 m; the odometry saw ~dt of it (the encoder
        # jump reads as an anomaly: the last velocity is kept)
        assert 0 <= first.transform.x - before.transform.x < 0.01
        assert first.forward_kinematic.x == pytest.approx(before.forward_kinematic.x, abs=1e-6)


@BOTH
async def test_row12_frames_and_replies_are_dropped_while_the_transmitter_is_busy(revision):
    # usbd_cdc_if.c CDC_Transmit_FS (ee6cd89 370-372, bd51d53 403-405):
    # TxState != 0 -> return USBD_BUSY, the data is not sent.
    async with sim(revision, usb_busy_drop=True, usb_packet_time=1.0) as (mcu, c):
        await c.frame()  # 116 or 188 bytes: 2 or 3 packets, busy 2 or 3 s
        c.write(encode_command("get_pid"))
        await mcu.wait_for_command(timeout=2)
        assert mcu.replies_dropped == 1
        # 20 ticks later, neither the reply nor their frames came.
        await until(lambda: mcu.usb_busy_drops >= 20 and mcu.frames_dropped >= 20, 10)
        assert c.queue.empty()


@BOTH
async def test_row12_one_command_per_usb_packet(revision):
    # usbd_cdc_if.c CDC_Receive_FS (ee6cd89 268-270, bd51d53 271-273): a
    # packet is looked at from Buf[0] only, one switch case, then the next
    # packet; memcpy(&cmd, Buf, sizeof cmd) (e.g. bd51d53 294) reads stale
    # buffer bytes past a short packet.
    async with sim(revision, usb_packets=True) as (mcu, c):
        stop = encode_command("software_emergency_stop", {"enabled": True})
        go = encode_command("motor", {"motor": 1, "velocity": 3.0})
        await send(mcu, c, stop + go)  # one write: one packet
        await send(mcu, c, encode_command("software_emergency_stop", {"enabled": False}))
        c.write(b"\x00" + go)  # a packet that does not start with the header
        await until(lambda: mcu.usb_packets_ignored == 1)
        await send(mcu, c, b"\x00" * 64 + go)  # the second packet starts at byte 64
        assert mcu.usb_packets_ignored == 2
        assert [x for _, x in mcu.commands] == [SoftwareEmergencyStop(True), SoftwareEmergencyStop(False), Motor(1, 3.0)]
        await send(mcu, c, go)
        cmd_ = await send(mcu, c, go[:4])  # "M", motor 1, no velocity: the stale 3.0
        assert cmd_ == Motor(1, 3.0)
        cmd_ = await send(mcu, c, b"\xaa\x55M\x02")
        assert cmd_ == Motor(2, 3.0)
        f = await c.frame(pred=lambda f: f.motors_target_velocity[2] == 3.0)
        assert f.motors_target_velocity[1] == 3.0


@BOTH
async def test_row12_commands_written_during_a_flash_write_all_run_after_it(revision, tmp_path):
    # The R holds CDC_Receive_FS (usbd_cdc_if.c, ee6cd89 320-322, bd51d53
    # 330-332), which re-arms the OUT endpoint (USBD_CDC_ReceivePacket) only
    # when it returns: meanwhile the device NAKs and the host retries each
    # write, a transfer of its own. After the stall each one lands as its own
    # packet, and all of them run, in order; none is lost to the one before.
    stall = 0.4
    async with sim(revision, usb_packets=True, flash=tmp_path / "flash.json", flash_write_time=stall) as (mcu, c):
        c.write(encode_command("save_pid"))
        await mcu.wait_for_command(lambda x: x.code == b"R", timeout=2)
        for v in (1.0, 2.0, 3.0):  # each written and drained on its own, 50 ms apart
            c.write(encode_command("motor", {"motor": 1, "velocity": v}))
            termios.tcdrain(c.fd)
            await asyncio.sleep(0.05)
        assert [x for _, x in mcu.commands] == [SavePid()]  # the firmware is still writing the flash
        await until(lambda: len(mcu.commands) >= 4, timeout=stall + 3)
        await asyncio.sleep(0.05)
        assert [x for _, x in mcu.commands] == [SavePid(), Motor(1, 1.0), Motor(1, 2.0), Motor(1, 3.0)]
        t_r = mcu.commands[0][0]
        assert all(t - t_r >= stall for t, _ in mcu.commands[1:])  # none ran during the stall
        assert mcu.usb_packets_ignored == 0
        f = await c.frame(pred=lambda f: f.motors_target_velocity[1] == 3.0, timeout=3)
        assert f.motors_target_velocity[1] == 3.0


async def test_row12_a_save_pid_written_during_a_flash_write_holds_what_follows_it():
    # The transfers held during one R run in order until the next R, which
    # holds the firmware again: what follows it waits for that write too.
    stall = 0.3
    async with sim(usb_packets=True, flash_write_time=stall) as (mcu, c):
        c.write(encode_command("save_pid"))
        await mcu.wait_for_command(lambda x: x.code == b"R", timeout=2)
        for data in (encode_command("motor", {"motor": 1, "velocity": 1.0}), encode_command("save_pid"),
                     encode_command("motor", {"motor": 1, "velocity": 2.0})):
            c.write(data)
            termios.tcdrain(c.fd)
            await asyncio.sleep(0.03)
        await until(lambda: len(mcu.commands) >= 4, timeout=2 * stall + 3)
        assert [x for _, x in mcu.commands] == [SavePid(), Motor(1, 1.0), SavePid(), Motor(1, 2.0)]
        (t_r1, _), (t_m1, _), (t_r2, _), (t_m2, _) = mcu.commands
        assert t_m1 - t_r1 >= stall and t_m2 - t_r2 >= stall and mcu.stalls == 2


# --- row 13: 2026-02 reading a flash written by 2025-11 ------------------------------------


async def test_row13_nov_2025_flash_gives_nan_magnetometer_fields(tmp_path):
    # ee6cd89 motor.c:406-432 erases sector 6 and programs 173 bytes (53-60);
    # bd51d53 flash.c:17-30 reads 233 (flash.h:16-26): "modified" is 0xAA in
    # both (MCU_HEADER1, FLASH_DATA_MODIFIED), so imu.c:374-386 takes the
    # magnetometer calibration from erased bytes, 0xFFFFFFFF: NaN.
    flash = tmp_path / "flash.json"
    async with sim("2025-11", flash=flash) as (mcu, c):
        await cmd(mcu, c, "set_pid", {"motor": 2, "level": 1, "p": 2.5, "i": 0.0, "d": 0.0})
        await cmd(mcu, c, "save_pid")
    async with sim("2026-02", flash=flash) as (mcu, c):
        c.write(encode_command("get_mag_calibration"))
        g = await c.frame(McuMagCalibrationData)
        assert all(math.isnan(v) for v in g.hard_iron_max + g.hard_iron_min + g.soft_iron_matrix)
        f = await c.frame(pred=lambda f: f.response_time > 0 and f.imu.accelerometer.z != 0.0)
        assert all(math.isnan(v) for v in (f.imu.magnetometer.x, f.imu.magnetometer.y, f.imu.magnetometer.z))
        c.write(encode_command("get_pid"))
        assert (await c.frame(McuPid)).p[1][2] == 2.5  # the PID part reads fine
        # and a 2026-02 save keeps them NaN until set_mag_calibration
        await cmd(mcu, c, "save_pid")
    async with sim("2025-11", flash=flash) as (mcu, c):  # the other way round is fine
        c.write(encode_command("get_pid"))
        assert (await c.frame(McuPid)).p[1][2] == 2.5
    # A blank flash gives the identity matrix (imu.c:30).
    async with sim("2026-02", flash=tmp_path / "blank.json") as (mcu, c):
        c.write(encode_command("get_mag_calibration"))
        g = await c.frame(McuMagCalibrationData)
        assert g.soft_iron_matrix == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]
