"""Motion safety at the edges, with the real `mcu-bridge run` process, the
simulator (or a raw pty nobody reads), loopback Zenoh and free ports.

Each test is one way the robot could be left driving: a shutdown under a
flood of motion, a crash and restart, a second bridge on the same prefix,
a setting that disables the watchdog, a router that is not there yet, a
NaN in telemetry, a writer that wedges, a backlog of stale velocities."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import os
import random
import signal
import sys
import termios
import threading
import time

import msgspec
import pytest
import zenoh
from harness import (
    RunningBridge,
    endpoint,
    fill_pty,
    free_port,
    open_session,
    query,
    raw_pty,
    running_link,
    unique_prefix,
    until,
    via_bridge,
    written_so_far,
)
from procs import Daemon, Router, reap, run_cli, spawn

from mcu_bridge.client import McuClient, McuError
from mcu_bridge.common.requests import RequestError
from mcu_bridge.common.zenoh_async import get_replies
from mcu_bridge.daemon.router import CommandRouter
from mcu_bridge.daemon.serial_link import NotConnected, SerialLink, WriteTimeout
from mcu_bridge.protocol import (
    CommandDecoder,
    GetPid,
    InverseKinematics,
    Motor,
    SetPid,
    SoftwareEmergencyStop,
    encode_frame,
)
from mcu_bridge.sim import VirtualMcu
from mcu_bridge.sim.random_frames import random_data

pytestmark = pytest.mark.timeout(240)

#: Rounds of the SIGTERM-under-flood test (the issue asks for 20).
FLOOD_ROUNDS = int(os.environ.get("MCUB_SAFETY_ROUNDS", "20"))


def moving(c) -> bool:
    if isinstance(c, InverseKinematics):
        return (c.x, c.y, c.rotation) != (0, 0, 0)
    if isinstance(c, Motor):
        return c.velocity != 0
    return False


def is_stop(c) -> bool:
    return isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0)


# --- 1. SIGTERM while controllers are still driving ---------------------------


async def _drive(session, selector: str, stop: asyncio.Event, counts: dict) -> None:
    payload = msgspec.json.encode({"x": 0.3, "y": 0.0, "rotation": 0.0})
    while not stop.is_set():
        try:
            replies = await get_replies(session, selector, payload=payload, timeout=1.0)
        except Exception:
            return  # the bridge is gone
        for r in replies:
            if r.ok is not None:
                counts["ok"] += 1
            else:
                code = json.loads(r.err.payload.to_bytes())["error"]
                counts[code] = counts.get(code, 0) + 1
        if not replies:
            counts["none"] += 1


async def test_sigterm_under_a_motion_flood_writes_nothing_that_moves_after_the_stop(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=1) as mcu:
        for round_ in range(FLOOD_ROUNDS):
            zport = free_port()
            async with Daemon("--motion-timeout", "0.5", port=link, zport=zport) as d:
                await d.connect()
                await d.wait_state("connected")
                sessions = [await open_session(zport) for _ in range(8)]
                stop = asyncio.Event()
                counts = {"ok": 0, "none": 0}
                sel = f"{d.prefix}/cmd/inverse_kinematics"
                drivers = [asyncio.create_task(_drive(s, sel, stop, counts)) for s in sessions for _ in range(3)]
                start = len(mcu.commands)
                await until(lambda: sum(moving(c) for _, c in mcu.commands[start:]) >= 20, 10, "driving")
                code = await d.stop(signal.SIGTERM)
                stop.set()
                await asyncio.wait(drivers, timeout=5)
                for s in sessions:
                    await asyncio.to_thread(s.close)
                assert code == 0, d.log.tail()
                end = await written_so_far(mcu)  # everything the daemon wrote has arrived
                after = [c for _, c in mcu.commands[start:end]]
                assert after and is_stop(after[-1]), f"round {round_}: last command {after[-1:]}"
                assert counts["ok"] > 0


# --- 2. a crash (SIGKILL) while driving, then a restart ---------------------------


async def test_restart_after_sigkill_stops_the_robot_first(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=2) as mcu:
        zport = free_port()
        async with Daemon("--motion-timeout", "0.5", port=link, zport=zport, expect_exit=-signal.SIGKILL) as d:
            await d.connect()
            await d.wait_state("connected")
            ok, _ = await query(d.session, f"{d.prefix}/cmd/inverse_kinematics", {"x": 0.3, "y": 0, "rotation": 0})
            assert ok
            await until(lambda: any(moving(c) for _, c in mcu.commands), 2, "motion at the MCU")
            d.signal(signal.SIGKILL)
            await reap(d.proc, 5)
        killed = len(mcu.commands)
        assert moving(mcu.commands[-1][1]), "the killed bridge's last word must be the motion"
        async with Daemon("--motion-timeout", "0.5", port=link, zport=free_port(), prefix=d.prefix) as d2:
            await d2.log.expect("serial link up on", 20)
            opened_at = time.monotonic()  # a little after the port opened
            await until(lambda: len(mcu.commands) > killed, 1.0, "a command within 1 s of opening the port")
            first_at, first = mcu.commands[killed]
            assert is_stop(first), f"first command after restart: {first}"
            assert first_at <= opened_at + 1.0
            await d2.connect()
            await until(lambda: any(c.name == "get_serial_number" for _, c in mcu.commands[killed:]), 5)
            names = [c.name for _, c in mcu.commands[killed:]]
            assert names[0] == "inverse_kinematics" and names.index("get_serial_number") > 0
            assert not any(moving(c) for _, c in mcu.commands[killed:])


async def test_read_only_bridge_does_not_write_the_connect_stop():
    async with VirtualMcu(seed=3) as mcu:
        async with RunningBridge(mcu.path, read_only=True) as rb:
            await rb.wait_connected()
            await until(lambda: rb.bridge.serial_number is not None)
            end = await written_so_far(mcu)  # behind any retry of the request
            # Its serial-number request (retried, on a loaded machine), and nothing else.
            names = [c.name for _, c in mcu.commands[:end]]
            assert names and set(names) == {"get_serial_number"}, names


async def test_every_reconnect_writes_the_stop_before_anything_else(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=4) as mcu:
        async with RunningBridge(link, motion_timeout=0) as rb:
            await rb.wait_connected()
            for _ in range(3):
                await rb.call("inverse_kinematics", {"x": 0.2, "y": 0, "rotation": 0})
                mcu.unplug()
                await until(lambda: not rb.bridge.link.connected, 5, "link down")
                n = len(mcu.commands)
                await mcu.replug()
                await until(lambda: len(mcu.commands) > n, 5, "a command after replug")
                assert is_stop(mcu.commands[n][1]), mcu.commands[n:]
                await rb.wait_connected()


# --- 3. two bridges with one prefix -------------------------------------------------


async def test_second_bridge_on_a_live_prefix_exits_2_and_the_first_is_unaffected(tmp_path):
    prefix = unique_prefix("dup")
    async with VirtualMcu(link=tmp_path / "a", seed=5) as mcu_a, VirtualMcu(link=tmp_path / "b", seed=6) as mcu_b:
        async with Daemon("--motion-timeout", "0", port=tmp_path / "a", prefix=prefix) as a:
            await a.connect()
            await a.wait_state("connected")
            b_port = free_port()
            code, out, err = await run_cli(
                "run", "--port", str(tmp_path / "b"), "--prefix", prefix,
                "--listen", endpoint(b_port), "--connect", endpoint(a.zport), timeout=30,
            )
            assert code == 2, err
            lines = err.strip().splitlines()
            assert lines[-1].startswith("mcu-bridge: ") and prefix in lines[-1] and "--prefix" in lines[-1]
            assert not [c for _, c in mcu_b.commands if moving(c)]
            # The first bridge still serves its robot, alone.
            replies = await get_replies(a.session, f"{prefix}/cmd/motor", payload=b'{"motor": 1, "velocity": 2}')
            assert len(replies) == 1 and replies[0].ok is not None
            await until(lambda: any(isinstance(c, Motor) and c.velocity == 2 for _, c in mcu_a.commands), 3)
            assert not [c for _, c in mcu_b.commands if moving(c)]


async def _router(listen: int | None = None, connect=()):
    import zenoh

    from mcu_bridge.common.session import zenoh_config

    conf = zenoh_config(
        mode="router", listen=[endpoint(listen)] if listen else [], connect=[endpoint(p) for p in connect]
    )
    return await asyncio.to_thread(zenoh.open, conf)


async def test_two_bridges_that_meet_as_their_router_appears_leave_exactly_one():
    """Two islands (a peer start finds nobody to ask) joined by a router
    soon after: the start rule still holds, the larger zid exits 2."""
    from mcu_bridge.daemon.prefix_guard import PrefixInUse

    prefix = unique_prefix("race")
    async with VirtualMcu(seed=7) as m1, VirtualMcu(seed=8) as m2:
        async with RunningBridge(m1.path, prefix=prefix) as b1, RunningBridge(m2.path, prefix=prefix) as b2:
            assert b1.bridge.conflicts() == [] and b2.bridge.conflicts() == []
            router = await _router(free_port(), connect=(b1.zport, b2.zport))
            try:
                loser, winner = sorted((b1, b2), key=lambda b: b.bridge.zid, reverse=True)
                loser.expect_failure(PrefixInUse)
                await asyncio.wait({loser.task}, timeout=15)
                assert loser.task.done()
                with pytest.raises(PrefixInUse, match=prefix):
                    loser.task.result()
                assert not winner.task.done()
                await until(lambda: winner.bridge.conflicts() == [], 10, "the loser's token gone")
                ok, _ = await winner.call("motor", {"motor": 0, "velocity": 0.5})
                assert ok
            finally:
                await asyncio.to_thread(router.close)


async def test_a_conflict_after_the_start_is_logged_shown_and_reported_to_clients(caplog, monkeypatch):
    from mcu_bridge.daemon import prefix_guard

    monkeypatch.setattr(prefix_guard, "START_WINDOW", 0.5)
    prefix = unique_prefix("conflict")
    r1, r2 = free_port(), free_port()
    router1, router2 = await _router(r1), await _router(r2)
    try:
        async with VirtualMcu(seed=9) as m1, VirtualMcu(seed=10) as m2:
            async with RunningBridge(m1.path, prefix=prefix, zenoh__connect=[endpoint(r1)]) as b1, RunningBridge(
                m2.path, prefix=prefix, zenoh__connect=[endpoint(r2)]
            ) as b2:
                await until(  # both past their start window, each with its own router
                    lambda: all(b.bridge.guard._had_links and time.monotonic() > b.bridge.guard._start_window_until for b in (b1, b2)),
                    10, "both past their start window",
                )
                joiner = await _router(connect=(r1, r2))
                try:
                    await until(lambda: b1.bridge.conflicts() and b2.bridge.conflicts(), 10, "conflict seen")
                    for me, other in ((b1, b2), (b2, b1)):
                        st = me.bridge.status()
                        assert st.zid == me.bridge.zid and st.conflict == [other.bridge.zid]
                        assert not me.task.done(), "a conflict after the start keeps both serving"
                    assert "another bridge" in caplog.text
                    # A client sees two answers to one command, and says so.
                    async with McuClient(prefix, connect=[endpoint(b1.zport)], stop_on_exit=False) as client:
                        with pytest.raises(McuError) as e:
                            await client.get_pid()
                        assert e.value.code == "conflict" and prefix in e.value.message
                finally:
                    await asyncio.to_thread(joiner.close)
                await until(lambda: not b1.bridge.conflicts(), 10, "conflict cleared once apart")
    finally:
        for r in (router1, router2):
            await asyncio.to_thread(r.close)


# --- 4. bad float settings ----------------------------------------------------------


@pytest.mark.parametrize(
    "args, env, toml, needle",
    [
        (["--motion-timeout", "inf"], {}, None, "motion_timeout"),
        (["--motion-timeout", "1e400"], {}, None, "motion_timeout"),
        (["--motion-timeout", "nan"], {}, None, "motion_timeout"),
        (["--motion-timeout", "61"], {}, None, "motion_timeout"),
        (["--motion-timeout", "-1"], {}, None, "motion_timeout"),
        ([], {"MCU_BRIDGE_MOTION_TIMEOUT": "inf"}, None, "motion_timeout"),
        ([], {"MCU_BRIDGE_WRITE_TIMEOUT": "nan"}, None, "write_timeout"),
        ([], {}, "motion_timeout = inf\n", "motion_timeout"),
        ([], {}, "silence_timeout = 1e400\n", "silence_timeout"),
        ([], {}, "get_interval = nan\n", "get_interval"),
        ([], {"MCU_BRIDGE_MOTION_TIMEOT": "0.5"}, None, "MCU_BRIDGE_MOTION_TIMEOT"),
    ],
)
async def test_bad_float_settings_exit_2_with_one_line(tmp_path, args, env, toml, needle):
    extra = list(args)
    if toml is not None:
        (tmp_path / "c.toml").write_text(toml)
        extra += ["--config", str(tmp_path / "c.toml")]
    code, out, err = await run_cli("run", "--port", str(tmp_path / "none"), *extra, env=env)
    lines = err.strip().splitlines()
    assert code == 2, err
    assert len(lines) == 1 and needle in lines[0], lines
    if needle.startswith("MCU_BRIDGE_"):
        assert "unknown environment variable" in lines[0]
    elif "61" in args or "-1" in args:
        assert "(0, 60]" in lines[0]
    else:
        assert "finite" in lines[0]


async def test_motion_timeout_bounds_are_accepted_and_reported():
    async with VirtualMcu(seed=9) as mcu, RunningBridge(mcu.path, motion_timeout=60.0) as rb:
        ok, status = await query(rb.session, f"{rb.prefix}/status")
        assert ok and status["motion_timeout"] == 60.0


# --- 5. client mode before the router exists ----------------------------------------


async def test_client_mode_waits_for_its_router_then_serves_and_survives_a_router_restart(tmp_path):
    rport = free_port()
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=10) as mcu:
        async with Daemon("--mode", "client", "--connect", endpoint(rport), "--motion-timeout", "0", port=link) as d:
            await d.log.expect("no Zenoh router reachable", 20)
            # The serial side is up meanwhile: the connect stop was written.
            await until(lambda: any(is_stop(c) for _, c in mcu.commands), 5, "connect stop")
            assert d.proc.returncode is None
            async with Router(rport):
                await d.log.expect("Zenoh router reachable", 20)
                status = await d.connect(rport)
                assert status["zenoh_connected"] is True
                ok, _ = await query(d.session, f"{d.prefix}/cmd/motor", {"motor": 2, "velocity": 3})
                assert ok
                await until(lambda: any(isinstance(c, Motor) and c.velocity == 3 for _, c in mcu.commands), 3)
                await asyncio.to_thread(d.session.close)
                d.session = None
            await d.log.expect("lost every Zenoh router", 20)
            async with Router(rport):
                await d.log.expect("Zenoh router reachable again", 20)
                status = await d.connect(rport)
                assert status["state"] == "connected"
                ok, _ = await query(d.session, f"{d.prefix}/cmd/motor", {"motor": 2, "velocity": 4})
                assert ok


# --- 6. NaN and infinity from the firmware --------------------------------------------


async def _feed_frames(master: int, frames, stop: asyncio.Event) -> None:
    """An MCU that sends these frames at 100 Hz, round and round. Each
    frame's response_time is its index, so a decoded one can be matched."""
    i = 0
    while not stop.is_set():
        with contextlib.suppress(BlockingIOError):
            os.write(master, encode_frame(frames[i % len(frames)]))
        i += 1
        with contextlib.suppress(BlockingIOError):
            os.read(master, 65536)  # commands: read and ignore
        await asyncio.sleep(0.01)


