"""The dashboard's parts without a browser: the pure analysis (ring buffers,
decimation, step metrics, magnetometer fit), the header's state rules, and
RobotLink, DrivePad and the step test against a real bridge on the simulator."""

from __future__ import annotations

import ast
import asyncio
import math
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest
from harness import RunningBridge, endpoint, free_port, truth
from procs import Daemon

import mcu_bridge.dashboard
from mcu_bridge.client import McuClient
from mcu_bridge.common.status import BridgeStatus
from mcu_bridge.dashboard import INSTALL_HINT, parse_http
from mcu_bridge.dashboard.analysis import (
    RingBuffer,
    apply_calibration,
    decimate_minmax,
    fit_magnetometer,
    step_metrics,
    velocity_axis,
    wrap_angle,
)
from mcu_bridge.dashboard.drive import DrivePad
from mcu_bridge.dashboard.drive_panel import HOLD_TIMEOUT_S
from mcu_bridge.dashboard.live import (
    CONNECT_TIMEOUT_S,
    DATA_STALE_S,
    STATUS_STALE_S,
    RobotLink,
    bridge_state,
)
from mcu_bridge.dashboard.step import (
    MAX_DURATION_S,
    MIN_DURATION_S,
    StepTest,
    clamp_duration,
)
from mcu_bridge.protocol import InverseKinematics, Motor
from mcu_bridge.sim import VirtualMcu

# --- ring buffer and decimation ---------------------------------------------------------


def test_ring_buffer_keeps_every_sample_of_10_s_at_100_hz():
    rb = RingBuffer(1200, 2)
    for k in range(3000):
        rb.append(k / 100, (k, -k))
    assert len(rb) == 1200 and rb.total == 3000
    t = rb.times()
    assert t == [k / 100 for k in range(1800, 3000)]
    assert rb.column(0) == [float(k) for k in range(1800, 3000)]
    assert rb.last_time() == 29.99
    wt, (a, b) = rb.window(20.0)
    assert len(wt) == 1000 and a[0] == 2000 and a[-1] == 2999 and b[-1] == -2999  # nothing thinned
    rb.clear()
    assert len(rb) == 0 and rb.times() == [] and rb.last_time() is None


def test_ring_buffer_before_it_wraps():
    rb = RingBuffer(5, 1)
    for k in range(3):
        rb.append(k, (k * 10,))
    assert rb.times() == [0, 1, 2] and rb.column(0) == [0, 10, 20]
    with pytest.raises(ValueError):
        RingBuffer(0, 1)


def test_decimate_minmax_keeps_spikes_and_order():
    t = [i / 100 for i in range(1000)]
    v = [0.0] * 1000
    v[437], v[812] = 9.0, -7.0  # one-sample spikes that a stride would lose
    pts = decimate_minmax(t, v, 150)
    assert len(pts) <= 300
    assert (t[437], 9.0) in pts and (t[812], -7.0) in pts
    assert [p[0] for p in pts] == sorted(p[0] for p in pts)
    assert decimate_minmax(t[:100], v[:100], 150) == list(zip(t[:100], v[:100]))


def test_a_wheel_velocity_axis_spans_at_least_2_rad_s_and_holds_the_target():
    # A steady wheel: a target of 2.5 and an actual that wobbles by the
    # encoder's quantum. Fitted to the data, the axis would be 2.45..2.55.
    assert velocity_axis([2.5] * 50 + [2.45, 2.55, 2.48, 2.52] * 20) == (1.5, 3.5, 0.5)
    assert velocity_axis([0.0] * 10) == (-1.0, 1.0, 0.5)  # at rest
    assert velocity_axis([]) == (-1.0, 1.0, 0.5)
    assert velocity_axis([0.0, 0.0, 5.33, 5.24]) == (0.0, 6.0, 1.0)  # a step: all of it, no more than it needs
    assert velocity_axis([-7.2, 0.1], min_half_span=0.5) == (-8.0, 1.0, 1.0)
    # Whatever the data, its ends are on ticks (about 5 of them, no label
    # of an end between two ticks to sit on its neighbour's).
    for data in ([-9.7, 6.2], [0.0, 9.9], [0.2, 0.25], [-3.2, 0.1], [100.0, 101.0], [-0.3, 12.7], [-0.07, 0.04]):
        lo, hi, step = velocity_axis(data)
        n = (hi - lo) / step
        assert lo <= min(data) and max(data) <= hi and hi - lo >= 2, (data, lo, hi)
        assert abs(n - round(n)) < 1e-9 and 4 <= round(n) <= 10, (data, lo, hi, step)
        assert abs(lo / step - round(lo / step)) < 1e-9, (data, lo, step)


