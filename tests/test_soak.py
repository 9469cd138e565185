"""Soak: the real daemon at 100 Hz for minutes, nothing lost, memory flat.

Opt-in (not in the default run): MCUB_SOAK=1 python -m pytest -s tests/test_soak.py
Length: MCUB_SOAK_SECONDS (default 600)."""

from __future__ import annotations

import asyncio
import json
import os
import time

import pytest
from harness import query
from procs import Daemon

from mcu_bridge.sim import VirtualMcu
from mcu_bridge.zenoh_async import Subscription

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


async def test_soak(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=41, sequence_mode=True) as mcu, Daemon("--motion-timeout", "0", port=link) as d:
        await d.connect()
        await d.wait_state("connected")
        await asyncio.sleep(2.0)  # warm up: imports, first allocations
        seen = 0
        gaps = 0
        dups = 0
        last = None
        rss = []
        t0 = time.monotonic()
        ticks0 = cpu_ticks(d.proc.pid)
        next_sample = t0
        with Subscription(d.session, f"{d.prefix}/data", maxlen=100_000) as sub:
            while time.monotonic() - t0 < SECONDS:
                sample = await sub.next(5)
                seq = json.loads(sample.payload.to_bytes())["response_time"]
                if last is not None:
                    if seq == last + 1:
                        pass
                    elif seq <= last:
                        dups += 1
                    else:
                        gaps += seq - last - 1
                last = seq
                seen += 1
                if time.monotonic() >= next_sample:
                    rss.append(rss_kb(d.proc.pid))
                    next_sample += 10.0
        elapsed = time.monotonic() - t0
        cpu = (cpu_ticks(d.proc.pid) - ticks0) / os.sysconf("SC_CLK_TCK") / elapsed * 100
        ok, status = await query(d.session, f"{d.prefix}/status")
    figures = {
        "seconds": round(elapsed, 1),
        "frames_received": seen,
        "frames_lost": gaps,
        "duplicates": dups,
        "rate_hz": round(seen / elapsed, 2),
        "cpu_percent_of_one_core": round(cpu, 2),
        "rss_kb_first": rss[0],
        "rss_kb_last": rss[-1],
        "rss_kb_max": max(rss),
        "bytes_discarded": status["bytes_discarded"],
        "reconnects": status["reconnects"],
        "sim_frames_dropped": mcu.frames_dropped,
    }
    print("\nSOAK " + json.dumps(figures))
    assert gaps == 0 and dups == 0
    assert status["reconnects"] == 0
    # Flat memory: after warm-up RSS may settle but must not keep growing.
    assert max(rss) - rss[0] < 8_000, rss