async def test_nan_telemetry_reaches_clients_and_watch_without_killing_them():
    rng = random.Random(11)
    frames = []
    for k in range(20):
        f = random_data(rng, k)
        f.battery1.voltage = math.nan
        f.transform.x = math.inf
        frames.append(f)
    master, slave, path = raw_pty()
    stop = asyncio.Event()
    feeder = asyncio.create_task(_feed_frames(master, frames, stop))
    try:
        async with RunningBridge(path) as rb:
            async with McuClient(rb.prefix, connect=[endpoint(rb.zport)], stop_on_exit=False) as client:
                frames_in = client.data()
                data = await asyncio.wait_for(frames_in.__anext__(), 10)
                assert math.isnan(data.battery1.voltage) and math.isnan(data.transform.x)
                assert data.battery2.voltage == frames[data.response_time % 20].battery2.voltage
                await frames_in.aclose()
            await _watch_survives_nan(rb)
    finally:
        stop.set()
        await feeder
        os.close(master)
        os.close(slave)


async def _watch_survives_nan(rb) -> None:
    conn = ["--connect", endpoint(rb.zport), "--prefix", rb.prefix]
    code, out, err = await run_cli("watch", "data", "--count", "5", "--json", *conn)
    assert code == 0, err
    values = [json.loads(line)["value"] for line in out.splitlines()]
    assert values and all(v["battery1"]["voltage"] is None and v["transform"]["x"] is None for v in values)
    proc = await spawn(sys.executable, "-m", "mcu_bridge", "watch", "data", "--live", *conn)
    try:
        chunk = await asyncio.wait_for(proc.stdout.read(4000), 10)
        while chunk.count(b"battery1") < 3:  # the view drew NaN telemetry three times and lives on
            chunk += await asyncio.wait_for(proc.stdout.read(4000), 10)
        assert proc.returncode is None, proc.log.text()
        proc.send_signal(signal.SIGINT)
        code = await reap(proc, 10)
    finally:
        await reap(proc, 1)
    err = await proc.log.closed()
    assert "Traceback" not in err and code == 0, err
    assert b"nan" in chunk
    code, out, err = await run_cli("status", *conn)
    assert code == 0 and json.loads(out)["state"] == "connected", err


