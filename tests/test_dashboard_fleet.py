"""`mcu-bridge dashboard --prefix '<pattern>'`: the fleet page.

Three layers, each against the real thing below it:
- the view model (dashboard/fleet.py) on a FleetSnapshot fed by hand, with
  its own clock: rows from tokens, status and telemetry;
- FleetLink (dashboard/fleet_link.py) against real bridges behind a real
  router: the rows follow the alive tokens, and each robot page's link is
  made when asked for and closed when its robot is gone and no page holds it;
- the page itself in headless Chromium, with two bridge processes on two
  simulators behind a router, and the dashboard process serving the
  pattern: the rows and their values, the per-robot emergency stop, the
  link to a robot's page (and that page's safety), and robots that leave
  and arrive."""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from urllib.parse import unquote, urljoin, urlsplit

import pytest
import pytest_asyncio
import zenoh
from browser import Browser, Dashboard
from harness import endpoint, open_session, query, unique_prefix
from playwright.async_api import expect
from procs import Daemon, Router, reap
from test_dashboard_browser import hold_and_wait_moving, is_stop, wait_connected, wait_for

from mcu_bridge.client import McuClient
from mcu_bridge.client.discovery import fleet_row
from mcu_bridge.client.fleet_snapshot import FleetSnapshot
from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.dashboard import is_pattern
from mcu_bridge.dashboard.fleet import COLUMNS, DASH, fleet_rows, robot_path
from mcu_bridge.dashboard.fleet_link import FleetLink, robot_under
from mcu_bridge.protocol import InverseKinematics, SoftwareEmergencyStop, serial_number_string
from mcu_bridge.sim import VirtualMcu

# One worker runs the module: its browser tests share one fleet (two
# bridges, a router, the dashboard and Chromium), started once.
pytestmark = [pytest.mark.timeout(180), pytest.mark.xdist_group("dashboard-fleet")]
#: The browser tests share the module's fleet, so they run in its loop.
in_the_fleet = pytest.mark.asyncio(loop_scope="module")
# Bounds, not expectations: a machine shared by many test runs can take
# seconds for what takes milliseconds alone.
expect.set_options(timeout=20_000)
#: Bound on a robot's row going or coming on the page. The target is 2 s
#: (docs/dashboard.md); a loaded machine gets a margin, and each test
#: prints the time it saw.
ROW_BOUND_S = 5.0


# --- the view model ------------------------------------------------------------------------


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def payload(doc: dict) -> zenoh.ZBytes:
    return zenoh.ZBytes(json.dumps(doc).encode())


def status_doc(prefix: str, **fields) -> dict:
    doc = {"state": "connected", "prefix": prefix, "firmware_revision": "2026-02", "serial_number": "00AB",
           "data_rate_hz": 99.94, "stalled": False, "last_error": None, "replay": None}  # fmt: skip
    return {**doc, **fields}


def data_doc(v1: float, v2: float, *, software: bool = False) -> dict:
    return {
        "battery1": {"voltage": v1, "current": 1.0},
        "battery2": {"voltage": v2, "current": 0.5},
        "software_emergency_stop_enabled": software,
        "hardware_emergency_stop_enabled": False,
        "battery_low_emergency_stop_enabled": False,
    }


