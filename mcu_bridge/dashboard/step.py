"""The PID tuner's step test: a velocity step on one motor, its response
drawn against the target, and rise time, overshoot and steady-state error
computed from the MCU's own telemetry. StepPanel is the UI; StepTest runs
one step and always stops the motor at the end."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Awaitable, Callable

from nicegui import ui

from ..client import McuError
from ..protocol import McuData
from .analysis import decimate_minmax, step_metrics
from .live import RobotLink
from .widgets import LEVELS, MOTORS, WHEEL_COLORS, ChartUpdates, Messages, line_chart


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
            self.duration = ui.number("seconds", value=3.0, min=0.2, max=30).props('dense aria-label="Step test duration (s)"').classes("w-24")
            ui.button("Run step test", on_click=self.run)
            ui.button("Stop step test", on_click=self.stop).props("outline")
        self.result = ui.label("").classes("font-mono text-sm").props('data-testid="step-result"')
        self.chart = line_chart("step: target vs actual", [("target", WHEEL_COLORS[0]), ("actual", WHEEL_COLORS[1])], y_name="rad/s", height="220px")
        self.chart.options["xAxis"].update({"min": 0, "max": None})
        self.chart.props('data-plot="step"')

    async def run(self) -> None:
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
        duration = float(self.duration.value or 3.0)
        if velocity == 0:
            self.messages.push("step test: the velocity must not be 0")
            return
        await self._before_start()
        self.step = StepTest(self.link, self.messages, motor, velocity, duration, on_done=self._show_result)
        self.result.text = f"running: motor {motor + 1} at {velocity:g} rad/s for {duration:g} s"
        self.step.start()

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
    bridge's watchdog is fed) for `duration` s, recording target and actual
    from the MCU's own telemetry; then the motor is stopped and `on_done`
    told. Time zero is the first sample whose target shows the step."""

    def __init__(
        self,
        link: RobotLink,
        messages: Messages,
        motor: int,
        velocity: float,
        duration: float,
        *,
        on_done: Callable[[StepTest, bool], None],
    ) -> None:
        self.link = link
        self.messages = messages
        self.motor = motor
        self.velocity = velocity
        self.duration = duration
        self._on_done = on_done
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

    def start(self) -> None:
        self.running = True
        self.link.listeners.append(self._listener)
        self._task = asyncio.create_task(self._run(), name="step test")

    async def _run(self) -> None:
        client = self.link.client
        loop = asyncio.get_running_loop()
        end = loop.time() + self.duration
        try:
            while loop.time() < end:
                await client.motor(self.motor, self.velocity)
                await asyncio.sleep(min(0.1, max(0.0, end - loop.time())))
        except McuError as e:
            self.messages.push(f"step test failed: {e.code}: {e.message}")
        except asyncio.CancelledError:
            pass
        await self.finish(aborted=False)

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
