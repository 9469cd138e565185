"""The bridge daemon in-process: a real pty with the simulator behind it and
real Zenoh sessions (multicast off, loopback endpoints, unique prefixes)."""

from __future__ import annotations

import asyncio
import json
import math
import time

import msgspec
import pytest
import zenoh
from harness import RunningBridge, query, until, via_bridge, written_so_far

from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.protocol import (
    COMMANDS,
    CommandDecoder,
    GetPid,
    GetSerialNumber,
    InverseKinematics,
    McuData,
    McuImuData,
    McuMagCalibrationData,
    McuPid,
    Motor,
)
from mcu_bridge.sim import VirtualMcu

STOP = InverseKinematics(x=0.0, y=0.0, rotation=0.0)

pytestmark = pytest.mark.timeout(60)

SERIAL = (0x12345678, 0x9ABCDEF0, 0x0BADF00D)


STOP_BYTES = STOP._pack()


def commands_in(chunk: bytes) -> list[bytes]:
    """The commands one read from the pty holds, each as its bytes; a chunk
    that is not whole commands and nothing else holds none."""
    packed = [c._pack() for c in CommandDecoder().feed(chunk)]
    return packed if b"".join(packed) == chunk else []


def commands_of(mcu, cls, since: float = 0.0):
    return [c for t, c in mcu.commands if isinstance(c, cls) and t >= since]


@pytest.fixture
async def mcu():
    async with VirtualMcu(serial=SERIAL, seed=1) as m:
        yield m


@pytest.fixture
async def bridge(mcu):
    async with RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        # The bridge asks for the serial number after connecting; let that
        # settle so tests that count commands at the MCU count only theirs:
        # its answer, then a marker behind any retry that was still on its
        # way (on a loaded machine a retry goes out before a late answer).
        await until(lambda: rb.bridge.serial_number is not None)
        await written_so_far(mcu)
        yield rb


# --- telemetry and replies --------------------------------------------------


async def test_data_published_as_contract_json(bridge, mcu):
    with bridge.subscribe("data") as sub:
        sample = await sub.next(3)
    assert sample.encoding == zenoh.Encoding.APPLICATION_JSON
    body = json.loads(sample.payload.to_bytes())
    fields = set(McuData.__struct_fields__)
    assert set(body) == fields
    assert body["imu"] is None
    assert len(body["motors_ccr"]) == 4
    # Host-side metadata rides in the attachment, never in the payload.
    meta = json.loads(sample.attachment.to_bytes())
    assert meta["seq"] >= 1 and meta["rx_ns"] > 0


async def test_data_values_follow_the_commanded_motion(bridge, mcu):
    ok, body = await bridge.call("inverse_kinematics", {"x": 0.2, "y": 0.0, "rotation": 0.0})
    assert ok and body == {"ok": True}
    expected = 0.2 / 0.0375  # w0..w3 = x / R for pure forward motion
    with bridge.subscribe("data") as sub:
        deadline = time.monotonic() + 3
        while True:
            data = msgspec.json.decode((await sub.next(2)).payload.to_bytes(), type=McuData)
            if all(math.isclose(v, expected, rel_tol=1e-5) for v in data.motors_target_velocity):
                break
            assert time.monotonic() < deadline, data.motors_target_velocity


async def test_serial_number_published_after_connect_and_in_status(bridge, mcu):
    await until(lambda: bridge.bridge.serial_number is not None)
    expected = "%08X%08X%08X" % SERIAL
    ok, body = await query(bridge.session, f"{bridge.prefix}/status")
    assert ok and body["serial_number"] == expected
    with bridge.subscribe("serial_number") as sub:
        ok, reply = await bridge.call("get_serial_number")
        sample = await sub.next(3)
    assert ok and reply["serial_number"] == expected
    assert json.loads(sample.payload.to_bytes()) == reply


async def test_get_pid_reply_and_publication(bridge, mcu):
    with bridge.subscribe("pid") as sub:
        ok, reply = await bridge.call("get_pid")
        published = json.loads((await sub.next(3)).payload.to_bytes())
    assert ok
    pid = msgspec.convert(reply, McuPid)
    assert pid.pid_speed == [2.0, 5.0, 10.0]
    assert pid.p == [[1.0] * 4] * 3
    assert published == reply


