"""The PID tuner's step test: a velocity step on one motor, its response
drawn against the target, and rise time, overshoot and steady-state error
computed from the MCU's own telemetry. StepPanel is the UI; StepTest runs
one step and always stops the motor at the end, or as soon as the page
stops confirming that it is there (drive_panel.HOLD_TIMEOUT_S)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Awaitable, Callable

from nicegui import ui

from ..client import McuError
from ..protocol import McuData
from .analysis import decimate_minmax, step_metrics
from .drive_panel import HOLD_TIMEOUT_S
from .live import RobotLink
from .widgets import LEVELS, MOTORS, WHEEL_COLORS, ChartUpdates, Messages, line_chart

log = logging.getLogger("mcu_bridge.dashboard")

RATE_HZ = 10.0
#: A step's duration (s), in the widget and on the server alike.
MIN_DURATION_S, MAX_DURATION_S = 0.2, 30.0


def clamp_duration(seconds: float) -> tuple[float | None, str | None]:
    """The duration a step may run for `seconds` (None: not a number), and
    what to tell the user when that is not `seconds`. The widget keeps to
    the limits too, but only the server's check holds against whatever arrives."""
    if not math.isfinite(seconds):
        return None, f"step test: the duration must be a number of seconds, not {seconds}"
    clamped = min(MAX_DURATION_S, max(MIN_DURATION_S, seconds))
    if clamped == seconds:
        return seconds, None
    return clamped, f"step test: {seconds:g} s is outside {MIN_DURATION_S:g}..{MAX_DURATION_S:g} s; running {clamped:g} s"


class StepPanel:
    """`level_speeds()` is each PID level's speed as the MCU has it (None
    while unknown); `before_start()` ends anything else that drives."""

    def __init__(
        self,
        link: RobotLink,
        messages: Messages,
        chart_updates: ChartUpdates,
        *,
        level_speeds: Callable[[], list[float] | None],
        before_start: Callable[[], Awaitable[None]],
    ) -> None:
        self.link = link
        self.messages = messages
        self.chart_updates = chart_updates
        self._level_speeds = level_speeds
        self._before_start = before_start
        self.step: StepTest | None = None

    @property
    def running(self) -> bool:
        return self.step is not None and self.step.running

    def build(self) -> None:
        ui.label("Step test").classes("font-bold")
        with ui.row().classes("gap-2 items-end"):
            self.motor = ui.select({m: f"motor {m + 1}" for m in range(MOTORS)}, value=0, label="motor").props('dense aria-label="Step test motor"').classes("w-28")
            self.level = ui.select({lv: f"level {lv + 1}" for lv in range(LEVELS)}, value=0, label="level").props('dense aria-label="Step test level"').classes("w-28")
            self.custom = ui.checkbox("custom velocity").props('aria-label="Use a custom step velocity"')
            self.velocity = ui.number("velocity rad/s", value=2.0).props('dense aria-label="Step velocity (rad/s)"').classes("w-28")
            self.duration = ui.number("seconds", value=3.0, min=MIN_DURATION_S, max=MAX_DURATION_S).props('dense aria-label="Step test duration (s)"').classes("w-24")
            # data-hold: the page confirms, from the click on, that it is still there (drive_panel.HOLD_JS).
            ui.button("Run step test", on_click=self.run).props('data-hold="step"')
            ui.button("Stop step test", on_click=self.stop).props("outline")
        self.result = ui.label("").classes("font-mono text-sm").props('data-testid="step-result"')
        self.chart = line_chart("step: target vs actual", [("target", WHEEL_COLORS[0]), ("actual", WHEEL_COLORS[1])], y_name="rad/s", height="220px")
        self.chart.options["xAxis"].update({"min": 0, "max": None})
        self.chart.props('data-plot="step"')
        ui.on("mcub_hold", self.heartbeat)

    def heartbeat(self) -> None:
        if self.step is not None:
            self.step.heartbeat()

    def _page_holds(self, on: bool) -> None:
        """Start or end the page's confirmations (it starts them itself on the click)."""
        self.messages.client.run_javascript(f"window.mcubHold && mcubHold('step', {'true' if on else 'false'})")

    async def run(self) -> None:
        try:
            await self._run()
        finally:
            if not self.running:  # refused: the page need not confirm anything
                self._page_holds(False)

    async def _run(self) -> None:
        if self.running:
            self.messages.push("a step test is already running")
            return
        motor = int(self.motor.value)
        if self.custom.value:
            if self.velocity.value is None:
                self.messages.push("step test: enter a velocity")
                return
            velocity = float(self.velocity.value)
        else:
            speeds = self._level_speeds()
            if speeds is None:
                self.messages.push("step test: get the PID first (the level's speed comes from it), or use a custom velocity")
                return
            velocity = float(speeds[int(self.level.value)])
        if velocity == 0:
            self.messages.push("step test: the velocity must not be 0")
            return
        try:  # the duration is clamped there, whatever the widget let through
            step = StepTest(self.link, self.messages, motor, velocity, float(self.duration.value or 3.0), on_done=self._show_result, hold_timeout=HOLD_TIMEOUT_S)
        except ValueError as e:
            self.messages.push(str(e))
            return
        await self._before_start()
        self.step = step
        self.result.text = f"running: motor {motor + 1} at {velocity:g} rad/s for {step.duration:g} s"
        self._page_holds(True)  # after any end of an earlier step's, in the page's order
        step.start()

    async def stop(self) -> None:
        if self.step is not None:
            await self.step.finish(aborted=True)

    def refresh(self) -> None:
        step = self.step
        if step is None or step.drawn == len(step.t):
            return
        pts_a = decimate_minmax(step.t, step.actual, 300)
        pts_t = decimate_minmax(step.t, step.target, 300)
        self.chart_updates.set_option(
            self.chart,
            {"series": [{"data": [[round(a, 3), round(b, 3)] for a, b in pts_t]}, {"data": [[round(a, 3), round(b, 3)] for a, b in pts_a]}]},
        )
        step.drawn = len(step.t)

    def _show_result(self, step: StepTest, aborted: bool) -> None:
        self._page_holds(False)
        self.refresh()
        self.chart_updates.flush()
        if len(step.t) < 2:
            self.result.text = "step test: no telemetry for the step (is the bridge connected, the e-stop off?)"
            return
        target = step.target[-1] or step.velocity
        m = step_metrics(step.t, step.actual, target)
        rise = f"{m.rise_time_s:.3f} s" if m.rise_time_s is not None else "not reached"
        self.result.text = (
            f"{'stopped early · ' if aborted else ''}motor {step.motor + 1} step to {target:g} rad/s: rise time {rise} · "
            f"overshoot {m.overshoot_pct:.1f} % · steady-state error {m.steady_state_error:+.3f} rad/s ({m.samples} samples)"
        )


