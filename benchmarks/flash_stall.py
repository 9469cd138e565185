"""The save_pid (R) flash-write stall, measured on the simulator.

    python benchmarks/flash_stall.py [--repeats N] [--out FILE]

The firmware erases and programs its flash inside the USB interrupt: for
about 1 s (the STM32F411's typical 128 KB sector erase; 2 s worst case) it
sends nothing, reads nothing and its PID does not run. This script measures
what a host sees of that on the virtual MCU, for both revisions, with the
simulator's default `flash_write_time`:

1. On the pty: the largest gap between McuData frames around an R, how long
   a command written right after the R waits before the MCU takes it, and
   the response_time of the first frame after the gap.
2. Through a real bridge in this process (Zenoh on tcp/127.0.0.1, scouting
   off): how long the save_pid call takes, the largest gap on the data key,
   whether a get_pid sent right after save_pid answers with the bridge's
   default retries (get_attempts x get_interval), and whether the motion
   watchdog's stop (motion_timeout 0.5 s) reaches the MCU before the stall
   ends.

It prints a table and one JSON line, and writes them to --out
(default benchmarks/FLASH_STALL.md).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import sys
import time
import tty
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests"))  # harness: RunningBridge on loopback

from harness import RunningBridge  # noqa: E402

from mcu_bridge.protocol import FrameDecoder, InverseKinematics, McuData, encode_command  # noqa: E402
from mcu_bridge.sim import VirtualMcu  # noqa: E402
from mcu_bridge.sim.firmware import FLASH_WRITE_TIME  # noqa: E402


class Reader:
    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = FrameDecoder()
        self.frames: list[tuple[float, object]] = []
        asyncio.get_running_loop().add_reader(self.fd, self._readable)

    def _readable(self) -> None:
        try:
            data = os.read(self.fd, 65536)
        except BlockingIOError:
            return
        now = time.monotonic()
        self.frames.extend((now, f) for f in self.decoder.feed(data))

    def close(self) -> None:
        asyncio.get_running_loop().remove_reader(self.fd)
        os.close(self.fd)


async def pty_measure(revision: str, repeats: int) -> dict:
    gaps, waits, first_rt = [], [], []
    async with VirtualMcu(revision=revision, boot_delay=0, noise=False) as mcu:
        r = Reader(mcu.path)
        try:
            os.write(r.fd, encode_command("inverse_kinematics", {"x": 0.2, "y": 0, "rotation": 0}))
            await asyncio.sleep(0.5)
            for _ in range(repeats):
                start = len(r.frames)
                os.write(r.fd, encode_command("save_pid"))
                await mcu.wait_for_command(lambda c: c.code == b"R", timeout=5)
                t_r = mcu.commands[-1][0]
                os.write(r.fd, encode_command("reset_transform"))
                await mcu.wait_for_command(lambda c: c.code == b"T", timeout=5)
                waits.append(mcu.commands[-1][0] - t_r)
                await asyncio.sleep(0.3)
                data = [(t, f) for t, f in r.frames[max(0, start - 1):] if isinstance(f, McuData)]
                k = max(range(1, len(data)), key=lambda i: data[i][0] - data[i - 1][0])
                gaps.append(data[k][0] - data[k - 1][0])
                first_rt.append(data[k][1].response_time)
        finally:
            r.close()
    return {
        "revision": revision,
        "flash_write_time_s": FLASH_WRITE_TIME[revision],
        "frame_gap_s": {"median": statistics.median(gaps), "max": max(gaps)},
        "command_wait_s": {"median": statistics.median(waits), "max": max(waits)},
        "first_response_time_ms": first_rt,
    }


async def bridge_measure(revision: str) -> dict:
    async with VirtualMcu(revision=revision, boot_delay=0, noise=False) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected(10)
        ok, _ = await rb.call("inverse_kinematics", {"x": 0.2, "y": 0, "rotation": 0})
        assert ok
        arrivals: list[float] = []
        with rb.subscribe("data") as sub:
            for _ in range(20):
                await sub.next(2)
            t0 = time.monotonic()
            save = asyncio.ensure_future(rb.call("save_pid", timeout=10))
            await asyncio.sleep(0.02)
            get = asyncio.ensure_future(rb.call("get_pid", timeout=10))
            saved = await save
            t_saved = time.monotonic() - t0
            got_ok, got = await get
            t_got = time.monotonic() - t0
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                try:
                    await sub.next(0.5)
                    arrivals.append(time.monotonic())
                except Exception:
                    pass
        # the motion watchdog's stop: the last IK was > 0.5 s ago by now
        stop_at = next((t for t, c in mcu.commands if isinstance(c, InverseKinematics) and c.x == 0 and c.y == 0), None)
    gap = max((b - a for a, b in zip([t0, *arrivals], arrivals)), default=None)
    return {
        "revision": revision,
        "save_pid_call_s": round(t_saved, 3),
        "save_pid_ok": saved[0],
        "get_pid_after_save": "ok" if got_ok else got.get("error"),
        "get_pid_after_save_s": round(t_got, 3),
        "data_gap_s": round(gap, 3) if gap is not None else None,
        "watchdog_stop_after_save_s": round(stop_at - t0, 3) if stop_at else None,
    }


async def main(repeats: int) -> dict:
    out = {"pty": [], "bridge": []}
    for rev in ("2025-11", "2026-02"):
        out["pty"].append(await pty_measure(rev, repeats))
        out["bridge"].append(await bridge_measure(rev))
    return out


def render(r: dict) -> str:
    lines = ["# save_pid (R) flash-write stall on the simulator", "",
             f"`python benchmarks/flash_stall.py` run {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.", "",
             "| revision | flash_write_time | frame gap median / max | command wait median / max | first response_time (ms) |",
             "|---|---|---|---|---|"]
    for p in r["pty"]:
        lines.append(f"| {p['revision']} | {p['flash_write_time_s']:.4f} s | {p['frame_gap_s']['median']:.3f} / {p['frame_gap_s']['max']:.3f} s "
                     f"| {p['command_wait_s']['median']:.3f} / {p['command_wait_s']['max']:.3f} s | {p['first_response_time_ms']} |")
    lines += ["", "Through the bridge (default config: get_attempts 3, get_interval 0.25 s, motion_timeout 0.5 s):", "",
              "| revision | save_pid call | get_pid right after | data gap | watchdog stop reached the MCU |", "|---|---|---|---|---|"]
    for b in r["bridge"]:
        lines.append(f"| {b['revision']} | {b['save_pid_call_s']} s (ok={b['save_pid_ok']}) | {b['get_pid_after_save']} after {b['get_pid_after_save_s']} s "
                     f"| {b['data_gap_s']} s | {b['watchdog_stop_after_save_s']} s after save_pid |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default=str(HERE / "FLASH_STALL.md"))
    args = ap.parse_args()
    result = asyncio.run(main(args.repeats))
    text = render(result)
    print(text)
    Path(args.out).write_text(text + "\n```json\n" + json.dumps(result) + "\n```\n")
    print(json.dumps(result))