# --- 7. the serial writer must not wedge ------------------------------------------------


class _SlowDrain:
    """termios.tcdrain as a port that does not take its bytes: it waits
    (bounded) until the test lets it go, and notes the thread it ran on."""

    def __init__(self) -> None:
        self.go = threading.Event()
        self.threads: list[str] = []

    def __call__(self, fd: int) -> None:
        self.threads.append(threading.current_thread().name)
        self.go.wait(10)


async def _longest_stall(until_done: asyncio.Future) -> float:
    """The longest the loop went without running this task (10 ms ticks)."""
    worst, last = 0.0, time.monotonic()
    while not until_done.done():
        await asyncio.sleep(0.01)
        now = time.monotonic()
        worst, last = max(worst, now - last), now
    return worst


async def test_a_reset_of_a_port_that_takes_no_bytes_never_stalls_the_loop(monkeypatch):
    """A write that does not drain resets the link. Closing that port must
    not wait on the loop for the bytes the device is not taking (a tcdrain
    there froze the loop, the watchdog with it): the loop keeps running,
    the stale bytes are discarded, and the link comes back."""
    drain = _SlowDrain()
    monkeypatch.setattr(termios, "tcdrain", drain)
    flushed, tcflush = [], termios.tcflush
    monkeypatch.setattr(termios, "tcflush", lambda fd, which: (flushed.append(which), tcflush(fd, which)))
    try:
        async with running_link(write_timeout=0.3) as (link, master, slave):
            connects = link.connects
            await fill_pty(slave)  # a port that takes no more bytes (a wedged USB endpoint)
            back = asyncio.get_running_loop().create_future()
            stall = asyncio.create_task(_longest_stall(back))
            with pytest.raises((WriteTimeout, NotConnected)):  # (NotConnected: the reset began first)
                await asyncio.wait_for(link.send(b"stale" * 10), 5)
            await until(lambda: link.connects > connects and link.connected, 10, "reconnect after the write timeout")
            back.set_result(None)
            # (Frozen, it stalled for the fake drain's whole 10 s.)
            assert await stall < 3.0, f"the loop stalled for {await stall:.2f} s"
            assert drain.threads == [] and termios.TCOFLUSH in flushed  # a reset discards, never waits for the device
            with contextlib.suppress(BlockingIOError):
                while os.read(master, 65536):
                    pass
            await asyncio.wait_for(link.send(b"fresh"), 5)
            got = b""
            while b"fresh" not in got:
                with contextlib.suppress(BlockingIOError):
                    got += os.read(master, 65536)
                await asyncio.sleep(0.005)
    finally:
        drain.go.set()