async def test_set_pid_then_get_pid_sees_new_values(bridge, mcu):
    ok, _ = await bridge.call("set_pid", {"motor": 2, "level": 1, "p": 1.5, "i": 0.25, "d": 0.125})
    assert ok
    ok, reply = await bridge.call("get_pid")
    assert ok
    assert reply["p"][1][2] == 1.5 and reply["i"][1][2] == 0.25 and reply["d"][1][2] == 0.125


async def test_mag_calibration_on_2026_02_firmware():
    # boot_delay 0: this test is not about the 2026-02 boot window (tests/test_sim_rows.py is)
    async with VirtualMcu(revision="2026-02", seed=2, boot_delay=0) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        with rb.subscribe("data") as sub:
            data = json.loads((await sub.next(3)).payload.to_bytes())
        assert set(data["imu"]) == set(McuImuData.__struct_fields__)
        assert len(McuImuData.__struct_fields__) == 6
        cal = {"hard_iron_max": [1, 2, 3], "hard_iron_min": [-1, -2, -3], "soft_iron_matrix": [1, 0, 0, 0, 2, 0, 0, 0, 3]}
        ok, _ = await rb.call("set_mag_calibration", cal)
        assert ok
        with rb.subscribe("mag_calibration") as sub:
            ok, reply = await rb.call("get_mag_calibration")
            published = json.loads((await sub.next(3)).payload.to_bytes())
        assert ok and reply == {k: [float(x) for x in v] for k, v in cal.items()}
        assert published == reply
        msgspec.convert(reply, McuMagCalibrationData)
        ok, status = await query(rb.session, f"{rb.prefix}/status")
        assert status["firmware_revision"] == "2026-02"


async def test_get_mag_calibration_times_out_on_2025_11(bridge, mcu):
    before = len(commands_of(mcu, COMMANDS["get_mag_calibration"]))  # the fixture's marker is one
    t0 = time.monotonic()
    ok, err = await bridge.call("get_mag_calibration")
    elapsed = time.monotonic() - t0
    assert not ok and err["error"] == "timeout"
    assert len(commands_of(mcu, COMMANDS["get_mag_calibration"])) - before == 3  # every attempt reached the MCU
    assert elapsed < 3.0


# --- commands reach the wire as the vectors say -----------------------------


async def test_every_vector_command_reaches_the_mcu_byte_for_byte(bridge, mcu, vectors):
    for vec in vectors["commands"]:
        if vec["name"] in ("get_mag_calibration",):
            continue  # no reply on 2025-11 firmware: covered by the timeout test
        if vec["name"] == "save_pid":  # refused while the robot moves: stop it first
            n = len(mcu.commands)
            assert (await bridge.call("inverse_kinematics", {"x": 0, "y": 0, "rotation": 0}))[0]
            await until(lambda: len(mcu.commands) > n)
            await until(lambda: bridge.bridge.link.telemetry_since_connect)  # and not before the first frame
        mcu.reads.clear()
        since = time.monotonic()
        ok, err = await bridge.call(vec["name"], vec["args"] or None)
        assert ok, (vec, err)
        wanted = bytes.fromhex(vec["hex"])
        await until(lambda: any(wanted in commands_in(c) for c in mcu.reads), 2)
        # One command per write: the chunk the MCU read is exactly this
        # command. Or, on a loaded machine, this command beside the watchdog's
        # stop or a retry of this request, written apart but read by the
        # simulator in one go: a pty keeps no boundary between writes that
        # came before one read. (test_reliability checks each write itself.)
        chunk = next(c for c in mcu.reads if wanted in commands_in(c))
        assert all(c in (wanted, STOP_BYTES) for c in commands_in(chunk)), (vec["name"], chunk.hex())
        # Read is not run: the simulator reads what comes during the
        # save_pid's flash write at once and runs it after the write.
        await until(lambda: any(t >= since for t, _ in mcu.commands), 3)
        got = [c for t, c in mcu.commands if t >= since]
        assert got[0].name == vec["name"] and got[0]._pack() == wanted


