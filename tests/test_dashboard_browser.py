"""`mcu-bridge dashboard` in a real headless Chromium, against a real bridge
process on the simulator: what the page shows, and that what it sends
reaches the MCU (byte-exact where it matters) and stops the robot when the
page lets go of it."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import math
import os
import re
import shlex
import struct
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import pytest_asyncio
from browser import CHROMIUM, CHROMIUM_FLAGS, Browser, Dashboard
from harness import endpoint, free_port, query, unique_prefix
from playwright.async_api import expect
from procs import Daemon, reap

from mcu_bridge.dashboard.drive_panel import HOLD_TIMEOUT_S
from mcu_bridge.dashboard.live import CONNECT_TIMEOUT_S, HISTORY_S
from mcu_bridge.protocol import (
    InverseKinematics,
    Motor,
    SavePid,
    SetMagCalibration,
    SetMotorMaximumSpeed,
    SetPid,
    SetPidSpeed,
    SoftwareEmergencyStop,
    serial_number_string,
)
from mcu_bridge.sim import VirtualMcu
from mcu_bridge.sim.firmware import f32

ROOT = Path(__file__).resolve().parent.parent

pytestmark = [pytest.mark.timeout(180), pytest.mark.asyncio(loop_scope="module")]
#: The tests on the stack are two xdist groups (conftest.py), each with a
#: stack of its own: one worker alone would take them in a row for minutes.
SHARED_FIXTURE_GROUPS = 2
# Bounds, not expectations: a machine shared by many test runs can take
# seconds for what takes milliseconds alone.
expect.set_options(timeout=20_000)


@dataclass
class Stack:
    mcu: VirtualMcu
    daemon: Daemon
    dashboard: Dashboard
    browser: Browser

    async def open(self, *, plots: bool = True):
        """A page, connected. A test about something else than the live plots
        pauses them (the page's own button): their redraws are most of a
        page's CPU, about half a core here, and the suite runs pages side by side."""
        page = await self.browser.page(self.dashboard.url)
        await wait_connected(page, self.dashboard)
        if not plots:
            await pause_plots(page)
        return page

    async def status(self) -> dict:
        ok, status = await query(self.daemon.session, f"{self.daemon.prefix}/status")
        assert ok
        return status


async def wait_connected(page, dashboard: Dashboard, timeout: float = 30.0) -> None:
    """The header says "connected"; if it does not, the failure says what it
    said instead, and why (its detail line), and what the dashboard logged."""
    state = page.get_by_test_id("bridge-state")
    try:
        await expect(state).to_have_text("connected", timeout=timeout * 1000)
    except AssertionError as e:
        detail = await page.get_by_test_id("bridge-detail").inner_text()
        raise AssertionError(f"{e}\nheader detail: {detail!r}\ndashboard log:\n{dashboard.output()[-3000:]}") from None


async def open_tab(page, name: str) -> None:
    """Open the tool under the plots (none is open when the page loads)."""
    tab = page.get_by_role("tab", name=name)
    await tab.click()
    await expect(tab).to_have_attribute("aria-selected", "true")


async def pause_plots(page) -> None:
    """Hold a connected page's live plots still, with its own button."""
    await page.get_by_role("button", name="Pause plots").click()
    await expect(page.get_by_test_id("plot-note")).to_contain_text("PAUSED")


def is_stop(c) -> bool:
    return isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0)


def readme_dashboard_argv(prefix: str, zport: int, http_port: int) -> list[str]:
    """The README's `mcu-bridge dashboard` line, with only the endpoint, the
    prefix and the HTTP port changed (as tests/test_readme.py does)."""
    text = (ROOT / "README.md").read_text()
    lines = [ln for b in re.findall(r"```sh\n(.*?)```", text, re.S) for ln in b.splitlines()]
    line = next(ln for ln in lines if ln.strip().startswith("mcu-bridge dashboard"))
    argv = shlex.split(re.sub(r"\s+#.*$", "", line.strip()))[2:]
    kept = []
    while argv:
        a = argv.pop(0)
        if a in ("--prefix", "--connect", "--http"):
            argv.pop(0)
        else:
            kept.append(a)
    return ["--prefix", prefix, "--connect", endpoint(zport), "--http", f"127.0.0.1:{http_port}", *kept]


@pytest_asyncio.fixture(loop_scope="module", autouse=True)
async def no_task_outlives_its_test():
    """The tests share one event loop per module: a task a test leaves
    running (a hold that repeats a motor command, when pytest-timeout ends
    the test inside the loop and its `finally` never runs) would drive the
    robot under the next tests. It is cancelled after its test."""
    before = asyncio.all_tasks()
    yield
    left = [t for t in asyncio.all_tasks() - before if t is not asyncio.current_task() and not t.done()]
    for t in left:
        t.cancel()
    if left:
        await asyncio.wait(left, timeout=5)


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def stack(tmp_path_factory):
    link = tmp_path_factory.mktemp("dash") / "tty"
    # A 2 s watchdog: long enough that on a loaded machine a stop sent by the
    # page cannot be overtaken by the watchdog's, so the tests can tell who stopped.
    # boot_delay 0: no test here is about the 2026-02 boot window (test_sim_rows
    # and test_safety are); it would hold every worker's first test 6 s.
    async with VirtualMcu(link=link, revision="2026-02", seed=21, boot_delay=0) as mcu, Daemon("--motion-timeout", "2", port=link) as daemon:
        await daemon.connect()
        await daemon.wait_state("connected")
        async with Dashboard(daemon.prefix, daemon.zport) as dash, Browser() as browser:
            await wait_telemetry(daemon)
            yield Stack(mcu, daemon, dash, browser)
            assert browser.outside == [], f"the page loaded from outside this machine: {browser.outside}"
            reloads = [m for m in browser.console if "reloading" in m]
            print("page reloads:", reloads)
            print("dashboard log:", dash.output()[-3000:])


