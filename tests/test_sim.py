"""The virtual MCU through its pty: bytes in (encoded with the codec), frames out."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import statistics
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest
import serial
import serial_asyncio

from mcu_bridge.protocol import (
    FrameDecoder,
    GetSerialNumber,
    InverseKinematics,
    McuData,
    McuMagCalibrationData,
    McuPid,
    McuSerialNumber,
    Motor,
    SavePid,
    SetPid,
    encode_command,
)
from mcu_bridge.sim import VirtualMcu
from mcu_bridge.sim.firmware import WHEEL_RADIUS as R
from mcu_bridge.sim.firmware import K, f32

REPO = Path(__file__).resolve().parents[1]


class Client:
    """The host side: the pty slave opened non-blocking, read on the loop."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = FrameDecoder()
        self.queue: asyncio.Queue = asyncio.Queue()
        self.chunks: list[bytes] = []
        #: (time.monotonic() when read, frame) for every frame, oldest first.
        self.arrivals: list[tuple[float, object]] = []
        self.error: BaseException | None = None  # set when a read fails (or EOF)
        self.closed = asyncio.Event()
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        except OSError as exc:
            self._gone(exc)
            return
        if not data:
            self._gone(EOFError("end of file"))
            return
        self.chunks.append(data)
        now = time.monotonic()
        for frame in self.decoder.feed(data):
            self.arrivals.append((now, frame))
            self.queue.put_nowait(frame)

    def _gone(self, exc: BaseException) -> None:
        self.error = exc
        self._loop.remove_reader(self.fd)
        self.closed.set()

    def write(self, data: bytes) -> None:
        assert os.write(self.fd, data) == len(data)

    def drain(self) -> None:
        while not self.queue.empty():
            self.queue.get_nowait()

    async def frame(self, cls=McuData, pred=None, timeout: float = 2.0):
        """The next frame of type cls (matching pred) in the stream."""
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no {cls.__name__} frame within {timeout} s")
            f = await asyncio.wait_for(self.queue.get(), remaining)
            if isinstance(f, cls) and (pred is None or pred(f)):
                return f

    async def take(self, n: int, timeout: float = 10.0) -> list:
        """The next n frames, whatever the pace of a loaded machine."""
        return [await asyncio.wait_for(self.queue.get(), timeout) for _ in range(n)]

    async def through(self, cls, timeout: float = 5.0) -> list:
        """The frames up to and including the next one of type cls: a reply
        asked for now marks the end of everything written before it."""
        out = []
        while not (out and isinstance(out[-1], cls)):
            out.append(await asyncio.wait_for(self.queue.get(), timeout))
        return out

    async def collect(self, duration: float) -> list:
        frames = []
        deadline = time.monotonic() + duration
        while (remaining := deadline - time.monotonic()) > 0:
            try:
                frames.append(await asyncio.wait_for(self.queue.get(), remaining))
            except TimeoutError:
                break
        return frames

    def close(self) -> None:
        if not self.closed.is_set():
            self._loop.remove_reader(self.fd)
        os.close(self.fd)


@pytest.fixture
async def mcu():
    async with VirtualMcu(seed=1, sequence_mode=True) as m:
        yield m


@pytest.fixture
async def client(mcu):
    c = Client(mcu.path)
    yield c
    c.close()


async def send(mcu: VirtualMcu, client: Client, data: bytes, timeout: float = 2.0):
    """Write one command and wait until the simulator has applied it."""
    waiter = asyncio.ensure_future(mcu.wait_for_command(timeout=timeout))
    await asyncio.sleep(0)
    client.write(data)
    return await waiter


def seqs(frames) -> list[int]:
    return [f.response_time for f in frames if isinstance(f, McuData)]


# --- telemetry ---------------------------------------------------------------


async def test_telemetry_is_the_116_byte_layout_by_default(mcu, client):
    frames = [await client.frame() for _ in range(5)]
    assert client.decoder.revision == "2025-11"
    assert all(f.imu is None for f in frames)
    s = seqs(frames)
    assert s == list(range(s[0], s[0] + 5))
    assert client.decoder.bytes_discarded == 0
    assert os.path.realpath(mcu.path).startswith("/dev/pts/")