def test_the_heading_is_wrapped_into_minus_pi_to_pi():
    assert wrap_angle(12.27) == pytest.approx(12.27 - 4 * math.pi)
    assert f"{wrap_angle(12.27):.3f}" == "-0.296"
    assert wrap_angle(math.pi) == math.pi and wrap_angle(-math.pi) == math.pi  # (-pi, pi]
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi) and wrap_angle(-3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(-0.1) == -0.1 and wrap_angle(0.0) == 0.0
    for k in range(-400, 400):
        a = k * 0.1
        w = wrap_angle(a)
        assert -math.pi < w <= math.pi and math.remainder(w - a, math.tau) == pytest.approx(0.0, abs=1e-9)


# --- step metrics ---------------------------------------------------------------


def first_order(tau: float, target: float, final: float | None = None, n: int = 300, dt: float = 0.01):
    final = target if final is None else final
    t = [k * dt for k in range(n)]
    return t, [final * (1 - math.exp(-ti / tau)) for ti in t]


def test_rise_time_of_a_first_order_response():
    t, y = first_order(0.1, 4.0)
    m = step_metrics(t, y, 4.0)
    assert m.rise_time_s == pytest.approx(0.1 * math.log(9), abs=0.011)  # 10 % -> 90 % of a lag
    assert m.overshoot_pct == 0.0
    assert m.steady_state_error == pytest.approx(0.0, abs=1e-6)
    assert m.samples == 300


def test_overshoot_of_an_underdamped_response():
    zeta, wn = 0.3, 20.0
    wd = wn * math.sqrt(1 - zeta**2)
    phi = math.acos(zeta)
    t = [k * 0.001 for k in range(3000)]
    y = [2.0 * (1 - math.exp(-zeta * wn * ti) / math.sqrt(1 - zeta**2) * math.sin(wd * ti + phi)) for ti in t]
    m = step_metrics(t, y, 2.0)
    expected = 100 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))  # 37.2 %
    assert m.overshoot_pct == pytest.approx(expected, abs=0.2)


def test_steady_state_error_and_negative_targets():
    t, y = first_order(0.05, 5.0, final=4.5)
    m = step_metrics(t, y, 5.0)
    assert m.steady_state_error == pytest.approx(0.5, abs=1e-3)
    t, y = first_order(0.05, -5.0, final=-4.5)
    neg = step_metrics(t, y, -5.0)
    assert neg.steady_state_error == pytest.approx(-0.5, abs=1e-3)
    assert neg.rise_time_s == pytest.approx(m.rise_time_s)
    t, y = first_order(0.05, 5.0, final=3.0)
    assert step_metrics(t, y, 5.0).rise_time_s is None  # never reached 90 %
    with pytest.raises(ValueError):
        step_metrics([], [], 1.0)
    with pytest.raises(ValueError):
        step_metrics([0.0], [0.0], 0.0)


# --- magnetometer -------------------------------------------------------------------------


def ellipsoid_samples(offset, radii, n=4000, seed=3, flat=False):
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        if flat:
            u = (rng.uniform(0, 2 * math.pi), 0.0)
        else:
            u = (rng.uniform(0, 2 * math.pi), math.asin(rng.uniform(-1, 1)))
        az, el = u
        d = (math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el))
        out.append(tuple(o + r * di for o, r, di in zip(offset, radii, d)))
    return out