async def test_the_links_close_lets_the_last_bytes_out_off_the_loop_and_bounded(monkeypatch):
    """The shutdown's close waits, off the loop, for what was written (the
    stop) to reach the device; a device that never takes it holds the
    close for write_timeout, not for ever, and never the loop."""
    drain = _SlowDrain()
    monkeypatch.setattr(termios, "tcdrain", drain)
    try:
        async with running_link(write_timeout=0.4) as (link, _, _):
            await link.send(b"stop")
            closing = asyncio.create_task(link.close())
            await until(lambda: drain.threads, 5, "the close drains the port")
            assert not closing.done()  # it waits for the drain
            drain.go.set()  # the device took the bytes
            await asyncio.wait_for(closing, 2)
            assert drain.threads == ["serial-close"]

        # A device that never takes them: the close gives up after write_timeout.
        drain.go.clear()
        async with running_link(write_timeout=0.4) as (link, _, _):
            t0 = time.monotonic()
            closing = asyncio.create_task(link.close())
            stall = asyncio.create_task(_longest_stall(closing))
            await asyncio.wait_for(closing, 3)
            assert 0.35 < time.monotonic() - t0 < 5.0
            assert await stall < 3.0
            assert len(drain.threads) == 2 and drain.threads[1] == "serial-close"
    finally:
        drain.go.set()


async def test_a_reset_while_shutting_down_lets_the_written_bytes_out(monkeypatch):
    """Once the shutdown began (motion closed), a reset (the silence
    timeout, say) between the final stop and the link's close drains the
    port like the close would: that stop is the last word, and no connect
    follows to write another."""
    drain = _SlowDrain()
    drain.go.set()
    monkeypatch.setattr(termios, "tcdrain", drain)
    async with running_link() as (link, _, _):
        await link.send(b"stop")
        link.close_motion()  # the shutdown's begin_close
        link._transport.abort()  # a reset, before the close
        await until(lambda: drain.threads, 5, "the reset drains the port")
        assert drain.threads == ["serial-close"]