async def wait_telemetry(daemon: Daemon, timeout: float = 30.0) -> None:
    """Until the bridge has telemetry: before its first frames the bridge
    says "stalled", which the first test to open a page would see."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    status = None
    while True:
        with contextlib.suppress(AssertionError, ValueError):  # no reply yet, on a loaded machine
            ok, status = await query(daemon.session, f"{daemon.prefix}/status", timeout=2.0)
            if ok and status["state"] == "connected" and not status["stalled"] and status["data_rate_hz"] > 0:
                return
        assert loop.time() < deadline, f"no telemetry from the bridge: {status}"
        await asyncio.sleep(0.1)


async def plot_data(page, plot: str) -> list[list[list[float]]]:
    return await page.evaluate(
        "(p) => getElement(document.querySelector(`[data-plot=${p}]`)).chart.getOption().series.map(s => s.data)", plot
    )


#: Every text the header's state badge shows, from the first paint on (an
#: init script: it runs before the page's own scripts).
BADGE_HISTORY_JS = """
window.__badge = [];
new MutationObserver(() => {
  const e = document.querySelector('[data-testid="bridge-state"]');
  const t = e ? e.textContent.trim() : null;
  if (t !== null && window.__badge[window.__badge.length - 1] !== t) window.__badge.push(t);
}).observe(document, {subtree: true, childList: true, characterData: true});
"""

#: [lo, hi] of a chart's y axis as drawn.
Y_EXTENT_JS = "(p) => getElement(document.querySelector(`[data-plot=${p}]`)).chart.getModel().getComponent('yAxis', 0).axis.scale.getExtent()"

#: [text, x0, y0, x1, y1] of every text a chart draws (titles, legend, tick
#: labels, axis names), in the chart's pixels. The box is measured here, not
#: taken from zrender, whose line height is the width of a CJK glyph (which
#: this machine's fonts may lack): font size high, measured text wide,
#: placed by the text's own alignment, through its transform.
TEXT_BOXES_JS = """
(p) => {
  const chart = getElement(document.querySelector(`[data-plot=${p}]`)).chart;
  const ctx = document.createElement('canvas').getContext('2d');
  const out = [];
  for (const el of chart.getZr().storage.getDisplayList(true)) {
    const s = el.style;
    if (el.type !== 'tspan' || el.invisible || !s || !s.text) continue;
    ctx.font = s.font;
    const w = ctx.measureText(s.text).width;
    const h = parseFloat(/([0-9.]+)px/.exec(s.font)[1]);
    let x = s.x || 0, y = s.y || 0;
    if (s.textAlign === 'center') x -= w / 2; else if (s.textAlign === 'right' || s.textAlign === 'end') x -= w;
    if (s.textBaseline === 'middle') y -= h / 2; else if (s.textBaseline !== 'top' && s.textBaseline !== 'hanging') y -= h;
    const m = el.getComputedTransform() || [1, 0, 0, 1, 0, 0];
    const xs = [], ys = [];
    for (const [px, py] of [[x, y], [x + w, y], [x, y + h], [x + w, y + h]]) {
      xs.push(m[0] * px + m[2] * py + m[4]);
      ys.push(m[1] * px + m[3] * py + m[5]);
    }
    out.push([s.text, Math.min(...xs), Math.min(...ys), Math.max(...xs), Math.max(...ys)]);
  }
  return out;
}
"""


async def page_with_badge_history(browser: Browser, url: str):
    page = await browser.context.new_page()
    await page.add_init_script(BADGE_HISTORY_JS)
    await page.goto(url)
    return page


async def wait_for(cond, timeout: float = 20.0, what: str = "condition"):
    """Until `cond()` is true; `cond` may be async, or return an awaitable
    (a lambda around an async check), which is awaited, never taken as true."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        value = cond()
        if inspect.isawaitable(value):
            # A look at the page is bounded too: one that never answers is a
            # failure that says what it waited for, not a hang.
            try:
                value = await asyncio.wait_for(value, max(1.0, deadline - loop.time()))
            except TimeoutError:
                raise AssertionError(f"timed out waiting for {what} (the page did not answer)") from None
        if value:
            return value
        assert loop.time() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


def ci_installs_the_browser():
    ci = (ROOT / ".ci" / "run").read_text()
    return "command -v chromium" in ci and "apt-get install -y chromium" in ci


async def test_ci_installs_the_browser_these_tests_drive():
    assert ci_installs_the_browser()
    assert os.access(CHROMIUM, os.X_OK), "install Debian's chromium: apt-get install -y chromium"
    assert "--headless" in CHROMIUM_FLAGS and "--no-sandbox" in CHROMIUM_FLAGS


async def test_header_serial_number_live_battery_and_plots(stack: Stack):
    mcu = stack.mcu
    page = await stack.open()
    serial = serial_number_string(*mcu.model.serial)
    assert len(serial) == 24
    await expect(page.get_by_test_id("serial-number")).to_have_text(f"serial {serial}")
    await expect(page.get_by_text("firmware 2026-02")).to_be_visible()
    await expect(page.get_by_test_id("data-rate")).to_contain_text(re.compile(r"data \d+\.\d Hz"))
    await expect(page.get_by_text(re.compile(r"watchdog (idle|armed), 2 s"))).to_be_visible()

    # Live: the value on the page follows the battery of the MCU (its source
    # voltage less the sag of the logic current), with 2 decimals.
    value = page.locator('[data-value="b1v"]')
    for volts in (10.5, 12.5):
        mcu.set_battery(1, volts)

        async def shown(v=volts):
            text = await value.inner_text()
            return re.fullmatch(r"\d+\.\d\d", text) and abs(float(text) - v) < 0.1

        await wait_for(shown, what=f"battery 1 near {volts} V on the page")

        async def plotted(v=volts):
            data = await plot_data(page, "batteries")
            return data[0] and abs(data[0][-1][1] - v) < 0.1

        await wait_for(plotted, what=f"battery 1 plot near {volts} V")

    # The wheel plots change: a motor command shows in target and actual.
    before = await plot_data(page, "wheel2")
    ok, _ = await query(stack.daemon.session, f"{stack.daemon.prefix}/cmd/motor", {"motor": 2, "velocity": 2.5})
    assert ok

    async def moved():
        target, actual = await plot_data(page, "wheel2")
        return target and actual and max(p[1] for p in target) > 2.4 and max(p[1] for p in actual) > 1.0
    await wait_for(moved, what="wheel 3 target and actual in the plot")
    assert await plot_data(page, "wheel2") != before
    ok, _ = await query(stack.daemon.session, f"{stack.daemon.prefix}/cmd/motor", {"motor": 2, "velocity": 0})
    assert ok
    # Every sample reaches the plot buffer: ~1,000 in 10 s at 100 Hz, none lost.
    await expect(page.get_by_test_id("plot-note")).to_contain_text(re.compile(r"plot buffer: \d{3,4} samples .* 0 lost"))
    await page.close()


