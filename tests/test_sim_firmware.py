"""The pure firmware model of the simulator: kinematics, ramp, stops, replies, flash."""

from __future__ import annotations

import json
import math
import struct

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mcu_bridge.protocol import (
    CommandDecoder,
    FrameDecoder,
    GetMagCalibration,
    GetPid,
    GetSerialNumber,
    InverseKinematics,
    McuData,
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
    encode_frame,
)
from mcu_bridge.sim import FirmwareModel, FlashError, load_flash, save_flash
from mcu_bridge.sim.firmware import DEFAULT_SERIAL, K, f32
from mcu_bridge.sim.firmware import WHEEL_RADIUS as R

DT = 0.01
DEFAULT_MAX = [12.8520, 12.0586, 11.7413, 10.4720]


def model(**kw) -> FirmwareModel:
    kw.setdefault("noise", False)
    return FirmwareModel(**kw)


def run(m: FirmwareModel, ticks: int, dt: float = DT) -> McuData:
    frame = None
    for _ in range(ticks):
        frame = m.tick(dt)
    return frame


def close(a, b, rel=1e-6, abs_=1e-6):
    return all(math.isclose(x, y, rel_tol=rel, abs_tol=abs_) for x, y in zip(a, b, strict=True))


# --- kinematics -----------------------------------------------------------


@pytest.mark.parametrize(
    "x, y, w",
    [(0.3, 0.0, 0.0), (0.0, 0.2, 0.0), (0.0, 0.0, 1.0), (0.12, -0.07, 0.4), (-0.2, 0.1, -0.3)],
)
def test_inverse_kinematics_matches_the_formulas(x, y, w):
    m = model()
    assert m.handle(InverseKinematics(x, y, w)) is None
    x, y, w = f32(x), f32(y), f32(w)
    expected = [(x - y - K * w) / R, (x + y + K * w) / R, (x + y - K * w) / R, (x - y + K * w) / R]
    assert close(m.motors_target_velocity, expected)
    frame = m.tick(DT)
    assert close(frame.motors_target_velocity, expected)


def test_targets_are_not_clamped_by_the_model():
    # motor.c (ee6cd89 358-377, bd51d53 292-311): MOTOR_Set_Ik and
    # MOTOR_Set_Single_Motor store the target as computed; no clamp anywhere.
    m = model()
    m.handle(InverseKinematics(10.0, 0.0, 0.0))
    assert m.motors_target_velocity == [f32(f32(1 / f32(0.0375)) * 10.0)] * 4
    m.handle(Motor(2, 100.0))
    assert m.motors_target_velocity[2] == 100.0


def test_forward_kinematics_and_odometry_follow_the_formulas():
    m = model()
    m.handle(InverseKinematics(0.25, 0.1, 0.6))
    prev = m.tick(DT)
    for _ in range(150):
        f = m.tick(DT)
        a0, a1, a2, a3 = f.motors_actual_velocity
        vx = (a0 + a1 + a2 + a3) * R / 4
        vy = (-a0 + a1 + a2 - a3) * R / 4
        vw = (-a0 + a1 - a2 + a3) * R / (4 * K)
        assert close([f.forward_kinematic.x, f.forward_kinematic.y, f.forward_kinematic.rotation], [vx, vy, vw])
        t = prev.transform
        expected = [
            t.x + (vx * math.cos(t.rotation) - vy * math.sin(t.rotation)) * DT,
            t.y + (vx * math.sin(t.rotation) + vy * math.cos(t.rotation)) * DT,
            t.rotation + vw * DT,
        ]
        assert close([f.transform.x, f.transform.y, f.transform.rotation], expected, rel=1e-6, abs_=1e-6)
        prev = f
    # After 1.5 s at 0.6 rad/s (minus the motor lag) the robot has turned ~0.84 rad.
    assert 0.75 < prev.transform.rotation < 0.9


def test_reset_transform_zeroes_the_odometry_only():
    m = model()
    m.handle(InverseKinematics(0.2, 0.0, 0.3))
    f = run(m, 50)
    assert f.transform.x > 0.05
    m.handle(ResetTransform())
    assert m.transform == [0.0, 0.0, 0.0]
    f = m.tick(DT)
    assert 0 < f.transform.x < 0.01  # one tick of motion since the reset
    assert f.motors_target_velocity != [0.0] * 4


