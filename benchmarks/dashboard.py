"""The dashboard's cost: CPU of the `mcu-bridge dashboard` process at 100 Hz
with one browser attached, and the page's frame rate in headless Chromium.

    python benchmarks/dashboard.py [--quick] [--seconds N] [--json FILE]

A real bridge (`mcu-bridge run --simulate --simulate-revision 2026-02`:
100 Hz telemetry from the built-in virtual MCU) and a real dashboard
process, both on free loopback ports. Baselines in the same run:

- CPU: the same dashboard process with no browser attached (it still
  decodes every 100 Hz sample into its plot buffers), measured just before.
- Frame rate: the same Chromium showing a blank page, measured just after.

CPU is utime+stime of the process (all threads) from /proc over the
window, as % of one core; Chromium's is the sum over its processes. Frame rate is requestAnimationFrame callbacks per
second in the page; plot redraws are the `rendered` events of one wheel
chart per second (the page redraws every chart 10 times a second).
Prints a table and a JSON line; writes the JSON to
benchmarks/dashboard-results.json (or --json FILE), which
`benchmarks/report.py` renders into docs/benchmarks.md. Needs the test extra and Debian's
chromium (as the tests: `pip install -e '.[test]'`, `apt-get install chromium`).
"""

from __future__ import annotations

import argparse
import asyncio
import datetime
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # one definition of the browser and the processes

from browser import Browser, Dashboard  # noqa: E402
from procs import Daemon  # noqa: E402

TARGET_CPU_PCT = 15.0
RESULTS = HERE / "dashboard-results.json"

COUNT_FRAMES_JS = """
(secs) => new Promise((resolve) => {
  const el = document.querySelector('[data-plot=wheel0]');
  const chart = el ? getElement(el).chart : null;
  let frames = 0, redraws = 0;
  const onRendered = () => { redraws += 1; };
  if (chart) chart.on('rendered', onRendered);
  const t0 = performance.now();
  const tick = (now) => {
    frames += 1;
    if (now - t0 < secs * 1000) requestAnimationFrame(tick);
    else {
      if (chart) chart.off('rendered', onRendered);
      const dt = (now - t0) / 1000;
      resolve({fps: frames / dt, redraws_per_s: redraws / dt, seconds: dt});
    }
  };
  requestAnimationFrame(tick);
})
"""


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


async def cpu_pct(pid: int, seconds: float) -> float:
    c0, t0 = cpu_seconds(pid), time.monotonic()
    await asyncio.sleep(seconds)
    return round(100 * (cpu_seconds(pid) - c0) / (time.monotonic() - t0), 2)


def browser_pids(profile: str) -> list[int]:
    """The Chromium processes of this run: the ones started with our profile dir."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if profile.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def total_cpu(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            total += cpu_seconds(pid)
        except OSError:
            pass  # a helper process that ended
    return total


async def rates_and_browser_cpu(page, profile: str, seconds: float) -> dict:
    pids = browser_pids(profile)
    c0, t0 = total_cpu(pids), time.monotonic()
    rates = await page.evaluate(COUNT_FRAMES_JS, seconds)
    rates["browser_cpu_pct"] = round(100 * (total_cpu(pids) - c0) / (time.monotonic() - t0), 1)
    return rates


async def measure(seconds: float) -> dict:
    async with Daemon("--simulate", "--simulate-revision", "2026-02") as daemon:
        await daemon.connect()
        await daemon.wait_state("connected")
        async with Dashboard(daemon.prefix, daemon.zport) as dash:
            pid = dash.proc.pid
            # Settling: the imports and the Zenoh session, then the page's first
            # draws. No longer than a window: a one-second smoke run needs no more.
            settle = min(3.0, seconds)
            await asyncio.sleep(settle)
            idle = await cpu_pct(pid, seconds)
            async with Browser() as browser:
                page = await browser.page(dash.url)
                navigations = []
                page.on("framenavigated", lambda f: navigations.append(f.url))
                await page.get_by_test_id("bridge-state").filter(has_text="connected").wait_for(timeout=20_000)
                await asyncio.sleep(min(2.0, settle))
                attached_task = asyncio.create_task(cpu_pct(pid, seconds))
                try:
                    page_rates = await rates_and_browser_cpu(page, browser._dir, seconds)
                except Exception:
                    print(f"navigations: {navigations}\n--- dashboard log:\n{dash.output()[-4000:]}", file=sys.stderr)
                    raise
                attached = await attached_task
                note = await page.get_by_test_id("plot-note").inner_text()
                await page.close()
                blank = await browser.page("about:blank")
                blank_rates = await rates_and_browser_cpu(blank, browser._dir, seconds)
                await blank.close()
                outside = list(browser.outside)
    return {
        "date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
        "seconds": seconds,
        "cpus": os.cpu_count(),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
        "dashboard_cpu_pct_browser": attached,
        "dashboard_cpu_pct_no_browser": idle,
        "page_fps": round(page_rates["fps"], 1),
        "blank_page_fps": round(blank_rates["fps"], 1),
        "plot_redraws_per_s": round(page_rates["redraws_per_s"], 1),
        "browser_cpu_pct": page_rates["browser_cpu_pct"],
        "blank_browser_cpu_pct": blank_rates["browser_cpu_pct"],
        "plot_note": note,
        "requests_outside_loopback": outside,
        "cpu_target_pct": TARGET_CPU_PCT,
        "cpu_target_met": attached <= TARGET_CPU_PCT,
    }


def render(r: dict) -> str:
    rows = [
        ("dashboard process, 100 Hz, no browser (baseline)", f"{r['dashboard_cpu_pct_no_browser']} % of a core"),
        ("dashboard process, 100 Hz, one browser attached", f"{r['dashboard_cpu_pct_browser']} % of a core"),
        (f"target <= {TARGET_CPU_PCT:g} %", "met" if r["cpu_target_met"] else "MISSED"),
        ("page frame rate (requestAnimationFrame)", f"{r['page_fps']} fps"),
        ("blank page in the same browser (baseline)", f"{r['blank_page_fps']} fps"),
        ("plot redraws (one wheel chart)", f"{r['plot_redraws_per_s']} /s"),
        ("Chromium, all its processes, showing the dashboard", f"{r['browser_cpu_pct']} % of a core"),
        ("Chromium showing a blank page (baseline)", f"{r['blank_browser_cpu_pct']} % of a core"),
        ("page's plot buffer at the end", r["plot_note"]),
        ("requests outside loopback", str(len(r["requests_outside_loopback"]))),
    ]
    w = max(len(a) for a, _ in rows)
    lines = [f"dashboard over {r['seconds']:g} s each ({r['cpus']} CPUs, load {r['load_avg']})"]
    lines += [f"  {a:<{w}}  {b}" for a, b in rows]
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description="mcu-bridge benchmark: the dashboard")
    ap.add_argument("--quick", action="store_true", help="5 s windows instead of 20 s")
    ap.add_argument("--seconds", type=float, help="length of each measuring window")
    ap.add_argument("--json", metavar="FILE", default=str(RESULTS),
                    help="where to write the results (default: the committed benchmarks/dashboard-results.json)")
    a = ap.parse_args()
    r = asyncio.run(measure(a.seconds or (5.0 if a.quick else 20.0)))
    print(render(r))
    Path(a.json).write_text(json.dumps(r, indent=2) + "\n")
    print(json.dumps({"dashboard": r}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