async def test_a_cancelled_caller_during_a_slow_drain_does_not_wedge_the_writer():
    master, slave, path = raw_pty()
    link = SerialLink(path, on_frames=lambda f, t: None, write_timeout=0.5, min_backoff=0.01)
    task = asyncio.create_task(link.run())
    try:
        await until(lambda: link.connected, 5, "open")
        connects = link.connects
        # Nobody reads the master: the pty fills, and a write stops draining.
        big = b"\xaa" * 65536
        caller = asyncio.create_task(link.send(big))
        await until(lambda: not link._protocol.drained.is_set(), 5, "the write waiting to drain")
        caller.cancel()  # the caller gives up while its write waits to drain
        with contextlib.suppress(asyncio.CancelledError):
            await caller
        # The drain times out with the caller gone: the link resets and comes back.
        await until(lambda: link.connects > connects and link.connected, 10, "reconnect after write timeout")
        assert not task.done()
        while True:  # empty the pty, then the next command goes through
            try:
                if not os.read(master, 65536):
                    break
            except BlockingIOError:
                break
        await asyncio.wait_for(link.send(b"hello"), 5)
        got = b""
        deadline = time.monotonic() + 3
        while b"hello" not in got and time.monotonic() < deadline:
            with contextlib.suppress(BlockingIOError):
                got += os.read(master, 65536)
            await asyncio.sleep(0.01)
        assert b"hello" in got
        # A caller cancelled while its command is being written (the write
        # waits for the pty to drain): the writer finishes it and goes on.
        await fill_pty(slave)  # a port that takes no more bytes (a wedged USB endpoint)
        waiting = asyncio.create_task(link.send(b"x" * 100))
        await until(lambda: not link._queue, 2, "the writer took it")
        waiting.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await waiting
        after = asyncio.create_task(link.send(b"after"))
        with contextlib.suppress(BlockingIOError):
            while os.read(master, 65536):  # drain it in time (before the 0.5 s write timeout)
                pass
        got = b""
        while not after.done():
            with contextlib.suppress(BlockingIOError):
                got += os.read(master, 65536)
            await asyncio.sleep(0.005)
        await after
        assert not task.done() and link.connected
    finally:
        await link.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        os.close(master)
        os.close(slave)


async def test_the_router_refuses_to_encode_an_invalid_command_built_by_hand():
    written = []

    async def send(data, **kw):
        written.append(data)

    router = CommandRouter(send, motion_timeout=0)
    for bad in (Motor(motor=4, velocity=1.0), Motor(motor=0, velocity=math.nan), InverseKinematics(x=math.inf, y=0, rotation=0)):
        with pytest.raises(RequestError) as e:
            await router.execute(bad)
        assert e.value.code == "invalid_request"
    assert written == []
    await router.execute(Motor(motor=3, velocity=1.0))
    assert len(written) == 1


async def test_closing_state_refuses_every_command_and_the_stop_is_the_last_write():
    written = []

    async def send(data, **kw):
        written.append(data)

    router = CommandRouter(send, motion_timeout=0.5)
    await router.execute(InverseKinematics(x=0.1, y=0, rotation=0))
    assert router.watchdog_armed
    assert await router.stop_robot() is True
    assert not router.watchdog_armed
    assert written[-1] == InverseKinematics(x=0, y=0, rotation=0).encode()
    for cmd in (InverseKinematics(x=0.1, y=0, rotation=0), Motor(motor=0, velocity=1.0), SetPid(motor=0, level=0, p=1, i=0, d=0), GetPid()):
        with pytest.raises(RequestError) as e:
            await router.execute(cmd)
        assert e.value.code == "shutting_down"
    assert written[-1] == InverseKinematics(x=0, y=0, rotation=0).encode()


# --- 8. a motion flood against a stalled port --------------------------------------------


async def test_a_motion_flood_against_a_stalled_port_drops_stale_commands(tmp_path):
    master, slave, path = raw_pty()
    try:
        zport = free_port()
        # A long write timeout: the writer waits for the stalled port instead
        # of resetting the link, so a backlog builds up behind it.
        async with Daemon("--motion-timeout", "0.5", port=path, zport=zport, env={"MCU_BRIDGE_WRITE_TIMEOUT": "20"}) as d:
            await d.connect()
            # Fill the pty (as a wedged USB endpoint would be) so the bridge's
            # next write blocks: nobody reads the master until later.
            await fill_pty(slave)  # a port that takes no more bytes (a wedged USB endpoint)
            sent_at: dict[int, float] = {}
            outcome: dict[int, tuple[str, float]] = {}  # n -> (reply code, reply time)
            errors: dict[str, int] = {}
            session = await open_session(zport)

            async def one(n: int) -> None:
                sent_at[n] = time.monotonic()
                payload = msgspec.json.encode({"x": n / 1000, "y": 0, "rotation": 0})
                replies = await get_replies(session, f"{d.prefix}/cmd/inverse_kinematics", payload=payload, timeout=30)
                for r in replies:
                    key = "ok" if r.ok is not None else json.loads(r.err.payload.to_bytes())["error"]
                    errors[key] = errors.get(key, 0) + 1
                    outcome[n] = (key, time.monotonic())

            tasks = []
            n = 1
            stall_until = time.monotonic() + 4.0
            while time.monotonic() < stall_until:
                batch = [asyncio.create_task(one(n + i)) for i in range(20)]
                tasks += batch
                n += 20
                await asyncio.sleep(0.05)
            # Unstall: read everything the MCU would have received.
            received: list[tuple[float, object]] = []
            dec = CommandDecoder()
            deadline = time.monotonic() + 10
            quiet_since = None
            while time.monotonic() < deadline:
                try:
                    data = os.read(master, 65536)
                    received += [(time.monotonic(), c) for c in dec.feed(data)]
                    quiet_since = None
                except BlockingIOError:
                    # Done once every query is answered and the pty stayed empty a while.
                    if all(t.done() for t in tasks):
                        quiet_since = quiet_since or time.monotonic()
                        if time.monotonic() - quiet_since > 0.3:
                            break
                await asyncio.sleep(0.005)
            await asyncio.wait(tasks, timeout=10)
            await asyncio.to_thread(session.close)
            got = [round(c.x * 1000) for _, c in received if isinstance(c, InverseKinematics) and c.x > 0]
            assert errors.get("timeout", 0) > 0, errors
            # The MCU received exactly the commands the bridge answered ok.
            assert set(got) == {n for n, (code, _) in outcome.items() if code == "ok"}
            # Each was written before it was motion_timeout old: its ok came
            # at once, except the one write that was waiting on the full pty.
            # (1.5 s of slack for a loaded machine; the stall lasts 4 s.)
            late = [n for n, (code, t) in outcome.items() if code == "ok" and t - sent_at[n] > 0.5 + 1.5]
            assert len(late) <= 1, late
            ok, status = await query(d.session, f"{d.prefix}/status", timeout=5)
            assert status["motion_refused"] >= errors["timeout"]
    finally:
        os.close(master)
        os.close(slave)