async def test_selector_parameters_are_parsed_as_json(bridge, mcu):
    since = time.monotonic()
    ok, _ = await bridge.call("motor", params="motor=1;velocity=2.5")
    assert ok
    ok, _ = await bridge.call("set_pid_speed", params="pid_speed=[2,5,10]")
    assert ok
    ok, _ = await bridge.call("software_emergency_stop", params="enabled=false")
    assert ok
    # A reply means "written"; the MCU reads it a moment later.
    await until(lambda: len([c for t, c in mcu.commands if t >= since]) >= 3)
    got = [c for t, c in mcu.commands if t >= since]
    names = [c.name for c in got]
    assert names == ["motor", "set_pid_speed", "software_emergency_stop"]
    assert got[0].motor == 1 and got[0].velocity == 2.5
    assert got[1].pid_speed == [2.0, 5.0, 10.0]


async def test_payload_wins_over_parameters(bridge, mcu):
    since = time.monotonic()
    ok, _ = await bridge.call("motor", {"motor": 3, "velocity": -1.0}, params="motor=0;velocity=9")
    assert ok
    await until(lambda: any(t >= since and c.name == "motor" for t, c in mcu.commands))
    (cmd,) = [c for t, c in mcu.commands if t >= since and c.name == "motor"]
    assert (cmd.motor, cmd.velocity) == (3, -1.0)


# --- invalid requests ---------------------------------------------------------

INVALID = [
    ("motor", {"motor": 4, "velocity": 1.0}, "motor"),
    ("motor", {"motor": -1, "velocity": 1.0}, "motor"),
    ("motor", {"motor": True, "velocity": 1.0}, "motor"),
    ("set_pid", {"motor": 0, "level": 3, "p": 1, "i": 0, "d": 0}, "level"),
    ("inverse_kinematics", {"x": 0, "y": 0}, "rotation"),
    ("inverse_kinematics", {"x": "fast", "y": 0, "rotation": 0}, "x"),
    ("inverse_kinematics", {"x": 1e39, "y": 0, "rotation": 0}, "x"),
    ("inverse_kinematics", {"x": False, "y": 0, "rotation": 0}, "x"),
    ("set_pid_speed", {"pid_speed": [1, 2]}, "pid_speed"),
    ("set_motor_maximum_speed", {"speed": [1, 2, 3, "4"]}, "speed[3]"),
    ("software_emergency_stop", {"enabled": True, "extra": 1}, "extra"),
    ("software_emergency_stop", {"enabled": 1}, "enabled"),
    ("get_pid", {"motor": 1}, "motor"),
]


@pytest.mark.parametrize("name,args,field", INVALID)
async def test_invalid_arguments_are_refused_before_the_wire(bridge, mcu, name, args, field):
    before = len(mcu.commands)
    ok, err = await bridge.call(name, args)
    assert not ok
    assert err["error"] == "invalid_request"
    assert field in err["message"]
    assert await via_bridge(bridge, mcu, before) == []


@pytest.mark.parametrize(
    "payload,needle",
    [
        (b"\xff\xfe", "UTF-8"),
        (b"{not json", "JSON"),
        (b"[1, 2]", "object"),
        (b'"x"', "object"),
        (b'{"x": NaN, "y": 0, "rotation": 0}', "JSON"),
        (b'{"x": Infinity, "y": 0, "rotation": 0}', "JSON"),
        (b'{"x": 1e999, "y": 0, "rotation": 0}', "JSON"),
        (b"[" * 5000 + b"]" * 5000, "nested too deeply"),
        (b'{"x": 0, "y": 0, "rotation": 0' + b" " * (1 << 20) + b"}", "too large"),
    ],
)
async def test_bad_payloads_get_invalid_request(bridge, mcu, payload, needle):
    before = len(mcu.commands)
    ok, err = await bridge.call("inverse_kinematics", payload)
    assert not ok and err["error"] == "invalid_request"
    assert needle in err["message"]
    assert await via_bridge(bridge, mcu, before) == []


async def test_bad_selector_parameters(bridge, mcu):
    ok, err = await bridge.call("motor", params="motor=one;velocity=1")
    assert not ok and err["error"] == "invalid_request" and "motor" in err["message"]


async def test_unknown_command_and_wildcards(bridge, mcu):
    ok, err = await bridge.call("launch_rocket")
    assert not ok and err["error"] == "invalid_request" and "launch_rocket" in err["message"]
    # A wildcard must never fire every command: exactly one error answers it.
    before = len(mcu.commands)
    replies = await asyncio.wait_for(_all_replies(bridge, f"{bridge.prefix}/cmd/*"), 10)
    assert len(replies) == 1 and replies[0].err is not None
    assert json.loads(replies[0].err.payload.to_bytes())["error"] == "invalid_request"
    assert await via_bridge(bridge, mcu, before) == []