async def test_pause_holds_the_plots_still_while_values_go_on_and_resume_draws_what_came(stack: Stack):
    mcu = stack.mcu
    source = mcu.model.battery1_voltage
    page = await stack.open()
    value = page.locator('[data-value="b1v"]')

    async def battery_near(v: float) -> bool:
        text = await value.inner_text()
        return re.fullmatch(r"\d+\.\d\d", text) is not None and abs(float(text) - v) < 0.1

    async def plotted_near(v: float) -> bool:
        data = (await plot_data(page, "batteries"))[0]
        return bool(data) and abs(data[-1][1] - v) < 0.1

    try:
        mcu.set_battery(1, 12.0)
        await wait_for(lambda: plotted_near(12.0), what="battery 1 plotted near 12 V")
        await page.get_by_role("button", name="Pause plots").click()
        resume = page.get_by_role("button", name="Resume plots")
        await expect(resume).to_be_visible()
        await expect(page.get_by_test_id("plot-note")).to_contain_text("PAUSED")
        frozen = [await plot_data(page, p) for p in ("wheel0", "batteries")]
        # The markers that the page went on refreshing while paused: the
        # value follows the battery twice, and the plots still show what they showed.
        set_at = {}
        for v in (11.3, 10.6):
            mcu.set_battery(1, v)
            set_at[v] = time.monotonic()
            await wait_for(lambda v=v: battery_near(v), what=f"battery 1 value near {v} V while paused")
            # Held for 40 more frames: a plot keeps each 10-sample bucket's
            # minimum and maximum, and a level shorter than two buckets can
            # fall between them (seen beside a benchmark, where the value
            # showed late).
            ticks = mcu.model.ticks
            await wait_for(lambda t=ticks: mcu.model.ticks >= t + 40, what="40 frames at this voltage")
        assert [await plot_data(page, p) for p in ("wheel0", "batteries")] == frozen
        await resume.click()
        await expect(page.get_by_role("button", name="Pause plots")).to_be_visible()
        await wait_for(lambda: plotted_near(10.6), what="battery 1 plotted near 10.6 V after resume")
        # The samples of the pause are in the buffer, so in the plot: 11.3 V
        # among them (while that sample is still inside the plot's 10 s).
        data = (await plot_data(page, "batteries"))[0]
        if time.monotonic() - set_at[11.3] < 8.0:
            assert any(abs(y - 11.3) < 0.1 for _, y in data), "the paused seconds are drawn on resume"
        await expect(page.get_by_test_id("plot-note")).to_contain_text("plot buffer:")
    finally:
        mcu.set_battery(1, source)
    await page.close()


async def test_a_new_page_paints_the_links_state_not_disconnected(stack: Stack):
    """The first paint of the header says what the dashboard knows: with the
    bridge live, "connected" from the start, never a red "disconnected" that
    the first refresh takes back."""
    page = await page_with_badge_history(stack.browser, stack.dashboard.url)
    await wait_connected(page, stack.dashboard)
    history = await page.evaluate("window.__badge")
    # ("stalled" may be true for a moment: this machine's load can delay the simulator.)
    assert "disconnected" not in history and history[-1] == "connected", history
    await page.close()


async def test_the_page_says_connecting_until_its_bridge_answers(stack: Stack):
    """A dashboard just started says "connecting" until its bridge has
    answered, then "connected": never a "disconnected" it takes back. With
    no bridge to answer, "disconnected" after CONNECT_TIMEOUT_S, saying why.
    The two dashboards side by side: neither sees the other."""

    async def answered() -> None:
        async with Dashboard(stack.daemon.prefix, stack.daemon.zport) as dash:
            page = await page_with_badge_history(stack.browser, dash.url)
            await wait_connected(page, dash)
            history = await page.evaluate("window.__badge")
            assert "disconnected" not in history and history[-1] == "connected", history
            await page.close()

    async def unanswered() -> None:
        async with Dashboard(unique_prefix("dash"), free_port()) as dash:  # nothing listens there
            up = time.monotonic()
            page = await page_with_badge_history(stack.browser, dash.url)
            loaded = time.monotonic()
            await expect(page.get_by_test_id("bridge-state")).to_have_text("disconnected", timeout=(CONNECT_TIMEOUT_S + 30) * 1000)
            await expect(page.get_by_test_id("bridge-detail")).to_contain_text("cannot reach Zenoh")
            history = await page.evaluate("window.__badge")
            assert history[-1] == "disconnected" and set(history) <= {"connecting", "disconnected"}, history
            if loaded - up < CONNECT_TIMEOUT_S - 3:  # built well within the wait (which starts just before HTTP is up)
                assert history == ["connecting", "disconnected"], history
            await page.close()

    async with asyncio.TaskGroup() as tg:
        tg.create_task(answered())
        tg.create_task(unanswered())