def test_actual_velocity_follows_a_first_order_lag_in_encoder_counts():
    # The plant (a reading, module notes) lags with tau 0.1 s from the drive
    # the PWM got at the previous tick; the firmware turns counts into rad/s
    # (motor.c bd51d53:403: delta / (3960 * dt) * 2 pi), so a reading is a
    # whole number of 2 pi / 39.6 = 0.15867 rad/s steps at 100 Hz.
    step = 2 * math.pi / (3960 * 0.01)
    m = model()
    m.handle(Motor(0, 5.0))
    assert m.tick(DT).motors_actual_velocity[0] == 0.0  # the PWM was still 0
    f = run(m, 10)
    assert f.motors_actual_velocity[0] == pytest.approx(5.0 * (1 - math.exp(-1)), abs=step)
    assert (f.motors_actual_velocity[0] / step) == pytest.approx(round(f.motors_actual_velocity[0] / step), abs=1e-4)
    f = run(m, 90)
    assert f.motors_actual_velocity[0] == pytest.approx(5.0, abs=step)
    assert f.motors_actual_velocity[1:] == [0.0, 0.0, 0.0]


def test_noise_is_small_and_deterministic_per_seed():
    a = FirmwareModel(seed=7)
    b = FirmwareModel(seed=7)
    c = FirmwareModel(seed=8)
    for m in (a, b, c):
        m.handle(Motor(1, 4.0))
    fa, fb, fc = run(a, 200), run(b, 200), run(c, 200)
    assert fa == fb
    assert fa != fc
    assert fa.motors_actual_velocity[1] == pytest.approx(4.0, abs=0.06)
    assert fa.motors_actual_velocity[1] != 4.0


# --- the ramp (motor.c _handle_user_velocity and the "speed down" step) -------


def test_acceleration_is_immediate_and_desired_is_a_magnitude():
    # ee6cd89 motor.c:203-206, bd51d53 motor.c:154-157
    m = model()
    m.handle(Motor(0, 2.0))
    assert m.tick(DT).motors_desired_velocity[0] == 2.0
    m.handle(Motor(0, 6.0))
    assert m.tick(DT).motors_desired_velocity[0] == 6.0
    m.handle(Motor(3, -4.0))
    f = m.tick(DT)
    assert f.motors_desired_velocity[3] == 4.0 and f.motors_target_velocity[3] == -4.0


def test_deceleration_ramps_0_1_per_tick_from_the_actual_speed():
    # bd51d53 motor.c:159-168 then 455-460: |actual| - 0.1 at the command,
    # another 0.1 in the tick, then 0.1 per tick down to |target|.
    m = model()
    m.handle(Motor(0, 5.0))
    before = run(m, 60)
    m.handle(Motor(0, 1.0))
    a = abs(before.motors_actual_velocity[0])
    seen = []
    for _ in range(60):
        seen.append(m.tick(DT).motors_desired_velocity[0])
        if seen[-1] == 1.0:
            break
    assert seen[0] == f32(f32(a - f32(0.1)) - f32(0.1))
    assert seen[-1] == 1.0
    assert all(s == pytest.approx(0.1, abs=1e-5) for s in (x - y for x, y in zip(seen, seen[1:-1])))


def test_reversal_takes_the_new_magnitude_at_once():
    # bd51d53 motor.c:137 flips the pin, 154-157: |target| >= |actual| -> at once
    m = model()
    m.handle(Motor(1, 1.0))
    run(m, 20)
    m.handle(Motor(1, -3.0))
    f = m.tick(DT)
    assert f.motors_desired_velocity[1] == 3.0 and f.motors_target_velocity[1] == -3.0
    f = run(m, 60)
    assert f.motors_actual_velocity[1] < -2.5  # the wheel turns the other way


def test_exact_zero_stops_at_once():
    m = model()
    m.handle(InverseKinematics(0.3, 0.0, 0.0))
    f = run(m, 30)
    assert all(v > 7 for v in f.motors_desired_velocity)
    m.handle(InverseKinematics(0.0, 0.0, 0.0))
    assert m.motors_actual_velocity == [0.0] * 4 and m.motors_ccr == [0] * 4  # motor.c:140-151, at once
    f = run(m, 100)
    assert f.motors_desired_velocity == [0.0] * 4
    assert f.motors_ccr == [0] * 4
    assert f.motors_actual_velocity == [0.0] * 4


# --- PWM and batteries --------------------------------------------------------