async def test_a_status_wildcard_is_no_invalid_request(bridge, mcu):
    # `mcu-bridge list` asks `**/status`, which crosses the bridge's cmd/**
    # catch-all too: the status answers, and no client mistake is counted.
    counted = bridge.bridge.status().invalid_requests
    replies = await asyncio.wait_for(_all_replies(bridge, "**/status"), 10)
    mine = [r for r in replies if r.ok is not None and json.loads(r.ok.payload.to_bytes()).get("prefix") == bridge.prefix]
    assert len(mine) == 1 and all(r.err is None for r in replies), replies
    ok, err = await bridge.call("launch_rocket")  # a real mistake still counts, and its count is the marker
    assert not ok
    assert bridge.bridge.status().invalid_requests == counted + 1


async def _all_replies(rb, selector):
    from mcu_bridge.common.zenoh_async import get_replies

    return await get_replies(rb.session, selector, timeout=3)


# --- gets: retries, sharing ---------------------------------------------------


async def test_concurrent_gets_share_one_request(bridge, mcu):
    # Hold the MCU's replies back so that every query surely arrives while
    # the first request is still pending, then let them through.
    mcu.faults.stalled = True
    since = time.monotonic()
    gets = asyncio.gather(*(bridge.call("get_pid") for _ in range(12)))
    # Every query is in the bridge, waiting on the one request, before a reply may come.
    await until(lambda: len(bridge.bridge.server._queries) == 12 and bridge.bridge.router._pending, 5, "12 queries in")
    mcu.faults.stalled = False
    results = await gets
    assert all(ok for ok, _ in results), results
    assert all(body == results[0][1] for _, body in results)
    # One request (with its retries) for all twelve callers, not twelve.
    assert 1 <= len(commands_of(mcu, GetPid, since)) <= bridge.bridge.router.get_attempts


async def test_gets_survive_dropped_replies(mcu):
    mcu.faults.drop_reply_ratio = 0.5
    async with RunningBridge(mcu.path, get_attempts=12, get_interval=0.1) as rb:
        await rb.wait_connected()
        for _ in range(10):
            ok, body = await rb.call("get_serial_number")
            assert ok, body
            assert body["serial_number"] == "%08X%08X%08X" % SERIAL
        assert rb.bridge.router.gets_retried > 0
        assert mcu.replies_dropped > 0


async def test_get_with_all_replies_dropped_times_out_within_budget(mcu):
    mcu.faults.drop_reply_ratio = 1.0
    async with RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        since = time.monotonic()
        ok, err = await rb.call("get_pid")
        elapsed = time.monotonic() - since
        assert not ok and err["error"] == "timeout"
        assert len(commands_of(mcu, GetPid, since)) == 3
        assert 0.7 <= elapsed < 5.0  # 3 attempts 0.25 s apart (generous: a loaded machine)


# --- link loss ----------------------------------------------------------------


async def test_not_connected_while_unplugged_then_recovers(tmp_path):
    link = tmp_path / "lgdxrobot2"
    async with VirtualMcu(link=link, seed=3) as mcu, RunningBridge(link) as rb:
        await rb.wait_connected()
        with Subscription(rb.session, f"{rb.prefix}/connected", liveliness=True) as tokens:
            first = await tokens.next(3)
            assert first.kind == zenoh.SampleKind.PUT
            mcu.unplug()
            gone = await tokens.next(5)
            assert gone.kind == zenoh.SampleKind.DELETE
            ok, err = await rb.call("inverse_kinematics", {"x": 0.1, "y": 0, "rotation": 0})
            assert not ok and err["error"] == "not_connected"
            ok, err = await rb.call("get_pid")
            assert not ok and err["error"] == "not_connected"
            ok, status = await query(rb.session, f"{rb.prefix}/status")
            assert status["state"] == "disconnected"
            await mcu.replug()
            back = await tokens.next(5)
            assert back.kind == zenoh.SampleKind.PUT
        await rb.wait_connected()
        ok, _ = await rb.call("inverse_kinematics", {"x": 0.1, "y": 0, "rotation": 0})
        assert ok
        ok, status = await query(rb.session, f"{rb.prefix}/status")
        assert status["state"] == "connected" and status["reconnects"] == 1
        # After the reconnect the bridge asked for the serial number again.
        assert len(commands_of(mcu, GetSerialNumber)) >= 2