@pytest.mark.timeout(240)  # 10 s of a steady wheel, on top of the stack's start when it runs first
async def test_wheel_plots_keep_a_steady_wheels_noise_small_and_its_target_in_view(stack: Stack):
    """A wheel held at 2.5 rad/s: its plot's y axis spans at least 2 rad/s
    and holds the target well inside, so the encoder's quantisation noise
    stays a small ripple, not an oscillation over the whole plot."""
    # Paused while the 10 s window fills: the redraws of a live page are
    # about half a core, and what is checked is the axis of the window that
    # the resume draws (the same code as a live redraw).
    page = await stack.open(plots=False)
    session, prefix = stack.daemon.session, stack.daemon.prefix
    model = stack.mcu.model

    async def hold() -> None:  # repeated: the stack's bridge has a 2 s motion watchdog
        while True:
            await query(session, f"{prefix}/cmd/motor", {"motor": 3, "velocity": 2.5})
            await asyncio.sleep(0.5)

    holder = asyncio.create_task(hold())
    try:
        await wait_for(lambda: abs(model.motors_actual_velocity[3] - 2.5) < 0.3, what="wheel 4 near 2.5 rad/s")
        # Nothing tells when the page's window holds 10 s of this wheel but
        # the time itself; the plots, resumed, then show whether it did.
        await asyncio.sleep(HISTORY_S + 0.5)
        await page.get_by_role("button", name="Resume plots").click()

        async def steady():  # the whole 10 s window at the target, the response settled
            target, actual = await plot_data(page, "wheel3")
            return len(target) > 50 and all(p[1] == 2.5 for p in target) and all(abs(p[1] - 2.5) < 0.3 for p in actual)

        await wait_for(steady, timeout=60, what="10 s of wheel 4 at 2.5 rad/s in its plot")
        # Bounded like every other look at the page: a page that stops answering
        # fails here, and the finally below still ends the hold.
        lo, hi = await asyncio.wait_for(page.evaluate(Y_EXTENT_JS, "wheel3"), 20)
        _, actual = await asyncio.wait_for(plot_data(page, "wheel3"), 20)
    finally:
        holder.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await holder
        ok, _ = await query(session, f"{prefix}/cmd/motor", {"motor": 3, "velocity": 0})
        assert ok
    values = [p[1] for p in actual]
    assert hi - lo >= 2.0, (lo, hi)
    assert lo + 0.5 <= 2.5 <= hi - 0.5, (lo, hi)  # the target line well inside, not on an edge
    assert lo <= min(values) and max(values) <= hi
    # The noise a ripple: it filled the whole height of the old axis.
    assert (max(values) - min(values)) / (hi - lo) < 0.3, (min(values), max(values), lo, hi)
    await page.close()


async def test_no_tick_label_overlaps_a_title_or_another_label(stack: Stack):
    """Every chart's texts (title, legend, tick labels, axis name) are drawn
    apart: the top tick label used to sit on the chart's title, and the
    label of an axis's end between two ticks on its neighbour's."""
    page = await stack.open()
    session, prefix = stack.daemon.session, stack.daemon.prefix
    # Wheel 1 driven both ways, wide: the ends of its axis, too, must not get
    # labels of their own between two ticks.
    for velocity in (-9.7, 6.2):
        ok, _ = await query(session, f"{prefix}/cmd/motor", {"motor": 0, "velocity": velocity})
        assert ok

        async def reached(v=velocity):
            _, actual = await plot_data(page, "wheel0")
            return any(p[1] * v > 0.9 * v * v for p in actual)

        await wait_for(reached, what=f"wheel 1 at {velocity} rad/s in its plot")
    ok, _ = await query(session, f"{prefix}/cmd/motor", {"motor": 0, "velocity": 0})
    assert ok

    async def drawn():
        return all([(await plot_data(page, p))[0] for p in ("wheel0", "batteries")])

    await wait_for(drawn, what="data in the plots")
    await open_tab(page, "PID tuner")  # the step test's chart is there
    for plot in ("wheel0", "wheel1", "wheel2", "wheel3", "batteries", "step"):
        boxes = await page.evaluate(TEXT_BOXES_JS, plot)
        texts = [b[0] for b in boxes]
        assert any(t.endswith(")") for t in texts), (plot, texts)  # the title, e.g. "wheel 1 (rad/s)"
        if plot != "step":  # (no data yet: no ticks on its y axis)
            assert sum(re.fullmatch(r"-?\d+(\.\d+)?", t) is not None for t in texts) >= 6, (plot, texts)
        overlaps = [
            (a[0], b[0])
            for i, a in enumerate(boxes)
            for b in boxes[i + 1 :]
            if min(a[3], b[3]) - max(a[1], b[1]) > 0.5 and min(a[4], b[4]) - max(a[2], b[2]) > 0.5
        ]
        assert overlaps == [], (plot, overlaps, boxes)
    await page.close()


async def test_the_heading_is_shown_wrapped_into_minus_pi_to_pi(stack: Stack):
    """Odometry counts turns (12.27 rad is two turns less 0.30 rad); the
    page shows the heading in (-pi, pi]."""
    mcu = stack.mcu
    page = await stack.open(plots=False)
    heading = mcu.model.transform[2]
    try:
        mcu.model.transform[2] = 12.27
        await expect(page.locator('[data-value="tr"]')).to_have_text(re.compile(r"^-0\.29\d$"))
    finally:
        mcu.model.transform[2] = heading
    await page.close()


async def test_a_nan_odometry_from_the_mcu_is_shown_and_the_page_stays_live(stack: Stack):
    """A save_pid that lands within a millisecond of a PID tick makes the
    firmware's next tick divide by a zero dt (HAL_GetTick stands still while
    the flash is written): the odometry is NaN from then on, until
    reset_transform, and the bridge publishes it as null. The page shows it
    and goes on showing every later frame, not "stalled"."""
    mcu = stack.mcu
    page = await stack.open(plots=False)
    pose = list(mcu.model.transform)
    try:
        mcu.model.transform[:] = [math.nan, math.nan, math.nan]
        await expect(page.locator('[data-value="tx"]')).to_have_text("nan")
        await expect(page.locator('[data-value="tr"]')).to_have_text("nan")
        mcu.model.transform[:] = [1.5, -0.25, 0.5]  # what reset_transform and driving would give
        await expect(page.locator('[data-value="tx"]')).to_have_text("1.500")
        await expect(page.get_by_test_id("bridge-state")).to_have_text("connected")
    finally:
        mcu.model.transform[:] = pose
    await page.close()


async def test_emergency_stop_buttons_reach_the_mcu(stack: Stack):
    mcu = stack.mcu
    page = await stack.open(plots=False)
    on = page.get_by_role("button", name="Emergency stop", exact=True)
    off = page.get_by_role("button", name="Release emergency stop", exact=True)
    await expect(on).to_be_visible()
    await expect(off).to_be_visible()
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SoftwareEmergencyStop), timeout=20))
    await on.click()
    assert (await waiter).enabled is True
    assert mcu.model.software_estop
    await expect(page.locator('[data-value="es_sw"]')).to_have_text("ON")
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SoftwareEmergencyStop), timeout=20))
    await off.click()
    assert (await waiter).enabled is False
    await expect(page.locator('[data-value="es_sw"]')).to_have_text("off")
    await page.close()


