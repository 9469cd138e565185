"""Faults, floods and bad input, with nothing lost. Every loop is bounded in
count and time; all traffic stays on loopback. Figures are printed (-s shows
them) and summarised in docs/RELIABILITY.md."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import random
import statistics
import sys
import threading
import time
import tty

import pytest
import zenoh
from harness import RunningBridge, endpoint, query, until, via_bridge, written_so_far
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from procs import Daemon, reap, spawn

from mcu_bridge.common.requests import RequestError, parse_request
from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.daemon import serial_link
from mcu_bridge.protocol import (
    COMMANDS,
    CommandDecoder,
    FrameDecoder,
    Motor,
    SetPid,
    encode_frame,
)
from mcu_bridge.sim import Faults, VirtualMcu
from mcu_bridge.sim.random_frames import random_data

pytestmark = pytest.mark.timeout(180)


def report(name: str, **figures) -> None:
    print(f"\nRELIABILITY {name}: " + json.dumps(figures))


def proc_fds(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


def proc_rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS")


# --- unplug / replug ------------------------------------------------------------

CYCLES = int(os.environ.get("MCUB_REPLUG_CYCLES", "50"))


async def test_unplug_replug_cycles_with_the_real_daemon(tmp_path):
    link = tmp_path / "lgdxrobot2"
    async with VirtualMcu(link=link, seed=21) as mcu, Daemon("--motion-timeout", "0", port=link) as d:
        await d.connect()
        await d.wait_state("connected")
        # Let the post-connect serial number request settle.
        await until(lambda: mcu.commands and mcu.commands[-1][1].name == "get_serial_number", 5)
        ok, st0 = await query(d.session, f"{d.prefix}/status")
        fds_before, tasks_before = proc_fds(d.proc.pid), st0["tasks"]
        times = []
        with Subscription(d.session, f"{d.prefix}/data", maxlen=50) as data, Subscription(
            d.session, f"{d.prefix}/connected", liveliness=True
        ) as tokens:
            while (await tokens.next(5)).kind != zenoh.SampleKind.PUT:
                pass
            for cycle in range(CYCLES):
                mcu.unplug()
                while (await tokens.next(5)).kind != zenoh.SampleKind.DELETE:
                    pass
                ok, err = await query(d.session, f"{d.prefix}/cmd/reset_transform")
                assert not ok and err["error"] == "not_connected"
                data._items.clear()  # unplugged: nothing newer can be queued
                await mcu.replug()
                t0 = time.monotonic()
                await data.next(5)  # the first frame published from the new link
                times.append(time.monotonic() - t0)
                while (await tokens.next(5)).kind != zenoh.SampleKind.PUT:
                    pass
        # The last cycle's after-connect work ends a moment after its token:
        # wait (boundedly) for the counts to come back; a leak never does.
        settled = {}

        async def back_to_start() -> bool:
            ok, settled["status"] = await query(d.session, f"{d.prefix}/status")
            settled["fds"] = proc_fds(d.proc.pid)
            return settled["fds"] <= fds_before and settled["status"]["tasks"] <= tasks_before

        deadline = time.monotonic() + 5
        while not await back_to_start() and time.monotonic() < deadline:
            await asyncio.sleep(0.1)
        st1, fds_after = settled["status"], settled["fds"]
        assert st1["state"] == "connected"
        assert st1["reconnects"] == CYCLES
        assert d.proc.returncode is None
        assert fds_after <= fds_before, (fds_before, fds_after)
        assert st1["tasks"] <= tasks_before, (tasks_before, st1["tasks"])
        report(
            "unplug_replug",
            cycles=CYCLES,
            mean_s=round(statistics.mean(times), 3),
            max_s=round(max(times), 3),
            fds_before=fds_before,
            fds_after=fds_after,
            tasks_before=tasks_before,
            tasks_after=st1["tasks"],
        )


# --- a device that stops talking -----------------------------------------------


async def test_silence_timeout_reopens_the_port():
    async with VirtualMcu(seed=22) as mcu, RunningBridge(mcu.path, silence_timeout=0.5) as rb:
        await rb.wait_connected()
        # Telemetry first: before any McuData the link allows a 7 s boot.
        await until(lambda: rb.bridge.link.telemetry_since_connect, 5)
        mcu.faults.stalled = True
        await until(lambda: rb.bridge.link.reconnects >= 1, 10)
        assert "no frame" in (rb.bridge.link.last_error or "") or rb.bridge.link.connected
        mcu.faults.stalled = False
        await rb.wait_connected()
        with rb.subscribe("data") as sub:
            await sub.next(3)


# --- garbage and truncation at full speed ---------------------------------------


def _data_frame(seq: int, rng: random.Random) -> bytes:
    return encode_frame(random_data(rng, seq))


class _HeldWatch(FrameDecoder):
    """A decoder that notes the most bytes it held back between feeds. It is
    read after each feed, on the reader thread that feeds it: read from the
    loop instead, `buffered` can catch a chunk half parsed (4095 was seen)."""

    __slots__ = ("max_held",)

    def __init__(self) -> None:
        super().__init__()
        self.max_held = 0

    def feed(self, data) -> list:
        frames = super().feed(data)
        self.max_held = max(self.max_held, self.buffered)
        return frames


async def test_garbage_flood_every_frame_published_once_in_order(monkeypatch):
    monkeypatch.setattr(serial_link, "FrameDecoder", _HeldWatch)
    rng = random.Random(23)
    frames = 8000
    stream = bytearray()
    garbage_bytes = 0
    for seq in range(frames):
        roll = rng.random()
        if roll < 0.3:  # random garbage
            g = rng.randbytes(rng.randrange(1, 1200))
        elif roll < 0.4:  # a truncated frame
            g = _data_frame(10**9 + seq, rng)[: rng.randrange(3, 115)]
        elif roll < 0.45:  # header bytes and a bogus type
            g = b"\xaa\x55" + bytes([rng.choice(b"DSPGZ\x00")]) + rng.randbytes(rng.randrange(0, 20))
        else:
            g = b""
        garbage_bytes += len(g)
        stream += g + _data_frame(seq, rng)
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    received: list[int] = []
    try:
        # "block": this test is about the decoder, so Zenoh must not drop samples
        # when the burst outruns this in-process subscriber (the production
        # default "drop" keeps a slow subscriber from stalling the stream).
        async with RunningBridge(path, motion_timeout=0, data_congestion="block") as rb:
            with rb.subscribe("data", maxlen=frames + 10) as sub:
                await until(lambda: rb.bridge.link.connected, 5)
                # The subscription reaches the bridge some time after it is
                # declared, and a frame published before is not for it: a
                # marker frame, written until one arrives, says it has.
                marker = 0xFFFFFFFF
                while True:
                    os.write(master, _data_frame(marker, rng))
                    with contextlib.suppress(asyncio.TimeoutError):
                        await sub.next(0.2)
                        break

                def writer():
                    view = memoryview(bytes(stream))
                    for i in range(0, len(view), 4096):
                        os.write(master, view[i : i + 4096])

                t0 = time.monotonic()
                th = threading.Thread(target=writer, daemon=True)
                th.start()
                decoder = rb.bridge.link.decoder
                assert isinstance(decoder, _HeldWatch)
                while len(received) < frames:
                    try:
                        sample = await sub.next(5)
                    except asyncio.TimeoutError:
                        break
                    seq = json.loads(sample.payload.to_bytes())["response_time"]
                    if seq != marker:  # markers written before the first one arrived
                        received.append(seq)
                elapsed = time.monotonic() - t0
                th.join(5)
                max_buffered = decoder.max_held
                # Nothing lost, nothing twice, nothing out of order; bogus frames never published.
                assert received == list(range(frames))
                assert decoder.buffered < 188 and max_buffered < 188
                assert decoder.bytes_discarded >= garbage_bytes * 0.9
    finally:
        os.close(master)
        os.close(slave)
    report(
        "garbage_flood",
        frames=frames,
        garbage_bytes=garbage_bytes,
        stream_bytes=len(stream),
        seconds=round(elapsed, 2),
        max_decoder_buffer=max_buffered,
    )


async def test_simulator_garbage_and_split_writes_lose_nothing():
    faults = Faults(garbage_ratio=0.5, garbage_max=64, split_writes=True)
    async with VirtualMcu(seed=24, sequence_mode=True, faults=faults, rate_hz=200) as mcu, RunningBridge(
        mcu.path, motion_timeout=0, data_congestion="block"
    ) as rb:
        await rb.wait_connected()
        with rb.subscribe("data", maxlen=10000) as sub:
            seqs = []
            for _ in range(400):
                seqs.append(json.loads((await sub.next(3)).payload.to_bytes())["response_time"])
        # Consecutive, whatever the simulator interleaved, except for frames the
        # simulator itself never sent (its queue fills when this busy process
        # does not read for a moment, as a real MCU drops what USB can't take).
        assert all(b > a for a, b in zip(seqs, seqs[1:])), "out of order or twice"
        missing = sum(b - a - 1 for a, b in zip(seqs, seqs[1:]))
        assert missing <= mcu.frames_dropped, (missing, mcu.frames_dropped)
        assert rb.bridge.link.decoder.bytes_discarded > 0


# --- reply loss ---------------------------------------------------------------


async def test_half_the_replies_dropped_never_hangs_never_stale():
    async with VirtualMcu(seed=25, faults=Faults(drop_reply_ratio=0.5)) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        ok_count = timeouts = 0
        for i in range(40):
            gain = 1.0 + i / 64  # exactly representable: compare as equal
            ok, _ = await rb.call("set_pid", {"motor": i % 4, "level": 1, "p": gain, "i": 0, "d": 0})
            assert ok
            t0 = time.monotonic()
            ok, body = await rb.call("get_pid")
            assert time.monotonic() - t0 < 2.0
            if ok:
                ok_count += 1
                assert body["p"][1][i % 4] == gain, "a stale PID reply was returned"
            else:
                assert body["error"] == "timeout"
                timeouts += 1
        assert ok_count >= 25  # 1 - 0.5**3 = 87.5% expected
        report("reply_loss", gets=40, ok=ok_count, timeouts=timeouts, replies_dropped=mcu.replies_dropped)


# --- query floods -------------------------------------------------------------


def n_expected_writes(lanes: int, per_lane: int) -> int:
    """Writes the flood must cause at least: every motor/set_pid command."""
    return sum(1 for k in range(lanes) for j in range(per_lane) if (k + j) % 4 in (0, 1))


async def test_query_flood_every_query_answered_commands_in_order(monkeypatch):
    # Every write() system call on the bridge's serial fd, whichever layer
    # makes it (the transport writes directly, pyserial for a remainder).
    writes: list[bytes] = []
    serial_fds: set[int] = set()
    real_write = os.write

    def recording_write(fd, data):
        if fd in serial_fds:
            writes.append(bytes(data))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", recording_write)
    lanes, per_lane = 200, 10  # 2,000 queries, 200 in flight at once
    async with VirtualMcu(seed=26) as mcu, RunningBridge(mcu.path, motion_timeout=0) as rb:
        await rb.wait_connected()  # the post-connect request included
        start_cmds = len(mcu.commands)
        serial_fds.add(rb.bridge.link._transport.serial.fd)
        writes.clear()
        answered = {"ok": 0, "err": 0}

        async def lane(k: int):
            for j in range(per_lane):
                kind = (k + j) % 4
                if kind == 0:
                    ok, body = await rb.call("motor", {"motor": k % 4, "velocity": k + j / 16})
                elif kind == 1:
                    ok, body = await rb.call("set_pid", {"motor": k % 4, "level": j % 3, "p": k, "i": j, "d": 0})
                elif kind == 2:
                    ok, body = await rb.call("motor", {"motor": 7, "velocity": 1})  # invalid
                    assert not ok and body["error"] == "invalid_request"
                else:
                    ok, body = await rb.call("get_serial_number")
                answered["ok" if ok else "err"] += 1

        with rb.subscribe("data", maxlen=10000) as data:
            sent0 = mcu.frames_sent
            t0 = time.monotonic()
            await asyncio.wait_for(asyncio.gather(*(lane(k) for k in range(lanes))), 120)
            elapsed = time.monotonic() - t0
            sent = mcu.frames_sent - sent0
            # The last frames sent may still be in the pty or in flight (the
            # MCU, the bridge and this client share one busy event loop):
            # wait for them rather than guess how long that takes.
            with contextlib.suppress(AssertionError):
                await until(lambda: len(data._items) >= sent, 3)
            during = 0
            while True:
                try:
                    data._items.popleft()
                    during += 1
                except IndexError:
                    break
        total = lanes * per_lane
        assert answered["ok"] + answered["err"] == total
        end = await written_so_far(mcu)  # every command answered has reached the MCU
        cmds = [c for _, c in mcu.commands[start_cmds:end]]
        # One command per write, each a whole command.
        dec = CommandDecoder()
        assert len(writes) >= n_expected_writes(lanes, per_lane)
        for w in writes:
            assert len(dec.feed(w)) == 1, w.hex()
        # Per lane, the MCU saw the commands in the order the lane sent them.
        for k in range(lanes):
            mine = [c.velocity for c in cmds if isinstance(c, Motor) and int(c.velocity) == k and c.motor == k % 4]
            assert mine == sorted(mine)
        n_motion = sum(1 for c in cmds if isinstance(c, (Motor, SetPid)))
        assert n_motion == n_expected_writes(lanes, per_lane)
        # Telemetry kept flowing: what the MCU sent meanwhile was published (not
        # a rate: on a loaded machine the simulator itself may tick slower).
        assert during >= 0.95 * sent - 5, ("telemetry lost during the flood", during, sent)
        report(
            "query_flood",
            queries=total,
            concurrent=lanes,
            seconds=round(elapsed, 2),
            ok=answered["ok"],
            errors=answered["err"],
            writes=len(writes),
            data_samples_during=during,
            frames_sent_during=sent,
        )


# --- bad input over Zenoh -----------------------------------------------------

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=5) | st.dictionaries(st.text(max_size=8), children, max_size=5),
    max_leaves=20,
)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    name=st.sampled_from(sorted(COMMANDS)) | st.text(max_size=12),
    payload=st.none() | st.binary(max_size=200) | _json_values.map(lambda v: json.dumps(v).encode()),
    params=st.none() | st.dictionaries(st.text(max_size=10), st.text(max_size=20), max_size=5),
)
def test_fuzz_request_parser_only_valid_commands_or_invalid_request(name, payload, params):
    try:
        cmd = parse_request(name, payload, params)
    except RequestError as e:
        assert e.code == "invalid_request" and e.message
        return
    # Whatever got through encodes to bytes the MCU parses back to the same command.
    data = cmd.encode()
    (back,) = CommandDecoder().feed(data)
    assert back.name == name == cmd.name


async def test_bad_inputs_never_reach_the_mcu_and_the_daemon_keeps_going():
    rng = random.Random(27)
    bad = [
        b"\xff" * 10,
        b"\x00",
        b"null",
        b"true",
        b"3",
        b"[]",
        b'{"x":',
        b'{"x": NaN}',
        b'{"x": -Infinity, "y": 0, "rotation": 0}',
        b'{"x": 1e400, "y": 0, "rotation": 0}',
        b'{"x": 1234567890123456789012345678901234567890, "y": 0, "rotation": 0}',
        b'{"x": [], "y": 0, "rotation": 0}',
        b'{"x": {"a": 1}, "y": 0, "rotation": 0}',
        b'{"x": 0, "y": 0, "rotation": 0, "z": 0}',
        b'{"x": 0, "x": 0, "y": 0}',
        b"[" * 10000,
        b'{"a":' * 5000,
        b"x" * (1 << 20),
        b'{"x": "' + b"a" * (1 << 20) + b'"}',
    ] + [rng.randbytes(rng.randrange(1, 300)) for _ in range(60)]
    async with VirtualMcu(seed=27) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()  # the post-connect request included
        before = len(mcu.commands)
        for payload in bad:
            ok, err = await rb.call("inverse_kinematics", payload)
            assert not ok and err["error"] == "invalid_request" and err["message"], payload[:40]
        for sel in ["motor?motor=;velocity=1", "motor?motor=1", "motor?velocity=[", "nope", "get_pid?x=1"]:
            name, _, params = sel.partition("?")
            ok, err = await rb.call(name, None, params=params)
            assert not ok and err["error"] == "invalid_request"
        assert await via_bridge(rb, mcu, before) == []
        report("bad_input", payloads=len(bad), selectors=5, reached_mcu=0)


# --- slow and vanishing clients -------------------------------------------------


SLOW_SUBSCRIBER = """
import os, sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"client"')
conf.insert_json5("connect/endpoints", '["%s"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
sub = s.declare_subscriber("%s/data", lambda sample: time.sleep(1.0))
print("subscribed", flush=True)
sys.stdin.read()
os._exit(0)  # at once: a clean exit would sit through its backlog, a second per sample
"""


async def test_slow_subscriber_does_not_slow_others_or_grow_memory(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=28) as mcu, Daemon("--motion-timeout", "0", port=link) as d:
        await d.connect()
        await d.wait_state("connected")
        slow = await spawn(
            sys.executable, "-c", SLOW_SUBSCRIBER % (endpoint(d.zport), d.prefix), stdin=asyncio.subprocess.PIPE
        )
        try:
            assert (await asyncio.wait_for(slow.stdout.readline(), 15)).strip() == b"subscribed"
            await asyncio.sleep(1.0)
            rss0 = proc_rss_kb(d.proc.pid)
            with Subscription(d.session, f"{d.prefix}/data", maxlen=5000) as sub:
                await sub.next(3)
                sub._items.clear()
                sent0 = mcu.frames_sent
                t0 = time.monotonic()
                await asyncio.sleep(4.0)
                sent = mcu.frames_sent - sent0
                # The last of them may still be in flight: wait for them (boundedly)
                # rather than guess how long that takes.
                with contextlib.suppress(AssertionError):
                    await until(lambda: len(sub._items) >= sent, 3)
                n = len(sub._items)
                rate = n / (time.monotonic() - t0)
            rss1 = proc_rss_kb(d.proc.pid)
        finally:
            slow.stdin.close()
            assert await reap(slow) == 0, slow.log.tail()
        # The fast subscriber got what the MCU sent while the slow one lagged.
        assert n >= 0.97 * sent, (n, sent)
        assert rss1 - rss0 < 10_000, (rss0, rss1)
        report("slow_subscriber", received=n, sent=sent, rate_hz=round(rate, 1), rss_kb_before=rss0, rss_kb_after=rss1)


async def test_client_vanishing_mid_query_leaves_nothing_behind():
    async with VirtualMcu(seed=29, faults=Faults(drop_reply_ratio=1.0)) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        from harness import open_session

        for _ in range(5):
            s = await open_session(rb.zport)
            s.get(f"{rb.prefix}/cmd/get_pid", lambda reply: None, timeout=5)
            await asyncio.sleep(0.05)
            await asyncio.to_thread(s.close)
        await until(lambda: not rb.bridge.server._queries and not rb.bridge.router._pending, 5)
        assert not any(rb.bridge.router._waiters.values())
        ok, status = await query(rb.session, f"{rb.prefix}/status")
        assert ok and status["state"] == "connected"