async def test_bridge_starts_without_a_port_and_connects_when_it_appears(tmp_path):
    link = tmp_path / "late"
    async with RunningBridge(link) as rb:
        ok, status = await query(rb.session, f"{rb.prefix}/status")
        assert ok and status["state"] == "disconnected"
        ok, err = await rb.call("reset_transform")
        assert err["error"] == "not_connected"
        async with VirtualMcu(link=link, seed=4):
            await rb.wait_connected(6)
            ok, _ = await rb.call("reset_transform")
            assert ok


# --- watchdog -----------------------------------------------------------------
#
# Measured where it matters, at the MCU: from the last motion command the
# simulator received to the stop it received. With motion_timeout 1 s the
# bounds (0.8 s, 1.35 s) leave the scheduling noise of a loaded machine and
# still tell the timeout from 1.5 times it, and from a stop at 0.75 times it.
# The lower one has more room: the simulator can take the last motion
# command late (its reader waits its turn on a loop it shares), which
# shortens what it sees (0.898 s once, in CI).

WATCHDOG = 1.0
EARLIEST, LATEST = 0.8 * WATCHDOG, 1.35 * WATCHDOG


def is_stop(c) -> bool:
    return isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0)


def moving(c) -> bool:
    return (isinstance(c, InverseKinematics) and not is_stop(c)) or (isinstance(c, Motor) and c.velocity != 0)


async def test_watchdog_stops_the_robot_motion_timeout_after_the_last_motion(mcu):
    async with RunningBridge(mcu.path, motion_timeout=WATCHDOG) as rb:
        await rb.wait_connected()
        n = len(mcu.commands)
        ok, _ = await rb.call("inverse_kinematics", {"x": 0.3, "y": 0, "rotation": 0.1})
        assert ok
        await mcu.wait_for_command(is_stop, timeout=5)
        (t_move, move), (t_stop, stop) = mcu.commands[n:]  # nothing else in between
        assert moving(move) and is_stop(stop)
        assert EARLIEST <= t_stop - t_move <= LATEST, t_stop - t_move
        assert rb.bridge.router.watchdog_stops == 1
        ok, status = await query(rb.session, f"{rb.prefix}/status")
        assert status["watchdog_stops"] == 1


async def test_watchdog_is_rearmed_by_each_motion_command(mcu):
    """Driving twice as long as the timeout, a command every quarter of it:
    no stop meanwhile, then one, motion_timeout after the last command."""
    async with RunningBridge(mcu.path, motion_timeout=WATCHDOG) as rb:
        await rb.wait_connected()
        n = len(mcu.commands)
        loop = asyncio.get_running_loop()
        end = loop.time() + 2 * WATCHDOG
        while loop.time() < end:
            ok, _ = await rb.call("motor", {"motor": 0, "velocity": 3.0})
            assert ok
            await asyncio.sleep(WATCHDOG / 4)
        await mcu.wait_for_command(is_stop, timeout=5)
        got = mcu.commands[n:]
        *drive, (t_stop, stop) = got
        assert all(moving(c) for _, c in drive) and len(drive) >= 5, got
        assert is_stop(stop) and rb.bridge.router.watchdog_stops == 1
        assert EARLIEST <= t_stop - drive[-1][0] <= LATEST, t_stop - drive[-1][0]


async def test_watchdog_disarmed_by_zero_and_armed_while_any_wheel_moves(mcu):
    async with RunningBridge(mcu.path, motion_timeout=WATCHDOG) as rb:
        await rb.wait_connected()
        router = rb.bridge.router
        n = len(mcu.commands)
        await rb.call("motor", {"motor": 0, "velocity": 3.0})
        assert router.watchdog_armed
        await rb.call("motor", {"motor": 0, "velocity": 0})
        assert not router.watchdog_armed  # nothing moves: no timer left to fire
        # A wheel still moving keeps it armed even if another is set to 0.
        await rb.call("motor", {"motor": 1, "velocity": 2.0})
        await rb.call("motor", {"motor": 2, "velocity": 0.0})
        assert router.watchdog_armed
        await mcu.wait_for_command(is_stop, timeout=5)
        assert router.watchdog_stops == 1 and not router.watchdog_armed
        sent = [Motor(motor=0, velocity=3.0), Motor(motor=0, velocity=0.0), Motor(motor=1, velocity=2.0), Motor(motor=2, velocity=0.0)]
        assert [c for _, c in mcu.commands[n:]] == [*sent, STOP]