async def test_get_pid_shows_the_mcus_gains_and_set_pid_is_byte_exact(stack: Stack):
    mcu = stack.mcu
    m = mcu.model
    page = await stack.open(plots=False)
    await open_tab(page, "PID tuner")
    # The page fetches the gains on load; new ones after that fetch can only
    # come from the click (else the click's late answer could overwrite the
    # edits below, as Get PID does by design).
    await expect(page.get_by_label("P level 2 motor 3", exact=True)).to_have_value(f"{m.p[1][2]:.6g}")
    m.p[1][2], m.i[1][2], m.d[1][2] = f32(3.25), f32(0.125), f32(0.0625)
    m.pid_speed[2] = f32(9.5)
    await page.get_by_role("button", name="Get PID").click()
    await expect(page.get_by_label("P level 2 motor 3", exact=True)).to_have_value("3.25")
    await expect(page.get_by_label("I level 2 motor 3", exact=True)).to_have_value("0.125")
    await expect(page.get_by_label("D level 2 motor 3", exact=True)).to_have_value("0.0625")
    await expect(page.get_by_label("PID speed level 3 (rad/s)")).to_have_value("9.5")

    # Edit one gain set (level 3, motor 2) and apply it.
    for g, v in (("P", "1.7"), ("I", "0.35"), ("D", "0.0123")):
        await page.get_by_label(f"{g} level 3 motor 2", exact=True).fill(v)
    reads = len(mcu.reads)
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SetPid), timeout=20))
    await page.get_by_role("button", name="Apply PID level 3 motor 2").click()
    cmd = await waiter
    assert (cmd.motor, cmd.level) == (1, 2)
    wire = b"".join(list(mcu.reads)[reads:])
    assert b"\xaa\x55Q" + struct.pack("<BB3f", 1, 2, 1.7, 0.35, 0.0123) in wire
    assert (m.p[2][1], m.i[2][1], m.d[2][1]) == (f32(1.7), f32(0.35), f32(0.0123))
    await expect(page.get_by_role("log", name="Messages")).to_contain_text("set_pid level 3 motor 2")

    # pid_speed and the maximum speeds, then save_pid behind its confirmation.
    await page.get_by_label("PID speed level 3 (rad/s)").fill("8.5")
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SetPidSpeed), timeout=20))
    await page.get_by_role("button", name="Set PID speed").click()
    assert list((await waiter).pid_speed) == [2.0, 5.0, 8.5]
    await page.get_by_label("Maximum speed motor 4 (rad/s)").fill("9.25")
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SetMotorMaximumSpeed), timeout=20))
    await page.get_by_role("button", name="Set maximum speeds").click()
    assert (await waiter).speed[3] == 9.25
    writes = mcu.flash_writes
    await page.get_by_role("button", name="Save PID to flash").click()
    await expect(page.get_by_text("Save the PID gains")).to_be_visible()
    assert not any(isinstance(c, SavePid) for _, c in mcu.commands[-3:]), "nothing saved before the confirmation"
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SavePid), timeout=20))
    await page.get_by_role("button", name="Save", exact=True).click()
    await waiter
    await expect(page.get_by_role("log", name="Messages")).to_contain_text("saved to flash")
    assert mcu.model.saved is not None and mcu.model.saved.p[2][1] == f32(1.7)
    assert mcu.flash_writes >= writes
    # A save within a millisecond of a PID tick leaves the firmware's
    # odometry NaN (see the NaN test); the next tests on this stack want a pose.
    ok, _ = await query(stack.daemon.session, f"{stack.daemon.prefix}/cmd/reset_transform")
    assert ok
    await page.close()


#: Every visible control that has no accessible name (as outerHTML heads).
UNNAMED_JS = """() => [...document.querySelectorAll('button, input, [role=button], [role=combobox], [role=checkbox], [role=tab]')]
     .filter(e => e.offsetParent !== null || e.getAttribute('role') === 'checkbox')
     .filter(e => {
       const aria = (e.getAttribute('aria-label') || '').trim();
       const labelled = e.labels && [...e.labels].some(l => l.textContent.trim());
       const text = e.textContent.trim();
       return !(aria || labelled || (e.tagName !== 'INPUT' && text));
     })
     .map(e => e.outerHTML.slice(0, 120))"""


async def test_every_button_and_input_has_an_accessible_name(stack: Stack):
    page = await stack.open(plots=False)
    assert await page.evaluate(UNNAMED_JS) == []
    # Each tool under the plots, opened in turn: its controls are on the page only then.
    for tab, least in (("PID tuner", 20), ("Magnetometer calibration", 5)):
        before = await page.get_by_role("button").count()
        await open_tab(page, tab)
        await expect(page.get_by_role("button")).not_to_have_count(before)
        assert await page.evaluate(UNNAMED_JS) == [], tab
        assert await page.get_by_role("button").count() >= least  # the check above saw the tool
    await page.close()


async def test_step_test_runs_shows_metrics_and_stops_the_motor(stack: Stack):
    mcu = stack.mcu
    page = await stack.open(plots=False)
    await open_tab(page, "PID tuner")
    await expect(page.get_by_label("P level 1 motor 1", exact=True)).not_to_have_value("")  # fetched on load
    await page.get_by_label("Step test motor").click()
    await page.get_by_role("option", name="motor 2").click()
    await page.get_by_label("Step test duration (s)").fill("1.5")
    n = len(mcu.commands)
    watchdog_stops = (await stack.status())["watchdog_stops"]
    await page.get_by_role("button", name="Run step test").click()
    result = page.get_by_test_id("step-result")
    await expect(result).to_contain_text("rise time", timeout=30_000)
    text = await result.inner_text()
    assert re.search(r"rise time \d+\.\d{3} s · overshoot \d+\.\d % · steady-state error [+-]\d+\.\d{3} rad/s", text), text
    # Read from what the MCU received, not waited for after the click: on a
    # loaded machine the click can return after the whole 1.5 s step.
    received = mcu.commands[n:]
    sent = [c for _, c in received]
    steps = [c for c in sent if isinstance(c, Motor) and c.velocity == 2.0]
    # Level 1's pid_speed (2 rad/s) on motor 2 (index 1), repeated for the watchdog.
    assert steps and all(c.motor == 1 for c in steps), sent
    # Repeated (10 Hz) so the watchdog (2 s here) stays fed: how often a
    # loaded machine lets the page send varies, a watchdog stop would not.
    step_times = [t for t, c in received if c in steps]
    assert len(steps) >= 2 and max(b - a for a, b in zip(step_times, step_times[1:])) < 1.0, step_times
    assert (await stack.status())["watchdog_stops"] == watchdog_stops
    last_step = max(i for i, c in enumerate(sent) if c in steps)
    after = sent[last_step + 1:]
    assert any(isinstance(c, Motor) and c.motor == 1 and c.velocity == 0 for c in after)
    assert any(is_stop(c) for c in after)
    assert mcu.model.motors_target_velocity == [0.0] * 4

    async def plotted():
        _, actual = await plot_data(page, "step")
        return len(actual) > 20 and max(p[1] for p in actual) > 1.5

    await wait_for(plotted, what="the step's response in its plot")
    await page.close()