def test_ccr_is_the_pid_without_feed_forward_and_stays_in_range():
    # bd51d53 motor.c:414-426: CCR = round(Kp * (|desired| - |actual|) / max * 9599)
    m = model()
    assert m.tick(DT).motors_ccr == [0] * 4
    m.handle(Motor(0, 6.0))
    f = m.tick(DT)
    assert f.motors_ccr[0] == round(f32(f32(6.0 / f32(12.852)) * 9599))  # actual still 0
    f = run(m, 100)
    # ...and abs() of it (motor.c:427): a wheel above its desired speed is
    # driven harder, never braked.
    assert f.motors_ccr[0] == abs(round(f32(f32(f32(6.0 - f.motors_actual_velocity[0]) / f32(12.852)) * 9599)))
    m.handle(SetPid(0, 2, 5000.0, 0.0, 0.0))
    assert m.tick(DT).motors_ccr[0] == 9599


def test_battery_current_rises_with_wheel_effort():
    m = FirmwareModel(seed=1)
    idle = run(m, 20)
    m.handle(InverseKinematics(0.3, 0.0, 0.0))
    m.tick(DT)  # the first tick: the whole error drives the PWM...
    moving = m.tick(DT)  # ...and the I2C monitor (ee6cd89 main.c:126-190) shows it on the next
    assert idle.battery2.current < 0.3
    assert moving.battery2.current > idle.battery2.current + 2.0
    assert 15.0 < moving.battery2.voltage < idle.battery2.voltage < 15.7
    assert 12.0 < moving.battery1.voltage < 12.5
    assert 0.3 < moving.battery1.current < 0.6


# --- emergency stops ----------------------------------------------------------


def _moving_model(**kw) -> FirmwareModel:
    m = model(**kw)
    m.handle(InverseKinematics(0.2, 0.0, 0.0))
    run(m, 50)
    return m


def _check_stop_and_release(m: FirmwareModel, flag: str, release) -> None:
    # An e-stop only lowers STBY (ee6cd89 motor.c:439-443, bd51d53 estop.c:34-42):
    # the PID runs on, CCR follows the growing error, the wheels coast.
    target = list(m.motors_target_velocity)
    f = run(m, 2)
    assert getattr(f, flag) is True
    assert f.motors_target_velocity == target
    f = run(m, 100)
    assert f.motors_actual_velocity == [0.0] * 4
    assert f.forward_kinematic.x == 0.0
    assert f.motors_ccr == [round(f32(f32(f32(t) / f32(mx)) * 9599)) for t, mx in zip(target, DEFAULT_MAX)]
    release()
    f = run(m, 2)
    assert getattr(f, flag) is False
    f = run(m, 100)
    step = 2 * math.pi / 39.6
    assert close(f.motors_actual_velocity, target, rel=0, abs_=step)


def test_software_emergency_stop_keeps_the_pid_running():
    m = _moving_model()
    m.handle(SoftwareEmergencyStop(True))
    _check_stop_and_release(m, "software_emergency_stop_enabled", lambda: m.handle(SoftwareEmergencyStop(False)))


def test_hardware_emergency_stop_button_on_2026_02_only():
    m = _moving_model(revision="2026-02")
    m.hardware_estop = True
    _check_stop_and_release(m, "hardware_emergency_stop_enabled", lambda: setattr(m, "hardware_estop", False))
    old = _moving_model(revision="2025-11")
    old.hardware_estop = True  # ee6cd89 has no e-stop input
    f = run(old, 5)
    assert not f.hardware_emergency_stop_enabled and f.motors_actual_velocity[0] > 5


@pytest.mark.parametrize("revision", ["2025-11", "2026-02"])
def test_battery_low_below_12_volts(revision):
    # ee6cd89 main.c:144-151, bd51d53 power.c:20-27
    m = _moving_model(revision=revision)
    m.battery2_voltage = 12.2
    assert run(m, 2).battery_low_emergency_stop_enabled is False
    m.battery2_voltage = 11.9
    _check_stop_and_release(m, "battery_low_emergency_stop_enabled", lambda: setattr(m, "battery2_voltage", 14.0))


def test_battery_low_at_start():
    m = model(battery2_voltage=11.0)
    m.handle(Motor(0, 3.0))
    f = run(m, 20)
    assert f.battery_low_emergency_stop_enabled
    assert f.battery2.voltage == pytest.approx(11.0, abs=0.01)
    assert f.motors_actual_velocity[0] == 0.0
    assert f.motors_target_velocity[0] == 3.0


# --- replies and settings ---------------------------------------------------