async def test_watchdog_disabled_with_zero_timeout(mcu):
    async with RunningBridge(mcu.path, motion_timeout=0.0) as rb:
        await rb.wait_connected()
        await rb.call("inverse_kinematics", {"x": 0.3, "y": 0, "rotation": 0})
        assert not rb.bridge.router.watchdog_armed  # no timer: it can never stop the robot
        assert rb.bridge.router.watchdog_stops == 0


# --- read-only ------------------------------------------------------------------


async def test_read_only_refuses_motion_and_configuration(mcu):
    async with RunningBridge(mcu.path, read_only=True) as rb:
        await rb.wait_connected()
        before = len(mcu.commands)
        refused = {
            "software_emergency_stop": {"enabled": False},
            "inverse_kinematics": {"x": 0.1, "y": 0, "rotation": 0},
            "motor": {"motor": 0, "velocity": 1},
            "set_pid_speed": {"pid_speed": [1, 2, 3]},
            "set_pid": {"motor": 0, "level": 0, "p": 1, "i": 0, "d": 0},
            "save_pid": None,
            "set_motor_maximum_speed": {"speed": [1, 2, 3, 4]},
            "reset_transform": None,
            "set_mag_calibration": {"hard_iron_max": [1, 2, 3], "hard_iron_min": [1, 2, 3], "soft_iron_matrix": [0] * 9},
        }
        assert set(refused) | {"get_pid", "get_serial_number", "get_mag_calibration"} == set(COMMANDS)
        for name, args in refused.items():
            ok, err = await rb.call(name, args)
            assert not ok and err["error"] == "read_only", name
        assert all(not isinstance(c, InverseKinematics) for _, c in mcu.commands[before:])
        assert [c.name for _, c in mcu.commands[before:] if c.name != "get_serial_number"] == []
        # Anyone allowed to watch the robot may stop it: engaging the e-stop is accepted.
        ok, body = await rb.call("software_emergency_stop", {"enabled": True})
        assert ok and body == {"ok": True}
        await until(lambda: [c for _, c in mcu.commands[before:] if c.name == "software_emergency_stop"])
        assert [c.enabled for _, c in mcu.commands[before:] if c.name == "software_emergency_stop"] == [True]
        ok, pid = await rb.call("get_pid")
        assert ok and pid["pid_speed"] == [2.0, 5.0, 10.0]
        with rb.subscribe("data") as sub:
            await sub.next(2)


# --- status and liveliness -------------------------------------------------------


async def test_status_document_published_and_queryable(bridge, mcu):
    with bridge.subscribe("status") as sub:
        published = json.loads((await sub.next(2.5)).payload.to_bytes())
    for field in (
        "state",
        "port",
        "serial_number",
        "frames",
        "bytes_discarded",
        "data_rate_hz",
        "reconnects",
        "watchdog_stops",
        "uptime_s",
        "last_frame_age_s",
    ):
        assert field in published
    # The rate once the meter has a window of telemetry behind it; its
    # arithmetic is pinned by test_rate_meter (the simulator's own pace
    # is the loaded machine's, so no band around 100 Hz is asserted here).
    with bridge.subscribe("status") as sub:
        while not (published["frames"]["D"] >= 100 and published["data_rate_hz"] > 0):
            published = json.loads((await sub.next(2.5)).payload.to_bytes())
    ok, status = await query(bridge.session, f"{bridge.prefix}/status")
    assert ok and status["state"] == "connected"
    assert status["port"] == str(mcu.path)
    assert 0 < status["data_rate_hz"] <= 120  # the simulator never bursts above its rate
    assert status["last_frame_age_s"] < 0.5
    assert status["stalled"] is False


def test_rate_meter():
    from mcu_bridge.common.status import RateMeter

    meter = RateMeter(window=2.0)
    assert meter.rate() == 0.0
    meter.sample(10.0, 0)
    assert meter.rate() == 0.0  # one sample is no rate
    for k in range(1, 9):  # 100 events per second, sampled every 0.5 s
        meter.sample(10.0 + k / 2, 50 * k)
    assert meter.rate() == 100.0
    meter.sample(14.5, 400)  # then nothing for 0.5 s: the last 2 s show it
    assert meter.rate() == (400 - 250) / (14.5 - 12.5)
    meter.sample(15.0, 10)  # a count that went back (a reset decoder): no nonsense rate
    assert meter.rate() == 0.0
    meter.reset()
    assert meter.rate() == 0.0