async def test_revision_2026_02_sends_188_bytes_with_imu():
    async with VirtualMcu(revision="2026-02", seed=2, boot_delay=0) as mcu:
        c = Client(mcu.path)
        try:
            f = await c.frame(pred=lambda f: f.imu.accelerometer.z != 0.0)  # the first frame precedes the first read
            assert c.decoder.revision == "2026-02"
            assert f.imu is not None and f.imu.accelerometer.z == pytest.approx(9.81, abs=0.1)
            assert f.response_time == 10
            # 2026-02 answers X with a G frame.
            c.write(encode_command("set_mag_calibration", {
                "hard_iron_max": [3, 2, 1], "hard_iron_min": [-1, -2, -3], "soft_iron_matrix": [1, 0, 0, 0, 1, 0, 0, 0, 1],
            }))
            await mcu.wait_for_command(lambda cmd: cmd.code == b"W", timeout=2)
            c.write(encode_command("get_mag_calibration"))
            g = await c.frame(McuMagCalibrationData)
            assert g.hard_iron_max == [3.0, 2.0, 1.0] and g.hard_iron_min == [-1.0, -2.0, -3.0]
        finally:
            c.close()


async def test_2025_11_ignores_w_and_x(mcu, client):
    await send(mcu, client, encode_command("set_mag_calibration", {
        "hard_iron_max": [3, 2, 1], "hard_iron_min": [-1, -2, -3], "soft_iron_matrix": [1, 0, 0, 0, 1, 0, 0, 0, 1],
    }))
    await send(mcu, client, encode_command("get_mag_calibration"))
    frames = [await asyncio.wait_for(client.queue.get(), 2) for _ in range(20)]  # 0.2 s of ticks
    assert all(isinstance(f, McuData) for f in frames)
    assert mcu.replies_dropped == 0


async def test_frame_rate_is_100_hz_without_drift():
    # sequence mode: every frame must arrive exactly once and in order.
    async with VirtualMcu(sequence_mode=True, seed=3) as mcu:
        loop = asyncio.get_running_loop()
        made: list[tuple[float, int]] = []  # (loop time the tick ran, ticks skipped before it)
        mcu.on_frame.append(lambda f: made.append((loop.time(), mcu.ticks_skipped)))
        c = Client(mcu.path)
        try:
            first = await c.frame()
            frames = await c.collect(3.0)
        finally:
            c.close()
    s = [first.response_time, *seqs(frames)]
    assert s == list(range(s[0], s[0] + len(s)))
    # The schedule, fitted over every tick: when the k-th tick ran against k
    # (ticks the loop skipped when it was far behind count, as a loaded
    # machine makes some). Each tick runs late by the loop's delay, never
    # early, and the delay does not add up: the period stays 10 ms.
    ks = [i + skipped for i, (_, skipped) in enumerate(made)]
    period = statistics.linear_regression(ks, [t for t, _ in made]).slope
    assert len(made) > 200 and abs(period - 0.01) <= 0.0005, (period, len(made), mcu.ticks_skipped)


# --- replies -------------------------------------------------------------------


async def test_serial_number_and_pid_replies(mcu, client):
    client.write(encode_command("get_serial_number"))
    sn = await client.frame(McuSerialNumber)
    assert sn.serial_number == "0034002B3432510D30333838"
    client.write(encode_command("get_pid"))
    pid = await client.frame(McuPid)
    assert pid.pid_speed == [2.0, 5.0, 10.0] and pid.p == [[1.0] * 4] * 3
    assert pid.motors_maximum_speed == [f32(v) for v in (12.8520, 12.0586, 11.7413, 10.4720)]
    await send(mcu, client, encode_command("set_pid", {"motor": 3, "level": 0, "p": 2, "i": 0.5, "d": 0.25}))
    await send(mcu, client, encode_command("set_pid_speed", {"pid_speed": [1, 2, 3]}))
    await send(mcu, client, encode_command("set_motor_maximum_speed", {"speed": [8, 8, 8, 8]}))
    client.write(encode_command("get_pid"))
    pid = await client.frame(McuPid)
    assert pid.p[0][3] == 2.0 and pid.i[0][3] == 0.5 and pid.d[0][3] == 0.25
    assert pid.pid_speed == [1.0, 2.0, 3.0] and pid.motors_maximum_speed == [8.0] * 4