async def hold_and_wait_moving(stack: Stack, page, name: str):
    mcu = stack.mcu
    button = page.get_by_role("button", name=name, exact=True)
    await button.hover()
    n = len(mcu.commands)
    await page.mouse.down()

    def moving_commands():
        return [c for _, c in mcu.commands[n:] if isinstance(c, InverseKinematics) and not is_stop(c)]
    try:
        await wait_for(lambda: len(moving_commands()) >= 3, timeout=20, what="inverse_kinematics repeated while held")
    except AssertionError as e:
        # What the page said (a refused or unanswered drive ends the hold) and what the MCU got.
        log = await asyncio.wait_for(page.get_by_role("log", name="Messages").inner_text(), 10)
        raise AssertionError(f"{e}\npage messages:\n{log[-2000:]}\nMCU commands since: {mcu.commands[n:][-10:]}") from None
    return moving_commands()


async def test_drive_pad_sends_while_held_and_stops_on_release(stack: Stack):
    mcu = stack.mcu
    page = await stack.open(plots=False)
    stops_before = (await stack.status())["watchdog_stops"]
    cmds = await hold_and_wait_moving(stack, page, "Drive forward")
    assert all(c.x > 0 and c.y == 0 and c.rotation == 0 for c in cmds)
    # Not an instant check: a page starved of CPU for 0.5 s lapses its hold
    # (the pad sends one stop) and resumes it on the next heartbeat.
    await wait_for(lambda: max(mcu.model.motors_target_velocity) > 0, what="the wheels driven while held")
    stop = asyncio.create_task(mcu.wait_for_command(is_stop, timeout=20))
    await page.mouse.up()
    await stop
    await wait_for(lambda: mcu.model.motors_target_velocity == [0.0] * 4, what="wheels stopped")

    # The keyboard drives the same way: W held, then released.
    n = len(mcu.commands)
    await page.locator("body").click(position={"x": 5, "y": 300})
    await page.keyboard.down("w")
    await wait_for(lambda: sum(isinstance(c, InverseKinematics) and c.x > 0 for _, c in mcu.commands[n:]) >= 3, what="W drives")
    stop = asyncio.create_task(mcu.wait_for_command(is_stop, timeout=20))
    await page.keyboard.up("w")
    await stop
    status = await stack.status()
    assert status["watchdog_stops"] == stops_before, "the page stopped the robot, not the bridge's watchdog"
    await page.close()


async def test_drive_pad_stops_the_robot_when_the_page_is_closed(stack: Stack):
    mcu = stack.mcu
    page = await stack.open(plots=False)
    stops_before = (await stack.status())["watchdog_stops"]
    await hold_and_wait_moving(stack, page, "Rotate left")
    stop = asyncio.create_task(mcu.wait_for_command(is_stop, timeout=20))
    await page.close()  # with the button still held down
    await stop
    await wait_for(lambda: mcu.model.motors_target_velocity == [0.0] * 4, what="wheels stopped")
    status = await stack.status()
    assert status["watchdog_stops"] == stops_before, "the dashboard sent the stop itself"
    assert status["watchdog_armed"] is False


@contextlib.asynccontextmanager
async def frozen(page):
    """The page's script stops dead, as a hung tab's does: paused in the
    debugger (a busy loop would do the same, and burn a core meanwhile).
    The pause takes at the page's next statement, which the event says; the
    block runs from then on, with that event (cleared if the page runs
    again), and the page is resumed after it."""
    cdp = await page.context.new_cdp_session(page)
    paused = asyncio.Event()
    cdp.on("Debugger.paused", lambda _: paused.set())
    cdp.on("Debugger.resumed", lambda _: paused.clear())
    await cdp.send("Debugger.enable")
    await cdp.send("Debugger.pause")
    try:
        await asyncio.wait_for(paused.wait(), 20)
        yield paused
    finally:
        if paused.is_set():
            await cdp.send("Debugger.resume")
        await cdp.detach()


async def test_drive_pad_stops_the_robot_when_the_page_freezes(stack: Stack):
    """A page that hangs (or a network that goes quiet) sends no release and
    closes no socket: the pad stops when the page's heartbeats stop, well
    before any socket timeout, and before the bridge's watchdog would."""
    mcu = stack.mcu
    page = await stack.open(plots=False)
    stops_before = (await stack.status())["watchdog_stops"]
    await hold_and_wait_moving(stack, page, "Drive left")
    stop = asyncio.create_task(mcu.wait_for_command(is_stop, timeout=30))
    async with frozen(page) as paused:
        # A hold that lapsed just before the pause may have sent this stop:
        # the wheels, below, are what the frozen page must leave at 0.
        await stop
        await wait_for(lambda: mcu.model.motors_target_velocity == [0.0] * 4, what="wheels stopped")
        assert paused.is_set(), "the page ran again before the robot stopped"
        status = await stack.status()
        assert status["watchdog_stops"] == stops_before, "the dashboard stopped it, not the 2 s watchdog"
    await page.mouse.up()
    await page.close()


async def frames(mcu: VirtualMcu, count: int) -> None:
    """Until the simulator has made `count` more telemetry frames (100 a second)."""
    done = asyncio.get_running_loop().create_future()
    seen = 0

    def hook(_) -> None:
        nonlocal seen
        seen += 1
        if seen >= count and not done.done():
            done.set_result(None)

    mcu.on_frame.append(hook)
    try:
        await asyncio.wait_for(done, 30)
    finally:
        mcu.on_frame.remove(hook)