def test_rows_come_with_the_token_and_go_with_its_delete():
    clock = Clock()
    snap = FleetSnapshot(status_timeout=3.0, forget=0.0, clock=clock)
    rows = lambda: fleet_rows(snap.views())  # noqa: E731
    assert rows() == []

    # Telemetry and a status under the pattern without a token: nobody listed.
    snap.status("f/r1", payload(status_doc("f/r1")))
    assert rows() == []

    snap.token("f/r1", True)
    snap.token("f/r2", True)
    (r1, r2) = rows()
    assert (r1.prefix, r1.href, r1.state, r1.detail) == ("f/r1", "/robot/f/r1", "connected", "no telemetry")
    assert r1.cells == {"firmware": "2026-02", "serial": "00AB", "rate": "99.9 Hz", "battery1": DASH,
                        "battery2": DASH, "estops": DASH}  # fmt: skip
    # A token before the first status: listed, waiting.
    assert (r2.prefix, r2.state, r2.detail) == ("f/r2", "connecting", "waiting for its first status")
    assert set(r2.cells.values()) == {DASH}

    snap.data("f/r1", payload(data_doc(12.345, 15.6, software=True)))
    (r1, _) = rows()
    assert (r1.state, r1.detail) == ("connected", "")
    assert (r1.cells["battery1"], r1.cells["battery2"], r1.cells["estops"]) == ("12.35 V", "15.60 V", "software")
    # The same values as `mcu-bridge list` computes from the same documents.
    listed = fleet_row("f/r1", status_doc("f/r1"), data_doc(12.345, 15.6, software=True))
    assert (listed["serial_number"], listed["firmware_revision"], listed["emergency_stops"]) == ("00AB", "2026-02", ["software"])

    # What the bridge says of its serial link.
    snap.status("f/r2", payload(status_doc("f/r2", state="disconnected", last_error="/dev/ttyACM0: No such file or directory")))
    assert rows()[1].state == "disconnected"
    assert rows()[1].detail == "serial link down (/dev/ttyACM0: No such file or directory)"
    snap.status("f/r2", payload(status_doc("f/r2", stalled=True)))
    assert rows()[1].state == "stalled"
    snap.status("f/r2", payload(status_doc("f/r2", replay="run.mcap")))
    assert rows()[1].state == "replay"

    # A token still live but no status for the timeout: kept, "silent", no numbers.
    clock.now += 2.9
    snap.status("f/r2", payload(status_doc("f/r2")))
    clock.now += 0.2
    (r1, r2) = rows()
    assert r1.state == "silent" and set(r1.cells.values()) == {DASH}, r1
    assert "no status for 3 s" in r1.detail
    assert r2.state == "connected"

    # The token's delete: the row goes at once, whatever the clock.
    snap.token("f/r2", False)
    assert [r.prefix for r in rows()] == ["f/r1"]
    snap.status("f/r2", payload(status_doc("f/r2")))  # a late publication of the gone bridge
    assert [r.prefix for r in rows()] == ["f/r1"]
    snap.token("f/r1", False)
    assert rows() == []


def test_a_robots_page_address_keeps_its_chunks_and_escapes_the_rest():
    assert robot_path("fleet/r1") == "/robot/fleet/r1"
    assert robot_path("site a/robot 7%") == "/robot/site%20a/robot%207%25"
    assert unquote(robot_path("site a/robot 7%")) == "/robot/site a/robot 7%"
    # Dot chunks: what a browser resolves the link to is still that robot's page.
    for prefix in ("site/./r1", "site/../r1", "./r1"):
        resolved = urlsplit(urljoin("http://127.0.0.1:8080/", robot_path(prefix))).path
        assert unquote(resolved) == "/robot/" + prefix, (prefix, resolved)
    assert [h for _, h in COLUMNS] == ["Firmware", "Serial", "Data rate", "Battery 1", "Battery 2", "Emergency stops"]


def test_which_prefixes_a_pattern_serves():
    assert is_pattern("*") and is_pattern("site/**") and is_pattern("a/$*b") and not is_pattern("site/r1")
    assert robot_under("*", "r1") and not robot_under("*", "a/b")
    assert robot_under("site/**", "site/a/b") and robot_under("site/*", "site/robot 7%")
    assert not robot_under("site/*", "other/r1")
    for bad in ("site/*", "site/**", "site/r$*", "site//r1", "site/r1/"):  # patterns and broken keys are no robot
        assert not robot_under("site/**", bad), bad


def test_the_model_and_the_zenoh_side_need_no_nicegui():
    code = "import sys; sys.modules['nicegui'] = None; import mcu_bridge.dashboard.fleet, mcu_bridge.dashboard.fleet_link"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr


# --- FleetLink against real bridges ---------------------------------------------------------


async def wait_rows(fleet: FleetLink, pred, timeout: float = 15.0, what: str = "rows"):
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        rows = fleet_rows(fleet.snapshot.views())
        if pred(rows):
            return rows
        assert loop.time() < deadline, f"{what}: {rows}"
        await asyncio.sleep(0.02)


def by_prefix(rows) -> dict:
    return {r.prefix: r for r in rows}