async def test_status_reports_a_stalled_stream(bridge, mcu):
    from mcu_bridge.daemon.status_reporter import STALL_AFTER

    mcu.faults.stalled = True
    with bridge.subscribe("status") as sub:
        while True:
            st = json.loads((await sub.next(2)).payload.to_bytes())
            if st["stalled"]:
                break
        # Published as the stall began, by the bridge's own clock (a wake-up
        # late by a loaded machine included), not at the next 1 s publication.
        assert STALL_AFTER <= st["last_frame_age_s"] < STALL_AFTER + 0.45, st["last_frame_age_s"]
        mcu.faults.stalled = False
        while True:
            st = json.loads((await sub.next(2)).payload.to_bytes())
            if not st["stalled"]:
                break


async def test_alive_token_follows_the_daemon(mcu):
    rb = RunningBridge(mcu.path)
    async with rb:
        await rb.wait_connected()
        observer = rb.session
        with Subscription(observer, f"{rb.prefix}/alive", liveliness=True) as sub:
            assert (await sub.next(3)).kind == zenoh.SampleKind.PUT
            rb.stop.set()
            await asyncio.wait_for(rb.task, 10)
            assert (await sub.next(5)).kind == zenoh.SampleKind.DELETE


async def test_a_clean_end_of_run_writes_the_stop_last(mcu):
    rb = RunningBridge(mcu.path, motion_timeout=0)
    async with rb:
        await rb.wait_connected()
        n = len(mcu.commands)
        await rb.call("inverse_kinematics", {"x": 0.25, "y": 0, "rotation": 0})
        rb.stop.set()
        await asyncio.wait_for(rb.task, 10)
    end = await written_so_far(mcu)  # all the bridge wrote has arrived, however late the simulator read it
    assert [c for _, c in mcu.commands[n:end]] == [InverseKinematics(x=0.25, y=0, rotation=0), STOP]


async def test_the_stop_is_the_first_command_on_connect(mcu):
    async with RunningBridge(mcu.path) as rb:
        await rb.wait_connected()  # the serial number request after the connect is done too
        got = [c for _, c in mcu.commands[: await written_so_far(mcu)]]
        # The stop, then the serial-number request (retried, on a loaded machine).
        assert got[0] == STOP and got[1:] and all(c == GetSerialNumber() for c in got[1:]), got


async def test_reset_transform_on_connect(mcu):
    async with RunningBridge(mcu.path, reset_transform_on_connect=True) as rb:
        await rb.wait_connected()
        # The connect stop first; then, before the serial number request
        # (retried, on a loaded machine), the reset.
        names = [c.name for _, c in mcu.commands[: await written_so_far(mcu)]]
        assert names[:2] == ["inverse_kinematics", "reset_transform"] and names[2:], names
        assert set(names[2:]) == {"get_serial_number"}, names
        assert mcu.commands[0][1] == STOP


async def test_the_status_loop_wakes_for_deadlines_not_on_a_tick():
    """With a long status_interval it wakes for the stall deadline (the
    stall is published within STALL_AFTER and a little of the last frame,
    not at the next interval), and while stalled it sleeps: no 0.25 s tick."""
    from mcu_bridge.daemon.status_reporter import STALL_AFTER

    async with VirtualMcu(seed=41) as mcu, RunningBridge(mcu.path, status_interval=10.0) as rb:
        await rb.wait_connected()
        with rb.subscribe("status") as sub:
            mcu.faults.stalled = True
            while True:
                st = json.loads((await sub.next(3)).payload.to_bytes())
                if st["stalled"]:
                    break
            assert st["last_frame_age_s"] < STALL_AFTER + 1.0, st["last_frame_age_s"]  # not the 10 s interval
        wakes = []
        real = rb.bridge.reporter.poll_links

        def counting() -> None:
            wakes.append(time.monotonic())
            real()

        rb.bridge.reporter.poll_links = counting
        await asyncio.sleep(1.5)
        assert len(wakes) <= 1, wakes  # 6 with the old 0.25 s tick