def test_hard_and_soft_iron_from_a_full_turn_through_every_orientation():
    offset, radii = (5.0, -3.0, 10.0), (30.0, 20.0, 25.0)
    fit = fit_magnetometer(ellipsoid_samples(offset, radii))
    assert fit.offset == pytest.approx(offset, abs=0.5)
    for a in range(3):
        assert fit.hard_iron_max[a] == pytest.approx(offset[a] + radii[a], abs=0.5)
        assert fit.hard_iron_min[a] == pytest.approx(offset[a] - radii[a], abs=0.5)
    m = fit.soft_iron_matrix
    assert [m[1], m[2], m[3], m[5], m[6], m[7]] == [0.0] * 6
    assert [m[0], m[4], m[8]] == pytest.approx([25 / 30, 25 / 20, 1.0], abs=0.02)
    # Calibrated, every reading has (about) the same magnitude: the sphere.
    norms = [math.dist((0, 0, 0), apply_calibration(s, fit)) for s in ellipsoid_samples(offset, radii, n=500, seed=9)]
    assert max(norms) / min(norms) < 1.05
    assert fit_magnetometer(ellipsoid_samples(offset, radii), soft_iron=False).soft_iron_matrix == [1, 0, 0, 0, 1, 0, 0, 0, 1]


def test_an_axis_not_turned_through_keeps_scale_1():
    fit = fit_magnetometer(ellipsoid_samples((0, 0, -40), (20, 22, 25), flat=True))
    m = fit.soft_iron_matrix
    assert m[8] == 1.0
    assert m[0] == pytest.approx(21 / 20, abs=0.02) and m[4] == pytest.approx(21 / 22, abs=0.02)
    with pytest.raises(ValueError):
        fit_magnetometer([(1, 2, 3)])


# --- header state ------------------------------------------------------------------------


def status(**kw) -> BridgeStatus:
    base = dict(
        state="connected", port="auto", device="/dev/x", serial_number="0" * 24, firmware_revision="2025-11",
        frames={}, bytes_discarded=0, resyncs=0, data_rate_hz=100.0, reconnects=0, watchdog_stops=0,
        watchdog_armed=False, uptime_s=1.0, last_frame_age_s=0.01, stalled=False, read_only=False,
        motion_timeout=0.5, commands_ok={}, commands_failed={}, invalid_requests=0, gets_retried=0,
        frames_published=0, publishes_dropped=0, last_error=None, tasks=1, open_fds=1, prefix="p", version="0",
    )  # fmt: skip
    return BridgeStatus(**{**base, **kw})


def test_header_state_rules():
    ok = dict(alive=True, connected=True, status=status(), status_age=0.2, data_age=0.01)
    assert bridge_state(**ok).state == "connected" and bridge_state(**ok).live
    assert bridge_state(**{**ok, "alive": False}).state == "disconnected"
    assert bridge_state(**{**ok, "status": None}).state == "disconnected"
    assert bridge_state(**{**ok, "status_age": STATUS_STALE_S + 0.1}).state == "disconnected"
    down = bridge_state(**{**ok, "connected": False, "status": status(state="disconnected", last_error="no such port")})
    assert down.state == "disconnected" and "no such port" in down.detail and not down.live
    assert bridge_state(**{**ok, "status": status(stalled=True)}).state == "stalled"
    stale = bridge_state(**{**ok, "data_age": DATA_STALE_S + 0.1})
    assert stale.state == "stalled" and not stale.live


def test_every_dashboard_module_says_what_it_is_for_and_fits_in_a_readers_head():
    """One module per panel: each opens with a docstring, none is over 600
    lines, no class over 350 (the page was one 589-line class)."""
    modules = sorted(Path(mcu_bridge.dashboard.__file__).parent.glob("*.py"))
    assert {"app.py", "header.py", "values.py", "drive_panel.py", "plots.py", "pid.py", "step.py", "mag.py"} <= {p.name for p in modules}
    for path in modules:
        text = path.read_text()
        tree = ast.parse(text)
        assert ast.get_docstring(tree), f"{path.name} opens with no docstring"
        assert len(text.splitlines()) <= 600, path.name
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                assert node.end_lineno - node.lineno + 1 <= 350, f"{path.name}: class {node.name}"