async def test_configured_serial_number():
    async with VirtualMcu(serial=(0x12345678, 0x9ABCDEF0, 0x0F0F0F0F)) as mcu:
        c = Client(mcu.path)
        try:
            c.write(encode_command("get_serial_number"))
            sn = await c.frame(McuSerialNumber)
        finally:
            c.close()
    assert sn.serial_number == "123456789ABCDEF00F0F0F0F"


async def test_pyserial_and_pyserial_asyncio_can_use_the_device(mcu):
    def blocking_exchange() -> McuSerialNumber:
        with serial.Serial(mcu.path, timeout=0.1) as port:
            port.write(encode_command("get_serial_number"))
            dec = FrameDecoder()
            deadline = time.monotonic() + 2
            while time.monotonic() < deadline:
                for f in dec.feed(port.read(4096)):
                    if isinstance(f, McuSerialNumber):
                        return f
        raise TimeoutError

    sn = await asyncio.wait_for(asyncio.to_thread(blocking_exchange), 5)
    assert sn.serial_number1 == 0x0034002B

    reader, writer = await serial_asyncio.open_serial_connection(url=mcu.path)
    try:
        writer.write(encode_command("get_pid"))
        await writer.drain()
        dec = FrameDecoder()
        got = []
        while not (any(isinstance(f, McuPid) for f in got) and any(isinstance(f, McuData) for f in got)):
            got += dec.feed(await asyncio.wait_for(reader.read(4096), 2))
    finally:
        writer.close()
    assert [f for f in got if isinstance(f, McuPid)][0].pid_speed == [2.0, 5.0, 10.0]


# --- commands and kinematics -------------------------------------------------------


async def test_inverse_kinematics_through_the_pty(mcu, client):
    cmd = await send(mcu, client, encode_command("inverse_kinematics", {"x": 0.15, "y": -0.05, "rotation": 0.3}))
    assert cmd == InverseKinematics(f32(0.15), f32(-0.05), f32(0.3))
    x, y, w = cmd.x, cmd.y, cmd.rotation
    expected = [(x - y - K * w) / R, (x + y + K * w) / R, (x + y - K * w) / R, (x - y + K * w) / R]
    f = await client.frame(pred=lambda f: f.motors_target_velocity != [0.0] * 4)
    assert f.motors_target_velocity == pytest.approx(expected, rel=1e-6)
    assert f.motors_desired_velocity == f.motors_target_velocity  # acceleration: immediate
    f = await client.frame(pred=lambda f: f.transform.x > 0.08, timeout=3)  # ~0.6 s: the lag has settled
    # Settled: the mean of 20 frames. One frame is off by up to an encoder
    # step (0.1587 rad/s), and by more just after ticks the simulator skipped
    # on a loaded machine (0.188 seen, one run in a batch); the mean is
    # within 0.03 either way, so a gain off by 2 % still fails.
    frames = [f] + [await client.frame() for _ in range(19)]
    mean = [statistics.fmean(g.motors_actual_velocity[m] for g in frames) for m in range(4)]
    assert mean == pytest.approx(expected, abs=0.06), [g.motors_actual_velocity for g in frames]
    assert f.forward_kinematic.x == pytest.approx(0.15, abs=0.01)
    assert f.forward_kinematic.rotation == pytest.approx(0.3, abs=0.02)
    await send(mcu, client, encode_command("reset_transform"))
    f = await client.frame(pred=lambda f: abs(f.transform.x) < 0.005)
    assert abs(f.transform.y) < 0.005