async def test_mcu_client_stops_the_robot_on_exit_if_it_moved_it():
    async with VirtualMcu(seed=12) as mcu, RunningBridge(mcu.path, motion_timeout=0) as rb:
        await rb.wait_connected()
        n = len(mcu.commands)
        async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as robot:
            await robot.inverse_kinematics(0.2, 0, 0)
        await until(lambda: any(is_stop(c) for _, c in mcu.commands[n:]), 3, "stop on exit")
        n = len(mcu.commands)
        async with McuClient(rb.prefix, connect=[endpoint(rb.zport)], stop_on_exit=False) as robot:
            await robot.motor(1, 2.0)
        got = await via_bridge(rb, mcu, n)  # a client's exit stop is answered before it leaves: it would be here
        assert got == [Motor(motor=1, velocity=2.0)], got
        n = len(mcu.commands)
        async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as robot:
            await robot.get_pid()
        got = await via_bridge(rb, mcu, n)
        assert [c.name for c in got] == ["get_pid"], "a client that never moved it sends no stop"


# --- bounded work, and a daemon that dies whole -----------------------------------------


async def test_queries_beyond_the_in_flight_bound_are_answered_busy():
    from mcu_bridge.daemon.command_server import MAX_QUERIES_IN_FLIGHT

    master, slave, path = raw_pty()
    try:
        await fill_pty(slave)  # a port that takes no more bytes (a wedged USB endpoint)
        async with RunningBridge(path, write_timeout=30.0, motion_timeout=0) as rb:
            await until(lambda: rb.bridge.link.connected, 5)
            n = MAX_QUERIES_IN_FLIGHT + 60
            payload = msgspec.json.encode({"motor": 0, "velocity": 1.0})
            calls = [
                asyncio.create_task(get_replies(rb.session, f"{rb.prefix}/cmd/motor", payload=payload, timeout=20))
                for _ in range(n)
            ]
            await until(lambda: rb.bridge.queries_busy >= 60 - 5, 10, "busy replies")
            # The port drains: everything in flight is answered.
            while True:
                try:
                    if not os.read(master, 65536):
                        break
                except BlockingIOError:
                    if all(c.done() for c in calls):
                        break
                await asyncio.sleep(0.01)
            codes = []
            for c in calls:
                (r,) = await c
                codes.append("ok" if r.ok is not None else json.loads(r.err.payload.to_bytes())["error"])
            assert codes.count("busy") == rb.bridge.queries_busy >= 55
            assert codes.count("ok") + codes.count("busy") == n
            assert len(rb.bridge.server._queries) == 0
    finally:
        os.close(master)
        os.close(slave)


async def test_a_dead_long_lived_task_stops_the_robot_and_ends_the_daemon():
    async with VirtualMcu(seed=13) as mcu:
        rb = RunningBridge(mcu.path, motion_timeout=0)
        rb.expect_failure(RuntimeError)
        async with rb:
            await rb.wait_connected()
            await rb.call("inverse_kinematics", {"x": 0.2, "y": 0, "rotation": 0})
            n = len(mcu.commands)

            def broken() -> None:
                raise RuntimeError("a bug in the status loop")

            rb.bridge.reporter.poll_links = broken
            await asyncio.wait({rb.task}, timeout=10)  # run() ends by itself
        with pytest.raises(RuntimeError, match="a bug in the status loop"):
            rb.task.result()
        end = await written_so_far(mcu)
        assert is_stop(mcu.commands[end - 1][1]), mcu.commands[n:end]  # the stop, last, before exit
        assert rb.bridge.guard.alive_token is None


async def test_a_writer_that_dies_ends_the_serial_link_with_its_error(monkeypatch):
    from mcu_bridge.daemon import serial_link

    async with VirtualMcu(seed=14) as mcu:
        rb = RunningBridge(mcu.path, motion_timeout=0)
        rb.expect_failure(RuntimeError)
        async with rb:
            await rb.wait_connected()

            def write(self, data):
                raise RuntimeError("a bug in the transport")

            monkeypatch.setattr(serial_link._SerialTransport, "write", write)
            ok, err = await rb.call("motor", {"motor": 1, "velocity": 1.0})
            assert not ok
            # By itself, not by the shutdown's stop when the test ends.
            done, _ = await asyncio.wait({rb.task}, timeout=10)
            assert done
        with pytest.raises(RuntimeError, match="a bug in the transport"):
            rb.task.result()


# --- the firmware's quiet windows: boot and flash writes -------------------------------


async def test_save_pid_is_refused_while_moving_and_gets_after_it_wait_for_the_flash(tmp_path):
    async with VirtualMcu(seed=15, flash=tmp_path / "flash") as mcu, RunningBridge(mcu.path, motion_timeout=0) as rb:
        await rb.wait_connected()
        # save_pid also needs a telemetry frame since the connect (the boot rule, tested below).
        await until(lambda: rb.bridge.link.telemetry_since_connect, 5, "telemetry")
        n = len(mcu.commands)
        ok, _ = await rb.call("motor", {"motor": 0, "velocity": 2.0})
        assert ok
        ok, err = await rb.call("save_pid")
        assert not ok and err["error"] == "invalid_request" and "moves" in err["message"]
        assert [c.name for c in await via_bridge(rb, mcu, n)] == ["motor"]  # the motor command only: no save_pid
        ok, _ = await rb.call("motor", {"motor": 0, "velocity": 0.0})
        ok, err = await rb.call("save_pid")
        assert ok, err
        # The MCU is writing flash for ~1 s: a get right now still gets its
        # answer (it waits for the write instead of spending its 3 attempts).
        ok, pid = await rb.call("get_pid")
        assert ok and pid["pid_speed"] == [2.0, 5.0, 10.0]
        assert mcu.flash_writes == 1