def test_connecting_until_the_first_word_from_the_bridge_or_a_timeout():
    """The header says "connecting" until the bridge has once been seen
    live (status, tokens, data), or CONNECT_TIMEOUT_S has passed: not a
    "disconnected" or "stalled" that the next second takes back."""
    link = RobotLink(McuClient("p", connect=[endpoint(free_port())]))  # never opened
    t0 = time.monotonic()
    assert link.state(now=t0).state == "connecting" and not link.state(now=t0).live
    link.session_error = None  # the session is open ...
    link.alive, link.status, link.status_time = True, status(), t0  # ... the status is in
    assert link.state(now=t0 + 0.1).state == "connecting"  # the tokens and a first sample are on the way
    link.connected, link.data_time = True, t0 - 1.0
    assert link.state(now=t0 + 0.15).state == "connecting"  # a first sample, then a gap: not yet "stalled"
    link.data_time = t0 + 0.1
    assert link.state(now=t0 + 0.2).state == "connected"
    # From then on, the rules of bridge_state alone: no "connecting" again.
    link.data_time = None
    assert link.state(now=t0 + 0.3).state == "stalled"

    # The bridge's own word is shown at once: its serial link is down.
    link = RobotLink(McuClient("p", connect=[endpoint(free_port())]))
    t0 = time.monotonic()
    link.session_error = None
    link.alive, link.status, link.status_time = True, status(state="disconnected", last_error="no such port"), t0
    down = link.state(now=t0 + 0.1)
    assert down.state == "disconnected" and "no such port" in down.detail

    # Nobody answers: "disconnected" after the timeout, and it says why.
    link = RobotLink(McuClient("p", connect=[endpoint(free_port())]))
    t0 = time.monotonic()
    assert link.state(now=t0 + CONNECT_TIMEOUT_S - 0.1).state == "connecting"
    gone = link.state(now=t0 + CONNECT_TIMEOUT_S + 0.1)
    assert gone.state == "disconnected" and "cannot reach Zenoh" in gone.detail