async def test_deceleration_ramp_through_the_pty(mcu, client):
    await send(mcu, client, encode_command("motor", {"motor": 1, "velocity": 4.0}))
    await client.frame(pred=lambda f: f.motors_desired_velocity[1] == 4.0)
    before = await client.frame(pred=lambda f: f.motors_actual_velocity[1] > 3.8)
    client.drain()
    await send(mcu, client, encode_command("motor", {"motor": 1, "velocity": 2.0}))
    # frames still on their way before the command are of the old target
    f = await client.frame(pred=lambda f: f.motors_target_velocity[1] == 2.0)
    ramp = [f.motors_desired_velocity[1]]
    while ramp[-1] != 2.0:
        ramp.append((await client.frame()).motors_desired_velocity[1])
        assert len(ramp) < 30
    # bd51d53/ee6cd89 motor.c: |actual| - 0.1 at the command, - 0.1 in the tick
    assert ramp[0] < 4.0 - 0.15 and ramp[0] > before.motors_actual_velocity[1] - 0.4
    assert all(a - b == pytest.approx(0.1, abs=1e-5) for a, b in zip(ramp, ramp[1:-1]))


async def test_command_split_across_several_writes(mcu, client):
    data = encode_command("inverse_kinematics", {"x": 0.1, "y": 0.0, "rotation": 0.0})
    waiter = asyncio.ensure_future(mcu.wait_for_command(timeout=3))
    await asyncio.sleep(0)
    for i in range(len(data)):
        client.write(data[i : i + 1])
        await asyncio.sleep(0.003)
    cmd = await waiter
    assert cmd == InverseKinematics(f32(0.1), 0.0, 0.0)
    assert len(mcu.reads) >= 5  # it really came in pieces
    assert b"".join(mcu.reads)[-len(data):] == data
    f = await client.frame(pred=lambda f: f.motors_target_velocity[0] != 0)
    assert f.motors_target_velocity == pytest.approx([0.1 / R] * 4, rel=1e-6)


async def test_out_of_range_motor_and_level_are_ignored(mcu, client):
    await send(mcu, client, Motor(motor=4, velocity=3.0)._pack())
    await send(mcu, client, SetPid(motor=0, level=3, p=9.0, i=9.0, d=9.0)._pack())
    await send(mcu, client, SetPid(motor=4, level=0, p=9.0, i=9.0, d=9.0)._pack())
    await send(mcu, client, encode_command("motor", {"motor": 3, "velocity": 1.5}))
    f = await client.frame(pred=lambda f: f.motors_target_velocity[3] == 1.5)
    assert f.motors_target_velocity[:3] == [0.0] * 3
    client.write(encode_command("get_pid"))
    pid = await client.frame(McuPid)
    assert pid.p == [[1.0] * 4] * 3 and pid.i == [[0.0] * 4] * 3
    assert [type(c).__name__ for _, c in mcu.commands] == ["Motor", "SetPid", "SetPid", "Motor", "GetPid"]


async def test_commands_are_recorded_with_hooks(mcu, client):
    seen = []
    mcu.on_command.append(seen.append)
    t0 = time.monotonic()
    await send(mcu, client, encode_command("software_emergency_stop", {"enabled": True}))
    await send(mcu, client, encode_command("get_serial_number"))
    assert [type(c).__name__ for c in seen] == ["SoftwareEmergencyStop", "GetSerialNumber"]
    assert [c for _, c in mcu.commands] == seen
    assert all(t0 <= t <= time.monotonic() for t, _ in mcu.commands)
    with pytest.raises(TimeoutError):
        await mcu.wait_for_command(lambda c: isinstance(c, SavePid), timeout=0.1)


# --- emergency stops --------------------------------------------------------------