async def test_save_pid_is_refused_while_the_2026_02_firmware_boots(tmp_path):
    async with VirtualMcu(revision="2026-02", boot_delay=1.5, seed=16, flash=tmp_path / "flash") as mcu:
        async with RunningBridge(mcu.path, motion_timeout=0, silence_timeout=1.0) as rb:
            await until(lambda: rb.bridge.link.connected, 5)
            ok, err = await rb.call("save_pid")
            assert not ok and err["error"] == "invalid_request" and "booting" in err["message"], err
            await until(lambda: rb.bridge.link.telemetry_since_connect, 5, "telemetry after boot")
            # silence_timeout 1 s did not reopen the port during the 1.5 s boot.
            assert rb.bridge.link.connects == 1
            ok, _ = await rb.call("save_pid")
            assert ok
            saved = time.monotonic()
            await until(lambda: mcu.flash_writes == 1, 3)
            # Telemetry again, well after the ~1 s flash write (past the 1 s
            # silence timeout it would have tripped) and on the same link.
            await until(lambda: (rb.bridge.link.last_frame_time or 0) > saved + 2.0, 10, "telemetry after the flash write")
            assert rb.bridge.link.connects == 1, "the silence timeout fired during the flash write"


# --- the stop itself: written even when nobody waits for it any more ---------------------


async def test_the_shutdown_stop_is_written_even_after_its_wait_gave_up():
    master, slave, path = raw_pty()
    try:
        os.set_blocking(slave, False)
        link = SerialLink(path, on_frames=lambda f, t: None, write_timeout=30.0)
        router = CommandRouter(link.send, close_motion=link.close_motion, motion_timeout=0,
                               is_connected=lambda: link.connected)
        task = asyncio.create_task(link.run())
        await until(lambda: link.connected, 5)
        await fill_pty(slave)  # a port that takes no more bytes (a wedged USB endpoint)
        moving = [asyncio.create_task(router.execute(Motor(motor=1, velocity=float(v)))) for v in (1, 2, 3)]
        # The first one is being written (waiting for the full pty), the others queue behind it.
        await until(lambda: not link._protocol.drained.is_set() and len(link._queue) == 2, 5, "one written, two queued")
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(router.stop_robot(), 0.3)  # the caller gives up
        received, dec = [], CommandDecoder()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and not (received and is_stop(received[-1])):
            with contextlib.suppress(BlockingIOError):
                received += dec.feed(os.read(master, 65536))
            await asyncio.sleep(0.01)
        # The first moving command was already being written; the queued ones
        # were dropped at close; the stop came last although nobody waited.
        assert [c for c in received if isinstance(c, (Motor, InverseKinematics))] == [
            Motor(motor=1, velocity=1.0), InverseKinematics(x=0, y=0, rotation=0),
        ]
        codes = []
        for m in moving:
            try:
                await m
                codes.append("ok")
            except RequestError as e:
                codes.append(e.code)
        assert codes == ["ok", "shutting_down", "shutting_down"]
        await link.close()
        await asyncio.wait_for(task, 5)
    finally:
        os.close(master)
        os.close(slave)


async def test_shutdown_with_the_link_down_waits_for_the_reconnect_and_its_stop(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=17) as mcu:
        rb = RunningBridge(link, motion_timeout=0)
        async with rb:
            await rb.wait_connected()
            await rb.call("inverse_kinematics", {"x": 0.2, "y": 0, "rotation": 0})
            mcu.unplug()
            await until(lambda: not rb.bridge.link.connected, 5)
            n = len(mcu.commands)
            rb.stop.set()  # shut down while the MCU is away...
            await until(lambda: rb.bridge.router.closing, 5, "the shutdown under way")
            await mcu.replug()  # ...and it comes back before the bridge gives up
        end = await written_so_far(mcu)
        after = [c for _, c in mcu.commands[n:end]]
        assert after and is_stop(after[0]) and is_stop(after[-1]), after  # the reconnect's stop, and the last word


async def test_a_peer_whose_connect_endpoint_is_down_says_so_and_recovers(caplog):
    rport = free_port()
    async with VirtualMcu(seed=18) as mcu, RunningBridge(mcu.path, zenoh__connect=[endpoint(rport)]) as rb:
        assert rb.bridge.status().zenoh_connected is False
        assert "no Zenoh link to" in caplog.text
        router = await _router(rport)
        try:
            await until(lambda: rb.bridge.status().zenoh_connected, 15, "zenoh_connected")
        finally:
            await asyncio.to_thread(router.close)
        await until(lambda: not rb.bridge.status().zenoh_connected, 15, "link lost")
        assert "lost every Zenoh router/peer link" in caplog.text


class _Sample:
    """What Ros2Adapter reads of a zenoh.Sample (a Sample cannot be made by hand)."""

    class _Bytes:
        def __init__(self, b: bytes) -> None:
            self._b = b

        def to_bytes(self) -> bytes:
            return self._b

    def __init__(self, key: str, payload: bytes, attachment: bytes) -> None:
        self.key_expr, self.payload, self.attachment = key, self._Bytes(payload), self._Bytes(attachment)