async def test_fleet_link_rows_follow_the_tokens_and_links_close_when_unused():
    group = unique_prefix("fleetlink")
    async with Router() as router:
        via = ["--mode", "client", "--connect", endpoint(router.zport)]
        async with (
            Daemon("--simulate", *via, prefix=f"{group}/r1", expect_exit=-9) as r1,
            Daemon("--simulate", "--read-only", *via, prefix=f"{group}/r2") as r2,
        ):
            for d in (r1, r2):
                await d.connect(router.zport)
                await d.wait_state("connected")
            fleet = FleetLink(McuClient(f"{group}/*", connect=[endpoint(router.zport)], timeout=3.0, validate=False))
            await fleet.start()
            try:
                rows = await wait_rows(
                    fleet,
                    lambda rows: (
                        {r.prefix: r.state for r in rows} == {r1.prefix: "connected", r2.prefix: "connected"}
                        and all(r.cells["battery1"] != DASH for r in rows)
                    ),
                    what="both robots, with telemetry",
                )
                for d in (r1, r2):
                    _, status = await query(d.session, f"{d.prefix}/status")
                    row = by_prefix(rows)[d.prefix]
                    assert (row.cells["firmware"], row.cells["serial"]) == (status["firmware_revision"], status["serial_number"])
                assert fleet.links == {}  # none made before a page asks

                # A page holds r1's link; r1 is killed: its row goes, the link stays for the page.
                page = object()
                link = await fleet.acquire(r1.prefix, page)
                assert await fleet.acquire(r1.prefix, page) is link  # one per robot
                await wait_for(lambda: link.state().state == "connected", what="r1's link connected")
                r1.signal(signal.SIGKILL)
                assert await reap(r1.proc, 15) == -9
                t0 = time.monotonic()
                await wait_rows(fleet, lambda rows: [r.prefix for r in rows] == [r2.prefix], ROW_BOUND_S, "r1's row gone")
                print(f"SIGKILLed bridge's row gone {time.monotonic() - t0:.3f} s after its process ended")
                assert fleet.links == {r1.prefix: link}
                await wait_for(lambda: link.state().state == "disconnected", what="r1's page says disconnected")
                # The page lets go: nothing holds the link of a robot that is gone.
                await fleet.release(r1.prefix, page)
                assert fleet.links == {}
                await wait_for(lambda: all(sub._sub is None for sub in link._subs), what="r1's subscriptions undeclared")
                await wait_for(lambda: all(t.done() for t in link._tasks), what="r1's link tasks ended")

                # A page lets go of a robot that is still up: its link stays until the robot goes.
                link2 = await fleet.acquire(r2.prefix, page)
                await fleet.release(r2.prefix, page)
                assert fleet.links == {r2.prefix: link2}
                r2.signal(signal.SIGTERM)
                assert await reap(r2.proc, 15) == 0
                await wait_rows(fleet, lambda rows: rows == [], ROW_BOUND_S, "r2's row gone")
                await wait_for(lambda: fleet.links == {}, timeout=ROW_BOUND_S, what="r2's link closed with its token")
                await wait_for(lambda: all(sub._sub is None for sub in link2._subs), what="r2's subscriptions undeclared")

                # A link for a robot that never was: closed with its last page.
                ghost = await fleet.acquire(f"{group}/nobody", page)
                await fleet.release(f"{group}/nobody", page)
                assert fleet.links == {}
                await wait_for(lambda: all(sub._sub is None for sub in ghost._subs), timeout=10, what="the ghost's link closed")
            finally:
                held = await fleet.acquire(f"{group}/held", object())  # one still held at the end
                await asyncio.wait_for(fleet.close(), 15)
            assert fleet.links == {} and fleet._tasks == set() and fleet._closings == set()
            assert all(sub._sub is None for sub in held._subs)
            with pytest.raises(RuntimeError, match="shutting down"):  # nobody would close it
                await fleet.acquire(f"{group}/late", object())
            assert fleet.links == {}
            left = [t for t in asyncio.all_tasks() if t.get_name().startswith("dashboard")]
            assert left == [], left