async def test_emergency_stops_cut_the_motors_and_keep_the_targets(mcu, client):
    await send(mcu, client, encode_command("motor", {"motor": 0, "velocity": 5.0}))
    await client.frame(pred=lambda f: f.motors_actual_velocity[0] > 4.5)

    await send(mcu, client, encode_command("software_emergency_stop", {"enabled": True}))
    f = await client.frame(pred=lambda f: f.software_emergency_stop_enabled)
    assert f.motors_target_velocity[0] == 5.0
    f = await client.frame(pred=lambda f: f.motors_actual_velocity[0] == 0.0, timeout=3)
    assert f.motors_target_velocity[0] == 5.0 and f.software_emergency_stop_enabled
    assert f.motors_ccr[0] == 3734  # the PID runs on: round(5 / 12.852 * 9599), row 6 of issue 13
    await send(mcu, client, encode_command("software_emergency_stop", {"enabled": False}))
    await client.frame(pred=lambda f: f.motors_actual_velocity[0] > 4.5, timeout=3)

    mcu.set_battery(2, 11.5)
    f = await client.frame(pred=lambda f: f.battery_low_emergency_stop_enabled)
    assert f.battery2.voltage < 12
    f = await client.frame(pred=lambda f: f.motors_actual_velocity[0] == 0.0, timeout=3)
    mcu.set_battery(2, 15.0)
    f = await client.frame(pred=lambda f: not f.battery_low_emergency_stop_enabled)
    assert f.battery2.voltage == pytest.approx(15.0, abs=0.3)
    mcu.set_battery(1, 11.1)
    f = await client.frame(pred=lambda f: f.battery1.voltage < 11.2)
    assert not f.battery_low_emergency_stop_enabled  # only battery2 matters
    with pytest.raises(ValueError):
        mcu.set_battery(3, 12.0)


async def test_battery2_voltage_and_hardware_estop_at_start():
    # 2026-02: the ADC (power.c) runs after the first tick; 2025-11 has no e-stop input.
    async with VirtualMcu(revision="2026-02", battery2_voltage=11.6, hardware_estop=True, boot_delay=0) as mcu:
        c = Client(mcu.path)
        try:
            f = await c.frame(pred=lambda f: f.battery2.voltage != 0.0)
        finally:
            c.close()
    assert f.battery_low_emergency_stop_enabled and f.hardware_emergency_stop_enabled
    assert f.battery2.voltage == pytest.approx(11.6, abs=0.05)


# --- persistence -----------------------------------------------------------------


async def test_save_pid_persists_across_a_restart(tmp_path):
    flash = tmp_path / "flash.json"
    async with VirtualMcu(flash=flash) as mcu:
        c = Client(mcu.path)
        try:
            await send(mcu, c, encode_command("set_pid", {"motor": 1, "level": 2, "p": 3.5, "i": 0.1, "d": 0.01}))
            await send(mcu, c, encode_command("set_pid_speed", {"pid_speed": [1.5, 3, 6]}))
            await send(mcu, c, encode_command("set_motor_maximum_speed", {"speed": [9, 9.5, 10, 10.5]}))
            await send(mcu, c, encode_command("save_pid"))
            assert mcu.flash_writes == 1 and flash.exists()
            await send(mcu, c, encode_command("set_pid", {"motor": 0, "level": 0, "p": 7, "i": 0, "d": 0}))
        finally:
            c.close()
    async with VirtualMcu(flash=flash) as mcu:
        c = Client(mcu.path)
        try:
            c.write(encode_command("get_pid"))
            pid = await c.frame(McuPid)
        finally:
            c.close()
    assert pid.p[2][1] == 3.5 and pid.i[2][1] == f32(0.1) and pid.d[2][1] == f32(0.01)
    assert pid.p[0][0] == 1.0  # set after the save: lost at reset
    assert pid.pid_speed == [1.5, 3.0, 6.0]
    assert pid.motors_maximum_speed == [9.0, 9.5, 10.0, 10.5]


# --- faults --------------------------------------------------------------------


async def test_dropped_replies(mcu, client):
    mcu.faults.drop_reply_ratio = 1.0
    await send(mcu, client, encode_command("get_serial_number"))
    await send(mcu, client, encode_command("get_pid"))
    assert mcu.replies_dropped == 2
    # A reply let through now comes after anything the two could have written.
    mcu.faults.drop_reply_ratio = 0.0
    client.write(encode_command("get_pid"))
    frames = await client.through(McuPid)
    assert all(isinstance(f, McuData) for f in frames[:-1])

    mcu.faults.drop_reply_ratio = 0.5
    for _ in range(20):
        await send(mcu, client, encode_command("get_serial_number"))
    mcu.faults.drop_reply_ratio = 0.0
    client.write(encode_command("get_pid"))
    frames = await client.through(McuPid)
    answered = sum(isinstance(f, McuSerialNumber) for f in frames)
    assert 0 < answered < 20
    assert answered + mcu.replies_dropped - 2 == 20