@contextlib.asynccontextmanager
async def _ros_adapter_on_a_full_port():
    """A Ros2Adapter on a real Zenoh session, over a real CommandRouter and
    SerialLink on a raw pty that takes no more bytes (a port backing up):
    (adapter, router, link, master, sample), `sample(topic, type, msg)` a
    sample as Zenoh would hand the adapter's handler for that topic."""
    import ros2_peer as rp

    from mcu_bridge.common.config import Ros2Options
    from mcu_bridge.common.session import zenoh_config
    from mcu_bridge.ros2.adapter import Ros2Adapter
    from mcu_bridge.ros2.attachment import encode_attachment

    master, slave, path = raw_pty()
    session = await asyncio.to_thread(zenoh.open, zenoh_config(
        mode="peer", connect=[], listen=[endpoint(free_port())], multicast_scouting=False))
    link = SerialLink(path, on_frames=lambda f, t: None, write_timeout=5.0)
    router = CommandRouter(link.send, submit=link.submit, close_motion=link.close_motion, motion_timeout=0.5,
                           is_connected=lambda: link.connected)
    task = asyncio.create_task(link.run())
    adapter = Ros2Adapter(session, Ros2Options(enabled=True), router, loop=asyncio.get_running_loop())

    def sample(topic: str, type_name: str, msg) -> _Sample:
        key = next(str(s.key_expr) for s in adapter._subscribers if f"/{topic}/" in str(s.key_expr))
        return _Sample(key.replace("*", "x"), rp.cdr(type_name, msg), encode_attachment(1, time.time_ns(), bytes(range(1, 17))))

    try:
        await until(lambda: link.connected, 5)
        os.set_blocking(slave, False)
        await fill_pty(slave)
        yield adapter, router, link, master, sample
    finally:
        await adapter.close()
        await link.close()
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
        await asyncio.to_thread(session.close)
        os.close(master)
        os.close(slave)


async def _read_commands(master: int, until_done, timeout: float = 5.0) -> list:
    """The commands the pty's far end gets, until `until_done()` and the
    port is read dry."""
    received, dec = [], CommandDecoder()
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            received += dec.feed(os.read(master, 65536))
        except BlockingIOError:
            if until_done():
                return received
            await asyncio.sleep(0.01)
    raise AssertionError(f"not done within {timeout} s: {received}")


@pytest.mark.parametrize("last", [0.4, 0.0])
async def test_a_ros_twist_that_waited_behind_a_slow_write_is_dropped_not_written(last):
    """cmd_vel keeps the newest Twist while one is written. If that write
    is slow (a port backing up), the Twist waiting behind it is older than
    motion_timeout when its turn comes: dropped, as the native path drops
    a stale command, instead of moving the robot after its source went
    quiet. A stop that waited as long is written all the same."""
    import ros2_peer as rp

    async with _ros_adapter_on_a_full_port() as (adapter, router, link, master, sample):
        def twist(x: float):
            return sample("cmd_vel", "geometry_msgs/msg/Twist", rp.twist(x, 0.0, 0.0))

        adapter._on_cmd_vel(twist(0.3))
        await until(lambda: not link._protocol.drained.is_set(), 5, "the first Twist waits for the port")
        adapter._on_cmd_vel(twist(last))  # the last one; then the controller goes quiet
        await asyncio.sleep(0.7)  # (the port backs up past motion_timeout: the condition under test)
        received = await _read_commands(master, lambda: "cmd_vel" not in adapter._drainers)
        xs = [round(c.x, 3) for c in received if isinstance(c, InverseKinematics)]  # (float32 on the wire)
        expected = ([0.3], 1) if last else ([0.3, 0.0], 0)
        assert (xs, router.motion_refused) == expected


async def test_a_flood_of_ros_estops_is_one_write_in_flight_and_the_last_word_wins():
    """std_msgs/Bool on the e-stop topic, 200 of them while the port backs
    up: one in flight and the newest waiting, not a task and a queued write
    each; the MCU ends with the last one asked for (an engage)."""
    import ros2_peer as rp

    async with _ros_adapter_on_a_full_port() as (adapter, router, link, master, sample):
        Bool = rp.typestore().types["std_msgs/msg/Bool"]
        adapter._on_estop(sample("software_emergency_stop", "std_msgs/msg/Bool", Bool(data=False)))
        await until(lambda: not link._protocol.drained.is_set(), 5, "the first one waits for the port")
        for i in range(1, 200):
            adapter._on_estop(sample("software_emergency_stop", "std_msgs/msg/Bool", Bool(data=i % 2 == 1)))
            await asyncio.sleep(0)
            assert len(adapter._tasks) <= 1 and len(link._queue) <= 1
        received = await _read_commands(master, lambda: "estop" not in adapter._drainers)
        stops = [c.enabled for c in received if isinstance(c, SoftwareEmergencyStop)]
        assert stops == [False, True], stops  # the first, then the newest


@pytest.mark.parametrize("waited", [0.4, None])
async def test_a_command_that_waited_before_the_router_is_stale_from_when_it_came(waited):
    """A ROS Twist may wait in its topic's queue before the router gets it
    (`since`): in the link's queue it is then stale motion_timeout after it
    came, not after it reached the router. One queued 0.4 s old behind a
    write that takes 0.3 s more is dropped; the same one fresh is written."""
    async with running_link(write_timeout=5.0) as (link, master, slave):
        router = CommandRouter(link.send, submit=link.submit, close_motion=link.close_motion, motion_timeout=0.5,
                               is_connected=lambda: link.connected)
        os.set_blocking(slave, False)
        await fill_pty(slave)
        first = asyncio.create_task(router.execute(Motor(motor=1, velocity=1.0)))  # in flight, waiting for the port
        await until(lambda: not link._protocol.drained.is_set(), 5, "the first write waits for the port")
        since = None if waited is None else time.monotonic() - waited
        twist = asyncio.create_task(router.execute(InverseKinematics(x=0.4, y=0.0, rotation=0.0), since=since))
        await until(lambda: len(link._queue) == 1, 5, "the Twist queued behind it")
        await asyncio.sleep(0.3)  # (the port stays full: the condition under test)
        received = await _read_commands(master, lambda: first.done() and twist.done())
        await first
        if waited is None:
            await twist
            assert any(isinstance(c, InverseKinematics) for c in received)
        else:
            with pytest.raises(RequestError, match="stale"):
                await twist
            assert not any(isinstance(c, InverseKinematics) for c in received)
