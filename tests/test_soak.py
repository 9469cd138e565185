"""Soak: the real daemon at 100 Hz for minutes, nothing lost, memory flat.

`test_soak` streams telemetry only. `test_soak_under_commands` adds what a
robot in use sends all day: a teleop-like stream of inverse_kinematics, each
50 ms after the previous reply (about 19 Hz), with a pause longer than the
motion timeout every 30 s (so the watchdog stops the robot and is re-armed,
again and again), a get_pid every 2 s and a status query every 10 s; every
command must be answered and reach the MCU, the watchdog must stop the
robot once in every gap between drive commands longer than the motion
timeout (each pause is one) and after the last, and tasks, file descriptors
and memory must stay flat (sampled every 10 s).

Opt-in (not in the default run): MCUB_SOAK=1 python -m pytest -s tests/test_soak.py
Length: MCUB_SOAK_SECONDS (default 600)."""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
import os
import time

import pytest
from harness import query
from procs import Daemon

from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.sim import VirtualMcu

SECONDS = float(os.environ.get("MCUB_SOAK_SECONDS", "600"))

pytestmark = [
    pytest.mark.soak,
    pytest.mark.skipif(os.environ.get("MCUB_SOAK") != "1", reason="opt-in: set MCUB_SOAK=1"),
    pytest.mark.timeout(SECONDS + 120),
]


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


def cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])  # utime + stime


async def _stream(d: Daemon, seconds: float) -> dict:
    """Follow <p>/data for `seconds`: frames seen, lost and duplicated (the
    simulator's sequence numbers), daemon CPU, RSS every 10 s."""
    seen = gaps = dups = 0
    last = None
    rss = []
    t0 = time.monotonic()
    ticks0 = cpu_ticks(d.proc.pid)
    next_sample = t0
    with Subscription(d.session, f"{d.prefix}/data", maxlen=100_000) as sub:
        while time.monotonic() - t0 < seconds:
            sample = await sub.next(5)
            seq = json.loads(sample.payload.to_bytes())["response_time"]
            if last is not None:
                if seq <= last:
                    dups += 1
                elif seq > last + 1:
                    gaps += seq - last - 1
            last = seq
            seen += 1
            if time.monotonic() >= next_sample:
                rss.append(rss_kb(d.proc.pid))
                next_sample += 10.0
    elapsed = time.monotonic() - t0
    cpu = (cpu_ticks(d.proc.pid) - ticks0) / os.sysconf("SC_CLK_TCK") / elapsed * 100
    return {
        "seconds": round(elapsed, 1),
        "frames_received": seen,
        "frames_lost": gaps,
        "duplicates": dups,
        "rate_hz": round(seen / elapsed, 2),
        "cpu_percent_of_one_core": round(cpu, 2),
        "rss_kb_first": rss[0],
        "rss_kb_last": rss[-1],
        "rss_kb_max": max(rss),
        "rss": rss,
    }


def _check_stream(figures: dict, status: dict, mcu: VirtualMcu) -> None:
    rss = figures.pop("rss")
    figures.update(
        bytes_discarded=status["bytes_discarded"], reconnects=status["reconnects"], sim_frames_dropped=mcu.frames_dropped
    )
    print("\nSOAK " + json.dumps(figures))
    assert figures["frames_lost"] == 0 and figures["duplicates"] == 0
    assert status["reconnects"] == 0
    # Flat memory: after warm-up RSS may settle but must not keep growing.
    assert max(rss) - rss[0] < 8_000, rss


async def test_soak(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=41, sequence_mode=True) as mcu, Daemon("--motion-timeout", "0", port=link) as d:
        await d.connect()
        await d.wait_state("connected")
        await asyncio.sleep(2.0)  # warm up: imports, first allocations
        figures = await _stream(d, SECONDS)
        ok, status = await query(d.session, f"{d.prefix}/status")
    _check_stream(figures, status, mcu)


MOTION_TIMEOUT = 0.5
PAUSE_EVERY = 30.0  # seconds of driving between two pauses
PAUSE = 1.2  # > MOTION_TIMEOUT: the watchdog must stop the robot in each
JITTER = 0.15  # how far the test's send times may be from the daemon's writes