async def test_garbage_bytes_between_frames(mcu, client):
    mcu.faults.garbage_ratio = 1.0
    mcu.faults.garbage_max = 40
    await client.frame()
    client.drain()
    frames = await client.take(50)
    s = seqs(frames)
    # The decoder skips the garbage and still gets every frame, in order.
    assert len(s) == 50 and s == list(range(s[0], s[0] + len(s)))
    assert client.decoder.bytes_discarded > 40
    assert client.decoder.resyncs >= 40


async def test_split_writes(mcu, client):
    mcu.faults.split_writes = True
    await client.frame()
    client.drain()
    start = len(client.chunks)
    frames = await client.take(50)
    s = seqs(frames)
    assert len(s) == 50 and s == list(range(s[0], s[0] + len(s)))
    chunks = client.chunks[start:]
    assert sum(len(c) % 116 != 0 for c in chunks) > len(s) // 2  # pieces, not whole frames
    assert client.decoder.bytes_discarded == 0


async def test_stalled_stream_keeps_ticking_and_accepting_commands(mcu, client):
    await client.frame()
    mcu.faults.stalled = True
    stalled_at = mcu.model.ticks
    await asyncio.sleep(0.05)
    client.drain()
    await send(mcu, client, encode_command("motor", {"motor": 2, "velocity": 3.0}))
    client.write(encode_command("get_serial_number"))
    await mcu.wait_for_command(lambda c: isinstance(c, GetSerialNumber), timeout=2)
    # The model keeps ticking while stalled; 25 ticks on, still nothing came.
    deadline = time.monotonic() + 5
    while mcu.model.ticks - stalled_at < 25:
        assert time.monotonic() < deadline, "the model stopped ticking"
        await asyncio.sleep(0.01)
    assert client.queue.empty()
    ticks = mcu.model.ticks
    mcu.faults.stalled = False
    f = await client.frame()
    assert f.response_time >= ticks  # the first frame after the stall is a new one
    assert f.motors_target_velocity[2] == 3.0 and f.motors_actual_velocity[2] > 2.5
    assert mcu.replies_dropped == 1


async def test_unplug_and_replug_with_a_link(tmp_path):
    link = tmp_path / "ttyMCU"
    async with VirtualMcu(link=link, seed=4) as mcu:
        assert mcu.path == str(link)
        first = mcu.device_path
        assert os.readlink(link) == first
        c = Client(mcu.path)
        await send(mcu, c, encode_command("motor", {"motor": 0, "velocity": 2.0}))
        await c.frame()
        mcu.unplug()
        assert not mcu.plugged and mcu.device_path is None
        assert not os.path.lexists(link) and not os.path.exists(first)
        await asyncio.wait_for(c.closed.wait(), 2)
        assert isinstance(c.error, (OSError, EOFError))
        with pytest.raises(OSError):
            os.write(c.fd, encode_command("get_pid"))
        c.close()
        with pytest.raises(OSError):
            os.open(link, os.O_RDWR | os.O_NOCTTY)

        await mcu.replug()
        assert mcu.plugged and os.readlink(link) == mcu.device_path
        c = Client(mcu.path)
        try:
            c.write(encode_command("get_serial_number"))
            await c.frame(McuSerialNumber)
            f = await c.frame()
            assert f.motors_target_velocity[0] == 2.0  # state kept across the replug
        finally:
            c.close()
    assert not os.path.lexists(link)


async def test_nobody_reading_drops_frames_and_a_late_reader_gets_fresh_ones():
    async with VirtualMcu(rate_hz=1000, sequence_mode=True, seed=5) as mcu:
        deadline = time.monotonic() + 3
        while mcu.overflows == 0:
            assert time.monotonic() < deadline
            await asyncio.sleep(0.05)
        c = Client(mcu.path)
        try:
            f = await c.frame()
            # At most one pty buffer (~15 kB, ~130 frames) of backlog, not frames from the start.
            assert f.response_time > mcu.model.ticks - 200
        finally:
            c.close()
        assert mcu.frames_dropped > 0


# --- the standalone process -------------------------------------------------------


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "mcu_bridge.sim", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