def test_http_option():
    assert parse_http("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http("[::1]:9000") == ("::1", 9000)
    for bad in ("8080", "host:", "host:0", "host:99999", ":80"):
        with pytest.raises(Exception):
            parse_http(bad)


def test_without_the_extra_one_line_says_how_to_install_it():
    code = "import sys; sys.modules['nicegui'] = None; from mcu_bridge.cli.main import main; sys.exit(main(['dashboard']))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert out.stderr.strip() == INSTALL_HINT
    assert "pip install 'mcu-bridge[dashboard]'" in INSTALL_HINT


def test_dashboard_help_lists_the_client_options():
    out = subprocess.run([sys.executable, "-m", "mcu_bridge", "dashboard", "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    for opt in ("--http", "127.0.0.1:8080", "--prefix", "--connect", "--zenoh-config", "--config"):
        assert opt in out.stdout
    assert "the bridge's TOML config file" in out.stdout  # --config means what it means for `call`


def test_dashboard_takes_prefix_and_endpoint_from_the_bridge_config(tmp_path):
    from mcu_bridge.cli.main import build_parser
    from mcu_bridge.client.settings import resolve_client_arguments

    toml = tmp_path / "bridge.toml"
    toml.write_text('prefix = "robot7/mcu"\n[zenoh]\nmode = "client"\nconnect = ["tcp/127.0.0.1:7999"]\n')
    args = resolve_client_arguments(build_parser().parse_args(["dashboard", "--config", str(toml)]))
    assert args.prefix == "robot7/mcu" and args.connect == ["tcp/127.0.0.1:7999"]


# --- against a real bridge ------------------------------------------------------------------


@pytest.mark.timeout(60)
async def test_robot_link_keeps_every_sample_and_follows_the_bridge():
    async with VirtualMcu(seed=31) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        link = RobotLink(McuClient(rb.prefix, connect=[endpoint(rb.zport)]))
        await link.start()
        try:
            async def until(cond, what):
                for _ in range(400):
                    if truth(cond()):
                        return
                    await asyncio.sleep(0.025)
                raise AssertionError(f"timed out: {what}")

            await until(lambda: link.state().state == "connected", "connected")
            await until(lambda: link.samples >= 150, "150 samples")
            assert link.serial_number and len(link.serial_number) == 24
            # Every sample that arrived is in the plot buffer; the bridge's
            # sequence numbers show none went missing on the way.
            assert link.wheels.total == link.samples == link.batteries.total
            assert link.samples_lost == 0
            t = link.wheels.times()
            assert t == sorted(t)
            mcu.faults.stalled = True
            await until(lambda: link.state().state == "stalled", "stalled")
            assert not link.state().live
            mcu.faults.stalled = False
            await until(lambda: link.state().state == "connected", "connected again")
        finally:
            await link.close()


@pytest.mark.timeout(60)
async def test_a_busy_loop_is_not_a_stalled_robot():
    """A loaded machine delays the dashboard's loop; the bridge and its
    data are fine. Zenoh keeps the samples that came meanwhile, and the
    state takes them before it judges their age, so the page says
    "connected", not "stalled"."""
    async with Daemon("--simulate") as daemon:  # its own process: it keeps publishing
        await daemon.connect()
        await daemon.wait_state("connected")
        link = RobotLink(McuClient(daemon.prefix, connect=[endpoint(daemon.zport)]))
        await link.start()
        try:
            for _ in range(800):
                if link.state().state == "connected":
                    break
                await asyncio.sleep(0.025)
            assert link.state().state == "connected"
            samples = link.samples
            time.sleep(DATA_STALE_S + 0.5)  # the loop busy elsewhere (blocking on purpose): no sample is handled
            assert link.samples == samples
            st = link.state()
            assert st.state == "connected" and st.live, st
        finally:
            await link.close()


@pytest.mark.timeout(60)
async def test_drive_pad_repeats_while_held_and_stops_once_released():
    async with VirtualMcu(seed=32) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        errors = []
        async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as client:
            pad = DrivePad(client.inverse_kinematics, errors.append, speed=0.3, turn=1.5)
            n = len(mcu.commands)
            pad.press("forward")
            pad.press("rotate_left")
            assert pad.vector() == (0.3, 0.0, 1.5)
            for _ in range(400):
                if pad.sent >= 4:
                    break
                await asyncio.sleep(0.025)
            ik = [c for _, c in mcu.commands[n:] if isinstance(c, InverseKinematics)]
            assert len(ik) >= 3 and all(c.x == pytest.approx(0.3) and c.rotation == 1.5 for c in ik)
            await pad.release("rotate_left")
            assert pad.moving and pad.vector() == (0.3, 0.0, 0.0)
            stop = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, InverseKinematics) and c.x == 0 and c.rotation == 0, timeout=5))
            await pad.release("forward")
            await stop
            assert not pad.moving and pad.stops == 1
            assert errors == []

        # With a hold timeout, a hold that is no longer confirmed stops (once)
        # and resumes when the confirmations do.
        async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as client:
            pad = DrivePad(client.inverse_kinematics, errors.append, speed=0.3, hold_timeout=0.3)
            stop = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, InverseKinematics) and c.x == 0, timeout=5))
            pad.press("back")
            await stop
            assert pad.lapses == 1 and pad.moving and pad.held == {"back"}
            sent = pad.sent
            moving = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, InverseKinematics) and c.x < 0, timeout=5))
            pad.heartbeat()
            await moving
            for _ in range(200):  # the reply comes after the MCU has the command
                if pad.sent > sent:
                    break
                await asyncio.sleep(0.01)
            assert pad.sent > sent
            await pad.release()
            assert not pad.moving and errors == []
            with pytest.raises(ValueError):
                pad.press("up")