async def _operate(d: Daemon, stop: asyncio.Event) -> dict:
    """What an operator's tools send while the robot is in use; every query
    must be answered ok (a failure is kept, not raised, so the stream check
    still reports)."""
    n = {"inverse_kinematics": 0, "get_pid": 0, "status": 0, "pauses": 0}
    failures: list = []
    samples: list[tuple[int, int]] = []  # (tasks, open_fds) of each status
    drive_at: list[float] = []  # when each drive command was sent
    t0 = time.monotonic()
    next_pause = t0 + PAUSE_EVERY
    next_get = t0
    next_status = t0

    async def ask(selector: str, payload=None) -> dict | None:
        try:
            ok, body = await query(d.session, selector, payload, timeout=5.0)
        except (AssertionError, ValueError) as e:  # no reply, or no JSON
            failures.append((selector, repr(e)))
            return None
        if not ok:
            failures.append((selector, body))
            return None
        return body

    while not stop.is_set():
        now = time.monotonic()
        if now >= next_pause:
            try:
                await asyncio.wait_for(stop.wait(), PAUSE)
            except asyncio.TimeoutError:
                n["pauses"] += 1  # only a whole pause: one cut short by the end is the final gap
            next_pause = time.monotonic() + PAUSE_EVERY
            continue
        t = now - t0
        move = {"x": round(0.2 * math.sin(t / 3), 4), "y": round(0.1 * math.cos(t / 5), 4), "rotation": round(0.3 * math.sin(t / 7), 4)}
        drive_at.append(time.monotonic())
        if await ask(f"{d.prefix}/cmd/inverse_kinematics", move) is not None:
            n["inverse_kinematics"] += 1
        if now >= next_get:
            if await ask(f"{d.prefix}/cmd/get_pid") is not None:
                n["get_pid"] += 1
            next_get += 2.0
        if now >= next_status:
            if (st := await ask(f"{d.prefix}/status")) is not None:
                n["status"] += 1
                samples.append((st["tasks"], st["open_fds"]))
            next_status += 10.0
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(stop.wait(), 0.05)  # 20 Hz, as a teleop sends
    return {"sent_ok": n, "failures": failures, "samples": samples, "drive_at": drive_at}


async def test_soak_under_commands(tmp_path):
    link = tmp_path / "tty"
    written = collections.Counter()
    async with VirtualMcu(link=link, seed=43, sequence_mode=True) as mcu, Daemon(
        "--motion-timeout", str(MOTION_TIMEOUT), port=link
    ) as d:
        mcu.on_command.append(lambda cmd: written.update([cmd.name]))
        await d.connect()
        await d.wait_state("connected")
        await asyncio.sleep(2.0)  # warm up: imports, first allocations
        ok, first = await query(d.session, f"{d.prefix}/status")
        stop = asyncio.Event()
        operator = asyncio.create_task(_operate(d, stop))
        try:
            figures = await _stream(d, SECONDS)
        finally:
            stop.set()
            ops = await asyncio.wait_for(operator, 30)
        await asyncio.sleep(MOTION_TIMEOUT + 0.5)  # the last command's watchdog stop
        ok, status = await query(d.session, f"{d.prefix}/status")
        # Nothing is left counted as on its way to the port: save_pid, refused
        # while a moving command is in flight, is taken now the robot stopped.
        saved, body = await query(d.session, f"{d.prefix}/cmd/save_pid")
        await asyncio.sleep(0.2)
    sent = ops["sent_ok"]
    figures.update(
        commands_sent_ok=sent,
        commands_written=dict(written),
        watchdog_stops=status["watchdog_stops"],
        drive_gaps_over_timeout=sum(b - a > MOTION_TIMEOUT for a, b in zip(ops["drive_at"], ops["drive_at"][1:])),
        tasks=[first["tasks"], max(t for t, _ in ops["samples"]), status["tasks"]],
        open_fds=[first["open_fds"], max(f for _, f in ops["samples"]), status["open_fds"]],
        query_failures=len(ops["failures"]),
    )
    _check_stream(figures, status, mcu)
    assert ops["failures"] == [], ops["failures"][:10]
    assert saved, body
    assert written["save_pid"] == 1
    # One stop per gap between two drive commands longer than the motion
    # timeout (every whole pause is one; on a loaded machine a slow reply can
    # make another), and one after the last command. Gaps within JITTER of
    # the timeout may go either way: the daemon times from the write, this
    # test from the send.
    gaps = [b - a for a, b in zip(ops["drive_at"], ops["drive_at"][1:])]
    surely = sum(g > MOTION_TIMEOUT + JITTER for g in gaps)
    maybe = sum(g > MOTION_TIMEOUT - JITTER for g in gaps)
    assert surely >= sent["pauses"], (surely, sent)
    assert surely + 1 <= status["watchdog_stops"] <= maybe + 1, (status["watchdog_stops"], surely, maybe, sent)
    # Every answered drive command reached the MCU, and so did each stop:
    # the connect stop, the watchdog's.
    assert written["inverse_kinematics"] == sent["inverse_kinematics"] + status["watchdog_stops"] + 1
    assert written["get_pid"] == sent["get_pid"]
    assert status["motion_refused"] == 0 and status["queries_busy"] == 0 and status["replies_dropped"] == 0
    # Tasks and descriptors do not pile up with commands served: not at any
    # status sample during the run, nor at the end.
    assert ops["samples"], "no status sample during the run"
    for tasks, fds in [*ops["samples"], (status["tasks"], status["open_fds"])]:
        assert tasks <= first["tasks"] + 2 and fds <= first["open_fds"] + 2, (first, ops["samples"], status)