class StepTest:
    """A velocity step on one motor: the `motor` command at 10 Hz (so the
    bridge's watchdog is fed) for `duration` s (clamped: clamp_duration),
    recording target and actual from the MCU's own telemetry; then the motor
    is stopped and `on_done` told. Time zero is the first sample whose target
    shows the step.

    With `hold_timeout`, the step also needs heartbeat() at least that often
    (the page confirms that it is still there): without them (a browser
    frozen, a network gone quiet, before any socket timeout notices) it ends
    at once, aborted, and no further step command is sent."""

    def __init__(
        self,
        link: RobotLink,
        messages: Messages,
        motor: int,
        velocity: float,
        duration: float,
        *,
        on_done: Callable[[StepTest, bool], None],
        hold_timeout: float | None = None,
    ) -> None:
        self.link = link
        self.messages = messages
        self.motor = motor
        self.velocity = velocity
        clamped, note = clamp_duration(duration)
        if clamped is None:
            raise ValueError(note)
        if note:
            messages.push(note)
        self.duration = clamped
        self._on_done = on_done
        self.hold_timeout = hold_timeout
        self._last_beat = 0.0
        self.lapsed = False  # ended because the heartbeats stopped
        self.sent = 0  # step commands sent
        self.t: list[float] = []
        self.actual: list[float] = []
        self.target: list[float] = []
        self._t0: float | None = None
        self.drawn = 0
        self.running = False
        self._task: asyncio.Task | None = None
        self._finished = False

    def _listener(self, t: float, d: McuData) -> None:
        target = d.motors_target_velocity[self.motor]
        if self._t0 is None:
            if target == 0:
                return
            self._t0 = t
        self.t.append(t - self._t0)
        self.target.append(target)
        self.actual.append(d.motors_actual_velocity[self.motor])

    def heartbeat(self) -> None:
        self._last_beat = asyncio.get_running_loop().time()

    def _stale(self, now: float) -> bool:
        return self.hold_timeout is not None and now - self._last_beat >= self.hold_timeout

    def start(self) -> None:
        self.running = True
        self.heartbeat()
        self.link.listeners.append(self._listener)
        self._task = asyncio.create_task(self._run(), name="step test")

    async def _run(self) -> None:
        client = self.link.client
        loop = asyncio.get_running_loop()
        end = loop.time() + self.duration
        next_at = loop.time()
        aborted = False
        try:
            while (now := loop.time()) < end:
                # Before every command: a page that no longer confirms gets none through.
                if self._stale(now):
                    aborted = self.lapsed = True
                    log.warning("step test: the page stopped confirming that it is there; stopping")
                    self.messages.push("step test stopped: the page stopped answering (a frozen tab, or a network that paused for half a second)")
                    break
                if now >= next_at:
                    await client.motor(self.motor, self.velocity)
                    self.sent += 1
                    # On a late tick, send now rather than bunching up to catch up.
                    next_at = max(next_at + 1.0 / RATE_HZ, loop.time())
                # Awake for the next command, the end, or the moment the heartbeats are late.
                wake = min(next_at, end)
                if self.hold_timeout is not None:
                    wake = min(wake, self._last_beat + self.hold_timeout)
                await asyncio.sleep(max(0.0, wake - loop.time()))
        except McuError as e:
            self.messages.push(f"step test failed: {e.code}: {e.message}")
        except asyncio.CancelledError:
            pass
        await self.finish(aborted=aborted)

    async def finish(self, *, aborted: bool) -> None:
        if self._finished:
            return
        self._finished = True
        self.running = False
        task = self._task
        if task is not None and task is not asyncio.current_task():
            task.cancel()
        client = self.link.client
        # motor 0 disarms the watchdog for this wheel; the stop makes sure of every wheel.
        await self.messages.command("step test stop", lambda: client.motor(self.motor, 0.0))
        await self.messages.command("step test stop", client.stop)
        with contextlib.suppress(ValueError):
            self.link.listeners.remove(self._listener)
        self._on_done(self, aborted)