# --- step test ------------------------------------------------------------------------


class Said:
    """The Messages panel's two calls, without a page: what it was told."""

    def __init__(self) -> None:
        self.texts: list[str] = []

    def push(self, text: str, *, error: bool = True) -> None:
        self.texts.append(text)

    async def command(self, what, call, *, done=None):
        return await call()


class Link:
    """What StepTest uses of a RobotLink: its client and its telemetry listeners."""

    def __init__(self, client: McuClient) -> None:
        self.client = client
        self.listeners: list = []


def test_a_step_duration_from_outside_the_widgets_limits_is_clamped_on_the_server_and_said():
    assert (MIN_DURATION_S, MAX_DURATION_S) == (0.2, 30.0)  # the widget's min and max are these
    assert clamp_duration(3.0) == (3.0, None)
    assert clamp_duration(30.0) == (30.0, None) and clamp_duration(0.2) == (0.2, None)
    for asked, ran in ((3600.0, 30.0), (30.5, 30.0), (0.0, 0.2), (-5.0, 0.2)):
        got, note = clamp_duration(asked)
        assert got == ran and note == f"step test: {asked:g} s is outside 0.2..30 s; running {ran:g} s", (asked, note)
    for bad in (math.nan, math.inf, -math.inf):
        got, note = clamp_duration(bad)
        assert got is None and "must be a number of seconds" in note, bad
    # StepTest, whoever calls it, runs only what the limits allow, and says so.
    said = Said()
    step = StepTest(Link(None), said, 0, 2.0, 1e6, on_done=lambda *_: None)
    assert step.duration == MAX_DURATION_S and said.texts == ["step test: 1e+06 s is outside 0.2..30 s; running 30 s"]
    with pytest.raises(ValueError, match="must be a number of seconds"):
        StepTest(Link(None), said, 0, 2.0, math.nan, on_done=lambda *_: None)


@pytest.mark.timeout(60)
async def test_a_step_test_whose_page_stops_confirming_ends_and_sends_no_further_step():
    async with VirtualMcu(seed=33) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as client:
            loop = asyncio.get_running_loop()
            said, done = Said(), asyncio.Event()
            ended: list[bool] = []
            step = StepTest(Link(client), said, 2, 3.0, 20.0, on_done=lambda _, aborted: (ended.append(aborted), done.set()), hold_timeout=HOLD_TIMEOUT_S)
            n = len(mcu.commands)
            stop = asyncio.create_task(mcu.wait_for_command(lambda c: isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0), timeout=20))
            started = loop.time()
            step.start()
            # Confirmed for a while, as a live page does, then not any more.
            while step.sent < 5 and step.running:
                step.heartbeat()
                await asyncio.sleep(0.05)
            step.heartbeat()
            last_beat = loop.time()
            await asyncio.wait_for(done.wait(), 20)
            took = loop.time() - last_beat
            await stop
            assert ended == [True] and step.lapsed and not step.running
            assert HOLD_TIMEOUT_S <= took < HOLD_TIMEOUT_S + 2.0, took
            assert loop.time() - started < 10, "the step ran on, unconfirmed"
            assert said.texts == ["step test stopped: the page stopped answering (a frozen tab, or a network that paused for half a second)"]
            sent = [c for _, c in mcu.commands[n:]]
            steps = [i for i, c in enumerate(sent) if isinstance(c, Motor) and c.velocity == 3.0]
            assert len(steps) >= 5 and all(sent[i].motor == 2 for i in steps)
            after = sent[steps[-1] + 1 :]
            assert isinstance(after[0], Motor) and (after[0].motor, after[0].velocity) == (2, 0.0), after
            assert any(isinstance(c, InverseKinematics) for c in after)
            assert mcu.model.motors_target_velocity == [0.0] * 4