async def test_step_test_stops_the_motor_when_the_page_freezes(stack: Stack):
    """The step test runs on the server, which feeds the bridge's watchdog
    itself: a page that hangs mid-step must not keep the wheel turning
    until the socket's timeout (about 10 s) or the step's end notices. It
    stops within HOLD_TIMEOUT_S of the page's last heartbeat (plus what a
    loaded machine takes), and no step command follows the stop."""
    mcu = stack.mcu
    page = await stack.open(plots=False)
    await open_tab(page, "PID tuner")
    await page.get_by_label("Use a custom step velocity").click()
    await expect(page.get_by_label("Use a custom step velocity")).to_have_attribute("aria-checked", "true")
    await page.get_by_label("Step velocity (rad/s)").fill("3")
    await page.get_by_label("Step test duration (s)").fill("20")
    stops_before = (await stack.status())["watchdog_stops"]
    n = len(mcu.commands)

    def is_step(c) -> bool:
        return isinstance(c, Motor) and (c.motor, c.velocity) == (0, 3.0)

    await page.get_by_role("button", name="Run step test").click()
    await wait_for(
        lambda: sum(is_step(c) for _, c in mcu.commands[n:]) >= 5 and mcu.model.motors_target_velocity[0] == 3.0,
        what="the step on motor 1, repeated",
    )
    stop = asyncio.create_task(mcu.wait_for_command(is_stop, timeout=30))
    # The page freezes after this (the pause is asked for after it), and its
    # last heartbeat came before: the bound below is from the page's side.
    freezing = time.monotonic()
    async with frozen(page) as paused:
        await stop
        await wait_for(lambda: mcu.model.motors_target_velocity == [0.0] * 4, what="the wheel stopped")
        assert paused.is_set(), "the page ran again before the robot stopped"
        # Still frozen, for 100 telemetry frames (1 s, ten step periods): nothing more drives the wheel.
        await frames(mcu, 100)
        received = mcu.commands[n:]
        sent = [c for _, c in received]
        first_stop = next(i for i, c in enumerate(sent) if is_stop(c))
        took = received[first_stop][0] - freezing
        print(f"the stop reached the MCU {took:.2f} s after the freeze was asked for")
        assert took < HOLD_TIMEOUT_S + 2.0, f"the stop reached the MCU {took:.2f} s after the page was frozen"
        assert not any(is_step(c) for c in sent[first_stop:]), sent[first_stop:]
        assert any(isinstance(c, Motor) and (c.motor, c.velocity) == (0, 0.0) for c in sent[:first_stop])
        assert mcu.model.motors_target_velocity == [0.0] * 4
        status = await stack.status()
        assert status["watchdog_stops"] == stops_before, "the dashboard stopped it, not the 2 s watchdog"
        assert status["watchdog_armed"] is False
    await expect(page.get_by_test_id("step-result")).to_contain_text("stopped early")
    await expect(page.get_by_role("log", name="Messages")).to_contain_text("step test stopped: the page stopped answering")
    await page.close()


async def test_the_robot_stops_when_the_dashboard_process_ends(stack: Stack):
    """SIGTERM: the dashboard stops the pads it drives before it exits.
    SIGKILL: nothing of the dashboard is left to stop the robot, so the
    bridge's motion watchdog does. (Both dashboards start at once; the
    second only idles, with no page, until the first is gone.)"""
    mcu = stack.mcu
    dashes = [Dashboard(stack.daemon.prefix, stack.daemon.zport) for _ in range(2)]
    async with contextlib.AsyncExitStack() as started:
        for dash in dashes:
            await dash.start()
            started.push_async_exit(dash)
        await asyncio.gather(*(dash.wait_http() for dash in dashes))
        for dash, (sig, by_watchdog) in zip(dashes, ((15, False), (9, True)), strict=True):
            page = await stack.browser.page(dash.url)
            await expect(page.get_by_test_id("bridge-state")).to_have_text("connected", timeout=20_000)
            await pause_plots(page)
            stops_before = (await stack.status())["watchdog_stops"]
            await hold_and_wait_moving(stack, page, "Drive right")
            stop = asyncio.create_task(mcu.wait_for_command(is_stop, timeout=20))
            os.kill(dash.proc.pid, sig)
            await stop
            assert await reap(dash.proc, 15) == (0 if sig == 15 else -9), dash.output()[-3000:]
            await wait_for(lambda: mcu.model.motors_target_velocity == [0.0] * 4, what="wheels stopped")
            stopped_by_watchdog = (await stack.status())["watchdog_stops"] - stops_before
            assert stopped_by_watchdog == (1 if by_watchdog else 0), (sig, stopped_by_watchdog)
            await page.close()


async def test_magnetometer_calibration_from_turning_the_robot(stack: Stack):
    mcu = stack.mcu
    page = await stack.open(plots=False)
    await page.get_by_role("tab", name="Magnetometer calibration").click()
    await page.get_by_role("button", name="Get calibration").click()
    await expect(page.get_by_test_id("mag-current")).to_contain_text("hard_iron_max [0.0, 0.0, 0.0]")
    await page.get_by_role("button", name="Start collecting").click()
    # Turned only once the page collects (its first redraw counts the samples).
    await expect(page.get_by_test_id("mag-fit")).to_have_text(re.compile(r"^(collecting:|\d+ samples)"))
    await page.get_by_label("Drive turn rate (rad/s)").fill("2")
    # Turn the robot once around with the drive pad, as a user would.
    last = mcu.model.transform[2]
    turned = 0.0
    button = page.get_by_role("button", name="Rotate left", exact=True)
    await button.hover()
    await page.mouse.down()
    # At 2 rad/s a turn takes 3 s; a loaded machine makes the pad pause
    # whenever the page's confirmations of the hold come late (HOLD_TIMEOUT_S).
    deadline = asyncio.get_running_loop().time() + 90
    while turned < 2 * math.pi + 0.3:
        await asyncio.sleep(0.05)
        now = mcu.model.transform[2]
        turned += math.remainder(now - last, 2 * math.pi)
        last = now
        assert asyncio.get_running_loop().time() < deadline, (
            f"turned only {turned:.2f} rad; pad: {await page.get_by_test_id('drive-state').inner_text()}"
        )
    await page.mouse.up()
    await page.get_by_role("button", name="Stop collecting").click()
    await expect(page.get_by_test_id("mag-fit")).to_contain_text("samples · offset")
    xy = (await plot_data(page, "mag-xy"))[0]
    assert len(xy) > 100
    waiter = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, SetMagCalibration), timeout=20))
    await page.get_by_role("button", name="Send calibration").click()
    cmd = await waiter
    # The simulator's field is 20 µT horizontal, -40 µT vertical, no hard iron.
    for a in (0, 1):
        assert 18.5 < cmd.hard_iron_max[a] < 21.5 and -21.5 < cmd.hard_iron_min[a] < -18.5, cmd
    assert abs(cmd.hard_iron_max[2] + 40) < 3 and abs(cmd.hard_iron_min[2] + 40) < 3
    diag = [cmd.soft_iron_matrix[0], cmd.soft_iron_matrix[4], cmd.soft_iron_matrix[8]]
    assert abs(diag[0] - 1) < 0.1 and abs(diag[1] - 1) < 0.1 and diag[2] == 1.0  # z was not turned through
    assert mcu.model.hard_iron_max == [f32(v) for v in cmd.hard_iron_max]
    await page.close()