async def test_robots_that_come_and_go_while_no_fleet_tab_is_open_are_forgotten():
    """Nobody reads the snapshot (no fleet tab open, for days maybe): the
    robots that came and went meanwhile are not kept, nor anything for them."""
    group = unique_prefix("fleetchurn")
    async with Router() as router:
        fleet = FleetLink(McuClient(f"{group}/*", connect=[endpoint(router.zport)], timeout=3.0, validate=False))
        await fleet.start()
        other = await open_session(router.zport)  # the robots' tokens, from a session of their own
        try:
            await wait_for(lambda: fleet.session_error is None, what="the fleet's session open")
            for i in range(20):
                prefix = f"{group}/r{i}"
                token = other.liveliness().declare_token(f"{prefix}/alive")
                await wait_for(lambda: fleet.snapshot.alive(prefix), what=f"{prefix}'s token seen")
                token.undeclare()
                await wait_for(lambda: not fleet.snapshot.alive(prefix), what=f"{prefix}'s token gone")
            await wait_for(lambda: fleet.snapshot._robots == {}, timeout=10, what="the gone robots forgotten")
            await wait_for(lambda: fleet._tasks == set(), timeout=10, what="the status queries ended")
            assert fleet.links == {} and fleet._viewers == {}
        finally:
            await asyncio.to_thread(other.close)
            await asyncio.wait_for(fleet.close(), 15)


# --- the page, in a browser ---------------------------------------------------------------------


@dataclass
class Robot:
    mcu: VirtualMcu
    daemon: Daemon

    @property
    def prefix(self) -> str:
        return self.daemon.prefix


@dataclass
class Fleet:
    router: Router
    group: str
    r1: Robot
    r2: Robot
    dashboard: Dashboard
    browser: Browser

    async def open(self):
        page = await self.browser.page(self.dashboard.url)
        await expect(page.get_by_test_id("fleet-pattern")).to_have_text(f"mcu-bridge · fleet {self.group}/*")
        return page


def row_of(page, prefix: str):
    return page.locator(f'tr[data-prefix="{prefix}"]')


def cell(page, prefix: str, key: str):
    return row_of(page, prefix).locator(f'[data-cell="{key}"]')


async def start_robot(stack: contextlib.AsyncExitStack, router: Router, prefix: str, link, **mcu) -> Robot:
    via = ["--mode", "client", "--connect", endpoint(router.zport)]
    m = await stack.enter_async_context(VirtualMcu(link=link, **mcu))
    d = await stack.enter_async_context(Daemon(*via, "--motion-timeout", "2", port=link, prefix=prefix))
    await d.connect(router.zport)
    await d.wait_state("connected")
    return Robot(m, d)