def test_get_pid_returns_the_documented_defaults():
    reply = model().handle(GetPid())
    assert isinstance(reply, McuPid)
    assert reply.pid_speed == [2.0, 5.0, 10.0]
    assert reply.p == [[1.0] * 4] * 3
    assert reply.i == [[0.0] * 4] * 3
    assert reply.d == [[0.0] * 4] * 3
    assert reply.motors_maximum_speed == [f32(v) for v in DEFAULT_MAX]


def test_get_pid_returns_live_values_after_q_l_v():
    m = model()
    m.handle(Motor(0, 3.0))
    m.handle(SetPid(2, 1, 1.5, 0.25, 0.125))
    m.handle(SetPidSpeed([1.0, 4.0, 9.0]))
    m.handle(SetMotorMaximumSpeed([10.0, 11.0, 9.5, 8.0]))
    reply = m.handle(GetPid())
    assert reply.pid_speed == [1.0, 4.0, 9.0]
    assert reply.p[1] == [1.0, 1.0, 1.5, 1.0]
    assert reply.i[1] == [0.0, 0.0, 0.25, 0.0]
    assert reply.d[1] == [0.0, 0.0, 0.125, 0.0]
    assert reply.p[0] == reply.p[2] == [1.0] * 4
    assert reply.motors_maximum_speed == [10.0, 11.0, 9.5, 8.0]


def test_set_maximum_speed_zeroes_the_targets():
    m = model()
    m.handle(InverseKinematics(0.2, 0.1, 0.0))
    run(m, 20)
    m.handle(SetMotorMaximumSpeed([5.0, 5.0, 5.0, 5.0]))
    assert m.motors_target_velocity == [0.0] * 4
    f = m.tick(DT)
    assert f.motors_desired_velocity == [0.0] * 4
    m.handle(Motor(0, 9.0))
    assert m.motors_target_velocity[0] == 9.0  # not clamped


def test_out_of_range_indices_are_ignored():
    m = model()
    before = msgspec.to_builtins(m.handle(GetPid()))
    assert m.handle(Motor(4, 3.0)) is None
    assert m.handle(Motor(255, 3.0)) is None
    assert m.handle(SetPid(4, 0, 9.0, 9.0, 9.0)) is None
    assert m.handle(SetPid(0, 3, 9.0, 9.0, 9.0)) is None
    assert m.handle(SetPid(200, 200, 9.0, 9.0, 9.0)) is None
    assert m.motors_target_velocity == [0.0] * 4
    assert msgspec.to_builtins(m.handle(GetPid())) == before
    m.tick(DT)


def test_serial_number_reply():
    reply = model().handle(GetSerialNumber())
    assert isinstance(reply, McuSerialNumber)
    assert (reply.serial_number1, reply.serial_number2, reply.serial_number3) == DEFAULT_SERIAL
    reply = model(serial=(0xDEADBEEF, 1, 0x00ABCDEF)).handle(GetSerialNumber())
    assert reply.serial_number == "DEADBEEF0000000100ABCDEF"