async def test_standalone_prints_the_path_and_exits_0_on_sigterm(tmp_path):
    link = tmp_path / "mcu"
    proc = _start("--link", str(link), "--revision", "2026-02", "--serial", "00000001000000020000000A",
                  "--flash", str(tmp_path / "flash.json"), "--seed", "1", "--boot-delay", "0")
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 10)
        assert line == f"{link}\n"
        c = Client(line.strip())
        try:
            c.write(encode_command("get_serial_number"))
            sn = await c.frame(McuSerialNumber)
            assert sn.serial_number == "00000001000000020000000A"
            assert (await c.frame()).imu is not None
            assert c.decoder.revision == "2026-02"
        finally:
            c.close()
        proc.send_signal(signal.SIGTERM)
        out, err = await asyncio.wait_for(asyncio.to_thread(proc.communicate), 10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0, err
    assert out == ""  # nothing after the first line
    assert not os.path.lexists(link)


async def test_standalone_sigint_and_pts_path():
    proc = _start("--sequence")
    try:
        line = await asyncio.wait_for(asyncio.to_thread(proc.stdout.readline), 10)
        assert line.startswith("/dev/pts/")
        c = Client(line.strip())
        made = os.stat(line.strip()).st_ctime_ns
        try:
            a, b = await c.frame(), await c.frame()
            assert b.response_time > a.response_time  # a counter (a late reader may miss a flushed backlog)
        finally:
            c.close()
        proc.send_signal(signal.SIGINT)
        await asyncio.wait_for(asyncio.to_thread(proc.wait), 10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    assert proc.returncode == 0
    # Gone, or another process's new pty under the same number (pty numbers
    # are reused at once, and tests run side by side).
    with contextlib.suppress(FileNotFoundError):
        assert os.stat(line.strip()).st_ctime_ns != made, "the simulator's pty outlived it"


@pytest.mark.parametrize(
    "args, word",
    [
        (["--revision", "2024-01"], "--revision"),
        (["--serial", "1234"], "--serial"),
        (["--drop-replies", "1.5"], "--drop-replies"),
        (["--rate", "0"], "--rate"),
        (["--battery2-voltage", "nan"], "--battery2-voltage"),
    ],
)
def test_standalone_bad_options_exit_2(args, word):
    proc = subprocess.run(
        [sys.executable, "-m", "mcu_bridge.sim", *args], cwd=REPO, capture_output=True, text=True, timeout=20
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert "error:" in proc.stderr and word in proc.stderr


def test_standalone_bad_link_exits_2(tmp_path):
    link = tmp_path / "no-such-dir" / "mcu"
    proc = subprocess.run(
        [sys.executable, "-m", "mcu_bridge.sim", "--link", str(link)],
        cwd=REPO, capture_output=True, text=True, timeout=20,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    assert f"cannot create the link {link}" in proc.stderr


def test_standalone_corrupt_flash_exits_2(tmp_path):
    bad = tmp_path / "flash.json"
    bad.write_text("[1, 2")
    proc = subprocess.run(
        [sys.executable, "-m", "mcu_bridge.sim", "--flash", str(bad)],
        cwd=REPO, capture_output=True, text=True, timeout=20,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    errors = [l for l in proc.stderr.splitlines() if "error" in l]
    assert len(errors) == 1 and str(bad) in errors[0]


def test_firmware_fidelity_options_are_in_help_and_docs():
    import argparse

    from mcu_bridge.sim import standalone

    parser = argparse.ArgumentParser()
    standalone.add_arguments(parser)
    text = parser.format_help()
    doc = (REPO / "docs" / "simulator.md").read_text()
    for option in ("--boot-delay", "--flash-write-time", "--usb-packets", "--usb-busy-drop"):
        assert option in text and option in doc, option
    # The page's own `mcu-bridge simulate` lines are ones the command takes.
    import re
    import shlex

    examples = re.findall(r"^mcu-bridge simulate (.*?)(?:\s+#.*)?$", doc, re.M)
    assert examples
    for line in examples:
        parser.parse_args(shlex.split(line))
    args = parser.parse_args([])
    assert args.boot_delay is None and args.flash_write_time is None  # None: the revision's
    with pytest.raises(SystemExit):
        parser.parse_args(["--boot-delay", "-1"])