async def test_screenshot_of_the_page(stack: Stack, tmp_path):
    """The README's screenshot, made here (MCUB_SCREENSHOT=docs/dashboard.png
    writes it into the repo): the robot moving, a finished step test."""
    page = await stack.open()
    await page.set_viewport_size({"width": 1500, "height": 2050})  # the whole page, header on top
    await open_tab(page, "PID tuner")
    custom = page.get_by_label("Use a custom step velocity")
    await custom.click()  # the box follows the server's model: wait for it, not for the click
    await expect(custom).to_have_attribute("aria-checked", "true")
    await page.get_by_label("Step velocity (rad/s)").fill("6")
    await page.get_by_label("Step test duration (s)").fill("1")
    await page.get_by_role("button", name="Run step test").click()
    await expect(page.get_by_test_id("step-result")).to_contain_text("rise time", timeout=30_000)
    await hold_and_wait_moving(stack, page, "Drive forward")
    await expect(page.locator('[data-value="wa0"]')).not_to_have_text("0.00")
    out = Path(os.environ.get("MCUB_SCREENSHOT") or tmp_path / "dashboard.png")
    await page.evaluate("window.scrollTo(0, 0)")
    await page.screenshot(path=str(out))
    await page.mouse.up()
    png = out.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", png[16:24])
    assert width >= 1200 and height >= 900
    await page.close()


async def test_errors_and_disconnect_show_on_the_page(stack: Stack, tmp_path):
    """A read-only bridge refuses the page's commands (all but the e-stop):
    the page says so. When
    the bridge stops, the page says "disconnected" within 2 s of its end (the
    issue's requirement: the wait below is bounded by it) and shows no stale
    numbers. A bridge and a dashboard of its own; the page in the stack's
    browser (a second Chromium would cost seconds of CPU for nothing)."""
    link = tmp_path / "tty"
    zport, http_port = free_port(), free_port()
    async with VirtualMcu(link=link, seed=22) as mcu, Daemon("--read-only", port=link, zport=zport) as daemon:
        await daemon.connect()
        await daemon.wait_state("connected")
        argv = readme_dashboard_argv(daemon.prefix, zport, http_port)
        dash = Dashboard(daemon.prefix, zport)
        dash.http_port, dash.url = http_port, f"http://127.0.0.1:{http_port}/"
        dash.args = [dash.args[0], "-m", "mcu_bridge", "dashboard", *argv]
        browser = stack.browser
        async with dash:
            page = await browser.page(dash.url)
            state = page.get_by_test_id("bridge-state")
            await expect(state).to_have_text("connected", timeout=20_000)
            await expect(page.get_by_text("READ-ONLY")).to_be_visible()
            log = page.get_by_role("log", name="Messages")
            # Read-only still lets anyone stop the robot (the contract), not release it.
            await page.get_by_role("button", name="Emergency stop", exact=True).click()
            await expect(log).to_contain_text("software emergency stop ON")
            assert mcu.model.software_estop
            await page.get_by_role("button", name="Release emergency stop", exact=True).click()
            await expect(log).to_contain_text("Release emergency stop failed: read_only")
            await page.get_by_role("button", name="Drive back", exact=True).hover()
            await page.mouse.down()
            await expect(log).to_contain_text("drive failed: read_only")
            await page.mouse.up()
            assert mcu.model.software_estop
            await expect(page.locator('[data-value="b2v"]')).to_have_text(re.compile(r"^\d+\.\d\d$"))
            # Plots paused while the battery changes, and resumed only after
            # the bridge is gone: they show what came before it went.
            await pause_plots(page)
            mcu.set_battery(1, 10.9)
            await expect(page.locator('[data-value="b1v"]')).to_have_text(re.compile(r"^10\.(8|9)\d$"))

            # Counted from when the bridge is gone (its process has ended),
            # not from the signal: a loaded machine can take seconds to stop it.
            daemon.signal(15)
            assert await reap(daemon.proc, 15) == 0
            await expect(state).to_have_text("disconnected", timeout=2000)
            await expect(page.locator('[data-value="b2v"]')).to_have_text("—")
            await expect(page.get_by_test_id("plot-note")).to_contain_text("NOT LIVE")
            await page.get_by_role("button", name="Resume plots").click()

            async def last_battery_drawn():
                data = (await plot_data(page, "batteries"))[0]
                return bool(data) and abs(data[-1][1] - 10.9) < 0.1

            await wait_for(last_battery_drawn, what="the samples from before the bridge went, drawn on resume")
            await expect(page.get_by_test_id("plot-note")).to_contain_text("NOT LIVE")
            await open_tab(page, "PID tuner")
            await page.get_by_role("button", name="Get PID").click()
            await expect(log).to_contain_text("Get PID failed: no_reply", timeout=10_000)

            # The same bridge back on the same endpoint: the page follows it.
            async with Daemon("--read-only", port=link, zport=zport, prefix=daemon.prefix) as again:
                await again.connect()
                await expect(state).to_have_text("connected", timeout=20_000)
                await expect(page.locator('[data-value="b2v"]')).to_have_text(re.compile(r"^\d+\.\d\d$"))
            await page.close()
            assert browser.outside == []