def test_mag_calibration_only_on_2026_02():
    cal = SetMagCalibration([1.0, 2.0, 3.0], [-1.0, -2.0, -3.0], [1.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0, 0.5])
    old = model(revision="2025-11")
    assert old.handle(cal) is None
    assert old.handle(GetMagCalibration()) is None
    f = old.tick(DT)
    assert f.imu is None and len(encode_frame(f)) == 116

    new = model(revision="2026-02")
    default = new.handle(GetMagCalibration())
    assert default == McuMagCalibrationData([0.0] * 3, [0.0] * 3, [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
    assert new.handle(cal) is None
    reply = new.handle(GetMagCalibration())
    assert reply == McuMagCalibrationData(cal.hard_iron_max, cal.hard_iron_min, cal.soft_iron_matrix)
    f = new.tick(DT)
    assert len(encode_frame(f)) == 188
    assert f.imu.accelerometer.z == 0.0  # imu.c: read after the tick, shown in the next frame
    f = new.tick(DT)
    assert f.imu.accelerometer.z == pytest.approx(9.80665, abs=0.0006)  # one count of the 2 g range
    assert f.imu.magnetometer.y == pytest.approx(0.0, abs=1e-6)
    # -40 uT is -267 counts of 0.15 uT (imu.h TO_M_TESLA), times soft iron 0.5 on z
    assert f.imu.magnetometer.z == f32(f32(-267 * 0.15) * 0.5)


def test_imu_gyroscope_follows_rotation():
    m = model(revision="2026-02")
    m.handle(InverseKinematics(0.0, 0.0, 1.0))
    prev = run(m, 100)
    f = m.tick(DT)
    gyro_count = 500 / 32768 * math.pi / 180  # GYRO_500_DPS
    assert f.imu.gyroscope.z == pytest.approx(prev.forward_kinematic.rotation, abs=gyro_count)
    assert f.imu.gyroscope.z == pytest.approx(1.0, abs=0.03)


def test_response_time_and_sequence_mode():
    m = model()
    assert [m.tick(0.01).response_time, m.tick(0.0104).response_time, m.tick(0.02).response_time] == [10, 10, 20]
    s = model(sequence_mode=True)
    assert [s.tick(0.01).response_time for _ in range(5)] == [0, 1, 2, 3, 4]


def test_unknown_revision_is_refused():
    with pytest.raises(ValueError, match="revision"):
        FirmwareModel(revision="2024-01")


# --- flash ------------------------------------------------------------------


def test_save_writes_flash_and_a_new_model_loads_it(tmp_path):
    path = tmp_path / "flash.json"
    m = model(on_save=lambda s: save_flash(path, s))
    m.handle(SetPid(1, 2, 2.5, 0.5, 0.05))
    m.handle(SetPidSpeed([1.5, 4.5, 8.5]))
    m.handle(SetMotorMaximumSpeed([9.0, 9.5, 10.0, 10.5]))
    assert not path.exists()
    assert m.handle(SavePid()) is None
    assert json.loads(path.read_text())["pid_speed"] == [1.5, 4.5, 8.5]
    assert [p.name for p in tmp_path.iterdir()] == ["flash.json"]  # no temporary left over

    loaded = model(settings=load_flash(path))
    assert loaded.handle(GetPid()) == m.handle(GetPid())
    assert model().handle(GetPid()) != m.handle(GetPid())


def test_changes_without_save_do_not_persist(tmp_path):
    path = tmp_path / "flash.json"
    m = model(on_save=lambda s: save_flash(path, s))
    m.handle(SetPid(0, 0, 7.0, 0.0, 0.0))
    m.handle(SavePid())
    m.handle(SetPid(0, 0, 9.0, 0.0, 0.0))  # not saved
    assert model(settings=load_flash(path)).handle(GetPid()).p[0][0] == 7.0


def test_flash_keeps_non_finite_values_and_mag_calibration(tmp_path):
    path = tmp_path / "flash.json"
    m = model(revision="2026-02", on_save=lambda s: save_flash(path, s))
    m.handle(SetPid(3, 0, math.nan, math.inf, -math.inf))
    m.handle(SetMagCalibration([1.0] * 3, [0.5] * 3, [2.0] * 9))
    m.handle(SavePid())
    loaded = model(revision="2026-02", settings=load_flash(path))
    p = loaded.handle(GetPid())
    assert math.isnan(p.p[0][3]) and p.i[0][3] == math.inf and p.d[0][3] == -math.inf
    assert loaded.handle(GetMagCalibration()).soft_iron_matrix == [2.0] * 9


def test_missing_flash_is_blank_and_corrupt_flash_is_an_error(tmp_path):
    assert load_flash(tmp_path / "absent.json") is None
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(FlashError):
        load_flash(bad)
    bad.write_text(json.dumps({"pid_speed": [1, 2], "p": [], "i": [], "d": [], "motors_maximum_speed": []}))
    with pytest.raises(FlashError, match="pid_speed"):
        load_flash(bad)


# --- robustness -----------------------------------------------------------

_FLOAT_BYTES = st.one_of(
    st.binary(min_size=4, max_size=4),
    st.sampled_from([struct.pack("<f", v) for v in (math.nan, math.inf, -math.inf, 3e38, -0.0, 1e-40)]),
)


@st.composite
def command_bytes(draw):
    code = draw(st.sampled_from(b"EIMLPQRVSTWX"))
    sizes = {"E": 1, "I": 12, "M": 5, "L": 12, "P": 0, "Q": 14, "R": 0, "V": 16, "S": 0, "T": 0, "W": 60, "X": 0}
    n = sizes[chr(code)]
    if chr(code) in "MQ":
        head = bytes([draw(st.integers(0, 255)) for _ in range(1 if code == ord("M") else 2)])
        body = head + b"".join(draw(_FLOAT_BYTES) for _ in range((n - len(head)) // 4))
    elif n % 4 == 0:
        body = b"".join(draw(_FLOAT_BYTES) for _ in range(n // 4))
    else:
        body = draw(st.binary(min_size=n, max_size=n))
    return b"\xaa\x55" + bytes([code]) + body


@settings(max_examples=150, deadline=None)
@given(st.lists(command_bytes(), max_size=12), st.sampled_from(["2025-11", "2026-02"]))
def test_any_wire_command_sequence_never_crashes_the_model(stream, revision):
    m = FirmwareModel(revision=revision, seed=0)
    commands = CommandDecoder().feed(b"".join(stream))
    assert len(commands) == len(stream)
    decoder = FrameDecoder()
    for cmd in commands:
        reply = m.handle(cmd)
        frame = m.tick(DT)
        wire = encode_frame(frame) + (encode_frame(reply) if reply is not None else b"")
        assert len(decoder.feed(wire)) == (2 if reply is not None else 1)
        assert all(0 <= c <= 9599 for c in frame.motors_ccr)
        assert all(math.isfinite(v) for v in frame.motors_actual_velocity)
        assert all(math.isfinite(v) for v in (frame.transform.x, frame.transform.y, frame.transform.rotation))


@pytest.mark.parametrize("revision", ["2025-11", "2026-02"])
def test_a_save_in_the_millisecond_after_a_tick_poisons_a_still_robots_odometry(revision):
    # After a flash-write stall that began before the HAL tick moved on,
    # pid_elapsed is 0 (motor.c ee6cd89 506-507, bd51d53 394-395): a still
    # wheel reads 0 / (3960 * 0) = NaN, which the anomaly test (> max, < -max)
    # lets through, and the transform integrates NaN until reset_transform.
    m = model(revision=revision)
    run(m, 5)
    f = m.tick(1.0, elapsed_ms=0)
    assert all(math.isnan(v) for v in f.motors_actual_velocity)
    assert f.response_time == 0 and f.motors_ccr == [0] * 4
    f = run(m, 5)
    assert math.isnan(f.transform.x) and f.motors_actual_velocity == [0.0] * 4
    m.handle(ResetTransform())
    assert m.tick(DT).transform.x == 0.0
    # Moving wheels read +-inf there, which the anomaly test replaces; one
    # still wheel is enough for the NaN.
    m = model(revision=revision)
    m.handle(InverseKinematics(0.2, 0.0, 0.0))
    run(m, 50)
    f = m.tick(1.0, elapsed_ms=0)
    assert math.isfinite(f.motors_actual_velocity[0]) and math.isfinite(f.transform.x)


def test_battery_low_on_2026_02_trips_at_adc_count_1909_and_releases_at_1910():
    # bd51d53 power.c:17 voltage = count * VOLTAGE_PER_VALUE (power.h:5),
    # 20-27: below POWER_MINIMUM_VOLTAGE 12.0 (configuation.h:24) trips.
    lsb = f32(0.00628571428)
    assert f32(1909 * lsb) < 12.0 <= f32(1910 * lsb)
    m = model(revision="2026-02")
    sag = 0.04 * 0.08  # the simulator's idle driver current through its 0.04 ohm
    for count, low in ((1910, False), (1909, True), (1910, False)):
        m.battery2_voltage = count * 0.00628571428 + sag
        run(m, 1)
        f = m.tick(DT)  # the ADC samples after each tick: the next frame shows it
        assert f.battery2.voltage == f32(count * lsb)
        assert f.battery_low_emergency_stop_enabled is low


def test_slow_down_from_10_to_2_shows_9_796_first_as_in_issue_13():
    # The issue's figure: at 10 rad/s the encoder reads 9.996 (63 counts of
    # 2 pi / 39.6), the command makes desired 9.896 (motor.c bd51d53:162) and
    # the tick takes 0.1 more (455-460).
    m = model()
    m.handle(Motor(0, 10.0))
    f = run(m, 200)
    assert f.motors_actual_velocity[0] == f32(f32(63 / f32(3960 * f32(0.01))) * (2 * math.pi))
    m.handle(Motor(0, 2.0))
    f = m.tick(DT)
    assert f.motors_desired_velocity[0] == pytest.approx(9.796, abs=5e-4)
    assert sum(1 for _ in iter(lambda: m.tick(DT).motors_desired_velocity[0] > 2.0, False)) == 77  # 78 ticks in all