async def wait_telemetry(robot: Robot, timeout: float = 30.0) -> None:
    """Until the bridge has telemetry."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    while True:
        with contextlib.suppress(AssertionError, ValueError):  # no reply yet, on a loaded machine
            ok, status = await query(robot.daemon.session, f"{robot.prefix}/status", timeout=2.0)
            if ok and status["state"] == "connected" and not status["stalled"] and status["data_rate_hz"] > 0:
                return
        assert loop.time() < deadline, f"no telemetry from {robot.prefix}"
        await asyncio.sleep(0.1)


@pytest_asyncio.fixture(loop_scope="module", scope="module")
async def fleet(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("fleet")
    group = unique_prefix("fleet")
    async with Router() as router, contextlib.AsyncExitStack() as stack:
        r1 = await start_robot(stack, router, f"{group}/r1", tmp / "tty1", revision="2025-11", serial=(0x11, 0x22, 0x33),
                               battery1_voltage=11.5, seed=31)  # fmt: skip
        # No test here is about the 2026-02 boot silence: r2 skips it.
        r2 = await start_robot(stack, router, f"{group}/r2", tmp / "tty2", revision="2026-02", serial=(0xA1, 0xB2, 0xC3),
                               battery1_voltage=12.75, seed=32, boot_delay=0)  # fmt: skip
        dash = await stack.enter_async_context(Dashboard(f"{group}/*", router.zport))
        browser = await stack.enter_async_context(Browser())
        for r in (r1, r2):
            await wait_telemetry(r)
        yield Fleet(router, group, r1, r2, dash, browser)
        # A robot page open at the end: the shutdown closes its link too.
        # (Opened only now: a page open through the module, even with its
        # plots paused, costs a fifth of a core all along.)
        robot_page = await browser.page(dash.url.rstrip("/") + robot_path(r1.prefix))
        await wait_connected(robot_page, dash)
        assert browser.outside == [], f"the page loaded from outside this machine: {browser.outside}"
        # SIGTERM ends it cleanly with exit 0, links and all, well within the
        # bound (reap kills it after); the log says the links closed.
        t0 = time.monotonic()
        dash.proc.terminate()
        code = await reap(dash.proc, 15)
        print(f"dashboard exited {code} {time.monotonic() - t0:.2f} s after SIGTERM")
        out = dash.output()
        print("dashboard log:", out[-3000:])
        assert code == 0 and "Traceback" not in out, out[-3000:]
        assert re.search(r"fleet closed \(\d+ robot links?\)", out), out[-3000:]
        await robot_page.close()


@in_the_fleet
async def test_both_robots_listed_with_their_mcus_values(fleet: Fleet):
    page = await fleet.open()
    await expect(page.get_by_test_id("fleet-count")).to_have_text("2 robots")
    for robot, firmware, volts in ((fleet.r1, "2025-11", 11.5), (fleet.r2, "2026-02", 12.75)):
        serial = serial_number_string(*robot.mcu.model.serial)
        await expect(cell(page, robot.prefix, "state")).to_have_text("connected")
        await expect(cell(page, robot.prefix, "serial")).to_have_text(serial)
        await expect(cell(page, robot.prefix, "firmware")).to_have_text(firmware)
        await expect(cell(page, robot.prefix, "rate")).to_have_text(re.compile(r"^\d+\.\d Hz$"))
        await expect(cell(page, robot.prefix, "estops")).to_have_text("none")
        # The battery follows the MCU's: its source voltage, less the sag of the logic current.
        shown = await cell(page, robot.prefix, "battery1").inner_text()
        assert re.fullmatch(r"\d+\.\d\d V", shown) and abs(float(shown.split()[0]) - volts) < 0.15, (robot.prefix, shown)
        # The link: the robot's page, its prefix escaped chunk by chunk.
        link = row_of(page, robot.prefix).get_by_role("link", name=robot.prefix, exact=True)
        await expect(link).to_have_attribute("href", robot_path(robot.prefix))
    # Rows in prefix order, one per robot.
    assert await page.locator("tbody tr").evaluate_all("rs => rs.map(r => r.dataset.prefix)") == [fleet.r1.prefix, fleet.r2.prefix]

    # Live: the value on the page follows the MCU's battery.
    fleet.r2.mcu.set_battery(1, 10.25)
    await expect(cell(page, fleet.r2.prefix, "battery1")).to_have_text(re.compile(r"^10\.(1|2|3)\d V$"))
    fleet.r2.mcu.set_battery(1, 12.75)
    await page.close()


@in_the_fleet
async def test_emergency_stop_on_a_row_reaches_that_robot_only(fleet: Fleet):
    r1, r2 = fleet.r1, fleet.r2
    page = await fleet.open()
    n2 = len(r2.mcu.commands)
    waiter = asyncio.create_task(r1.mcu.wait_for_command(lambda c: isinstance(c, SoftwareEmergencyStop), timeout=20))
    await row_of(page, r1.prefix).get_by_role("button", name="Emergency stop", exact=True).click()
    try:
        assert (await waiter).enabled is True
        # Engaged, as r1's own telemetry says to a client of its own.
        with Subscription(r1.daemon.session, f"{r1.prefix}/data") as sub:
            deadline = asyncio.get_running_loop().time() + 10
            while not json.loads((await sub.next(5)).payload.to_bytes())["software_emergency_stop_enabled"]:
                assert asyncio.get_running_loop().time() < deadline, "r1's data never said software e-stop"
        log = page.get_by_role("log", name="Messages")
        await expect(log).to_contain_text(f"{r1.prefix}: software emergency stop ON")
        await expect(cell(page, r1.prefix, "estops")).to_have_text("software")
        # The query to r1 has been answered (the message above): nothing went to r2,
        # and r2's telemetry after it still says off.
        assert not any(isinstance(c, SoftwareEmergencyStop) for _, c in r2.mcu.commands[n2:])
        assert r2.mcu.model.software_estop is False
        with Subscription(r2.daemon.session, f"{r2.prefix}/data") as sub:
            assert json.loads((await sub.next(5)).payload.to_bytes())["software_emergency_stop_enabled"] is False
        await expect(cell(page, r2.prefix, "estops")).to_have_text("none")
    finally:
        ok, _ = await query(r1.daemon.session, f"{r1.prefix}/cmd/software_emergency_stop", {"enabled": False})
        assert ok
    await expect(cell(page, r1.prefix, "estops")).to_have_text("none")
    await page.close()


@in_the_fleet
async def test_a_failed_emergency_stop_is_shown_and_a_frozen_bridge_is_silent(fleet: Fleet, tmp_path):
    """A bridge without its MCU refuses the e-stop (not_connected): the page
    says so. A frozen bridge (SIGSTOP) keeps its token until Zenoh's lease
    ends, but its status stops: its row stays, "silent", with no numbers."""
    via = ["--mode", "client", "--connect", endpoint(fleet.router.zport)]
    page = await fleet.open()
    async with Daemon(*via, port=str(tmp_path / "no-such-port"), prefix=f"{fleet.group}/r0") as r0:
        await r0.connect(fleet.router.zport)
        await expect(cell(page, r0.prefix, "state")).to_have_text("disconnected")
        await expect(cell(page, r0.prefix, "detail")).to_contain_text("no-such-port: No such file or directory")
        await row_of(page, r0.prefix).get_by_role("button", name="Emergency stop", exact=True).click()
        log = page.get_by_role("log", name="Messages")
        await expect(log).to_contain_text(f"Emergency stop {r0.prefix} failed: not_connected")
    await expect(row_of(page, f"{fleet.group}/r0")).to_have_count(0, timeout=ROW_BOUND_S * 1000)

    r2 = fleet.r2
    await expect(cell(page, r2.prefix, "state")).to_have_text("connected")
    r2.daemon.signal(signal.SIGSTOP)
    try:
        await expect(cell(page, r2.prefix, "state")).to_have_text("silent", timeout=20_000)
        await expect(cell(page, r2.prefix, "serial")).to_have_text(DASH)
        await expect(cell(page, r2.prefix, "battery1")).to_have_text(DASH)
    finally:
        r2.daemon.signal(signal.SIGCONT)
    await expect(cell(page, r2.prefix, "state")).to_have_text("connected", timeout=20_000)
    await page.close()


@in_the_fleet
async def test_the_link_opens_that_robots_page_which_stops_the_pad_when_closed(fleet: Fleet):
    r1, r2 = fleet.r1, fleet.r2
    page = await fleet.open()
    await row_of(page, r1.prefix).get_by_role("link", name=r1.prefix, exact=True).click()
    await page.wait_for_url(f"**{robot_path(r1.prefix)}")
    await expect(page.get_by_test_id("robot-prefix")).to_have_text(f"mcu-bridge · {r1.prefix}")
    await wait_connected(page, fleet.dashboard)
    await expect(page.get_by_test_id("serial-number")).to_have_text(f"serial {serial_number_string(*r1.mcu.model.serial)}")
    await expect(page.get_by_text("firmware 2025-11")).to_be_visible()
    await expect(page.get_by_role("link", name="← all robots")).to_have_attribute("href", "/")

    # Today's safety: the pad drives r1 while held, and closing the tab stops it.
    n2 = len(r2.mcu.commands)
    _, before = await query(r1.daemon.session, f"{r1.prefix}/status")
    await hold_and_wait_moving(r1, page, "Drive forward")
    stop = asyncio.create_task(r1.mcu.wait_for_command(is_stop, timeout=20))
    await page.close()  # with the button still held
    await stop
    await wait_for(lambda: r1.mcu.model.motors_target_velocity == [0.0] * 4, what="r1's wheels stopped")
    _, after = await query(r1.daemon.session, f"{r1.prefix}/status")
    assert after["watchdog_stops"] == before["watchdog_stops"], "the page stopped it, not the bridge's watchdog"
    assert not any(isinstance(c, InverseKinematics) for _, c in r2.mcu.commands[n2:]), "r2 was driven"

    # A prefix the pattern does not cover is no robot's page.
    other = await fleet.browser.page(fleet.dashboard.url.rstrip("/") + robot_path(f"{fleet.group}-x/r1"))
    await expect(other.get_by_test_id("no-robot")).to_contain_text("is not a robot's prefix under")
    await other.close()
    # Nor is one with a dot chunk, which the browser must not resolve to r1's page.
    dotted = f"{fleet.group}/./r1"
    other = await fleet.browser.page(fleet.dashboard.url.rstrip("/") + robot_path(dotted))
    await expect(other.get_by_test_id("no-robot")).to_contain_text(f"{dotted!r} is not a robot's prefix under")
    await other.close()


@in_the_fleet
async def test_robots_leave_and_arrive_within_the_bound(fleet: Fleet):
    """Last: it stops r2. A bridge stopped (SIGTERM) or killed (SIGKILL)
    loses its row; one started later gets one, under a prefix that needs
    escaping in its link."""
    page = await fleet.open()
    await expect(page.get_by_test_id("fleet-count")).to_have_text("2 robots")
    # r1's button, as the browser has it: robots coming and going around r1
    # leave its row alone (a row drawn anew would drop a click already on
    # its way to the old one).
    r1_button = await row_of(page, fleet.r1.prefix).get_by_role("button", name="Emergency stop", exact=True).element_handle()
    r2 = fleet.r2
    r2.daemon.signal(signal.SIGTERM)
    assert await reap(r2.daemon.proc, 15) == 0
    t0 = time.monotonic()
    await expect(row_of(page, r2.prefix)).to_have_count(0, timeout=ROW_BOUND_S * 1000)
    print(f"stopped bridge's row gone {time.monotonic() - t0:.3f} s after its process ended")
    await expect(page.get_by_test_id("fleet-count")).to_have_text("1 robot")
    assert await r1_button.evaluate("b => b.isConnected"), "r1's row was drawn anew when r2 left"

    r3_prefix = f"{fleet.group}/r 3%"  # before r1 in prefix order: its row goes above r1's
    via = ["--mode", "client", "--connect", endpoint(fleet.router.zport)]
    loop = asyncio.get_running_loop()
    arrived = loop.create_future()

    def on_token(sample):  # on Zenoh's thread: the time it reached this process, to the loop
        if sample.kind == zenoh.SampleKind.PUT:
            at = time.monotonic()
            loop.call_soon_threadsafe(lambda: arrived.done() or arrived.set_result(at))

    # The test's own view of r3's token, to time the page against.
    tokens = fleet.r1.daemon.session.liveliness().declare_subscriber(f"{r3_prefix}/alive", on_token, history=True)
    async with Daemon("--simulate", *via, prefix=r3_prefix, expect_exit=-9) as r3:
        try:
            r3_alive = await asyncio.wait_for(arrived, 30)
            await expect(row_of(page, r3_prefix)).to_have_count(1, timeout=ROW_BOUND_S * 1000)
            print(f"new bridge's row shown {time.monotonic() - r3_alive:.3f} s after its token reached the test")
        finally:
            tokens.undeclare()
        assert await page.locator("tbody tr").evaluate_all("rs => rs.map(r => r.dataset.prefix)") == [r3_prefix, fleet.r1.prefix]
        assert await r1_button.evaluate("b => b.isConnected"), "r1's row was drawn anew when r3 came"
        await expect(cell(page, r3_prefix, "state")).to_have_text("connected", timeout=20_000)
        await expect(row_of(page, r3_prefix).get_by_role("link", name=r3_prefix, exact=True)).to_have_attribute(
            "href", f"/robot/{fleet.group}/r%203%25"
        )
        robot_page = await fleet.browser.page(fleet.dashboard.url.rstrip("/") + robot_path(r3_prefix))
        await expect(robot_page.get_by_test_id("robot-prefix")).to_have_text(f"mcu-bridge · {r3_prefix}")
        await wait_connected(robot_page, fleet.dashboard)
        await robot_page.close()

        r3.signal(signal.SIGKILL)
        assert await reap(r3.proc, 15) == -9
        t0 = time.monotonic()
        await expect(row_of(page, r3_prefix)).to_have_count(0, timeout=ROW_BOUND_S * 1000)
        print(f"SIGKILLed bridge's row gone {time.monotonic() - t0:.3f} s after its process ended")
    await expect(page.get_by_test_id("fleet-count")).to_have_text("1 robot")
    await expect(row_of(page, fleet.r1.prefix)).to_have_count(1)
    await page.close()
