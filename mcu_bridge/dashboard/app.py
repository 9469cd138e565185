"""The dashboard page (NiceGUI). One RobotLink per process, one Page per
browser tab; everything the page sends goes through the bridge's queries.

NiceGUI serves its own Vue, Quasar, ECharts and fonts from the package, so
the page loads nothing from the internet."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from typing import Any

from nicegui import Client, app, ui

from ..client import McuError
from ..protocol import McuData, McuMagCalibrationData, McuPid
from .analysis import RingBuffer, decimate_minmax, fit_magnetometer, step_metrics
from .drive import DrivePad
from .live import HISTORY_S, RobotLink

log = logging.getLogger("mcu_bridge.dashboard")

# Header and plots; a little faster than 10 Hz so that timer and event-loop
# jitter still leave at least 10 redraws a second.
REFRESH_S = 0.09
PLOT_BUCKETS = 100  # per series: <= 200 points drawn out of 1,000 kept
#: A held drive pad stops when the page has not confirmed the hold for this
#: long (it confirms 10 times a second), as the bridge's default watchdog.
HOLD_TIMEOUT_S = 0.5
#: Messages still waiting for the socket above which a plot redraw is skipped.
OUTBOX_BACKLOG = 40
MOTORS, LEVELS = 4, 3
MAG_MAX_SAMPLES = 20_000
MAG_DRAWN = 600
DASH = "—"

WHEEL_COLORS = ("#1f77b4", "#d62728")  # target, actual

#: Every page currently open, so a shutdown can stop each drive pad.
PAGES: set[Page] = set()

PAGE_JS = """
<script>
// A page that is hidden or left can no longer see what the robot does:
// the server stops the drive pad at once.
document.addEventListener('visibilitychange', () => { if (document.hidden) emitEvent('mcub_page_hidden'); });
window.addEventListener('pagehide', () => emitEvent('mcub_page_hidden'));
window.addEventListener('blur', () => emitEvent('mcub_page_blur'));
// While a drive control is held, confirm it 10 times a second: the server
// stops the robot when these stop coming, whatever the socket says.
(() => {
  const held = new Set();
  let timer = null;
  const update = () => {
    if (held.size && !timer) timer = setInterval(() => emitEvent('mcub_hold'), 100);
    if (!held.size && timer) { clearInterval(timer); timer = null; }
  };
  const keys = new Set(['w', 'a', 's', 'd', 'q', 'e', 'arrowup', 'arrowdown', 'arrowleft', 'arrowright']);
  document.addEventListener('pointerdown', (e) => {
    const b = e.target.closest && e.target.closest('[data-drive]');
    if (b && b.dataset.drive !== 'stop') { held.add('pointer'); update(); }
  });
  for (const t of ['pointerup', 'pointercancel']) document.addEventListener(t, () => { held.delete('pointer'); update(); });
  document.addEventListener('keydown', (e) => {
    const k = (e.key || '').toLowerCase();
    if (keys.has(k) && !(e.target.closest && e.target.closest('input, textarea, select'))) { held.add(k); update(); }
  });
  document.addEventListener('keyup', (e) => { held.delete((e.key || '').toLowerCase()); update(); });
  window.addEventListener('blur', () => { held.clear(); update(); });
})();
</script>
"""


def _fmt(v: float | None, spec: str = ".3f") -> str:
    return DASH if v is None else format(v, spec)


def _line_chart(title: str, series: list[tuple[str, str]], *, y_name: str, x_name: str = "s", height: str = "190px") -> ui.echart:
    chart = ui.echart(
        {
            "animation": False,
            "title": {"text": f"{title} ({y_name})", "left": 4, "textStyle": {"fontSize": 13}},
            "tooltip": {"trigger": "axis"},
            "legend": {"top": 0, "right": 8, "itemWidth": 14},
            "grid": {"left": 40, "right": 16, "top": 30, "bottom": 24},
            "xAxis": {"type": "value", "name": x_name, "nameGap": 4, "min": -HISTORY_S, "max": 0},
            "yAxis": {"type": "value", "scale": True},
            "series": [
                {"name": n, "type": "line", "showSymbol": False, "data": [], "color": c, "lineStyle": {"width": 1.5}}
                for n, c in series
            ],
        }
    ).style(f"height: {height}; width: 100%")
    return chart


class Page:
    """One browser tab."""

    def __init__(self, link: RobotLink, client: Client) -> None:
        self.link = link
        self.client = client
        self.pad = DrivePad(self._drive_send, self._drive_error, hold_timeout=HOLD_TIMEOUT_S)
        self.values: dict[str, ui.label] = {}
        self.step: StepTest | None = None
        self.mag_samples: list[tuple[float, float, float]] = []
        self.mag_collecting = False
        self.redraws = 0

    # --- plumbing -------------------------------------------------------------------

    def message(self, text: str, *, error: bool = True) -> None:
        """Shown as a toast and kept in the Messages panel: never a silent failure."""
        stamp = time.strftime("%H:%M:%S")
        self.messages.push(f"{stamp} {text}")
        with self.client:
            ui.notify(text, type="negative" if error else "positive", position="top", timeout=4000)

    async def command(self, what: str, call: Callable[[], Awaitable[Any]], *, done: str | None = None) -> Any:
        try:
            result = await call()
        except McuError as e:
            self.message(f"{what} failed: {e.code}: {e.message}")
            return None
        except Exception as e:  # the session closing under us, for one
            self.message(f"{what} failed: {type(e).__name__}: {e}")
            return None
        if done:
            self.message(done, error=False)
        return result if result is not None else True

    async def _drive_send(self, x: float, y: float, rotation: float) -> None:
        await self.link.client.inverse_kinematics(x, y, rotation)

    def _drive_error(self, e: Exception) -> None:
        code = f"{e.code}: {e.message}" if isinstance(e, McuError) else f"{type(e).__name__}: {e}"
        self.message(f"drive failed: {code}")

    def _value(self, key: str, label: str, width: str = "4.2em") -> None:
        # Fixed widths: a number that grows a digit must not reflow the
        # column (and move the drive pad under a finger that holds it).
        with ui.row().classes("gap-1 items-baseline no-wrap"):
            ui.label(label).classes("text-gray-600 text-xs whitespace-nowrap")
            self.values[key] = (
                ui.label(DASH).classes("font-mono text-sm whitespace-nowrap").style(f"min-width: {width}").props(f'data-value="{key}"')
            )

    def _set(self, key: str, text: str) -> None:
        lab = self.values[key]
        if lab.text != text:
            lab.text = text

    # --- layout ----------------------------------------------------------------------

    def build(self) -> None:
        ui.add_head_html(PAGE_JS)
        ui.page_title(f"mcu-bridge {self.link.prefix}")
        with ui.header().classes("bg-slate-800 items-center gap-4 py-2 px-4 flex-wrap"):
            ui.label(f"mcu-bridge · {self.link.prefix}").classes("text-lg font-bold")
            with ui.column().classes("gap-0 items-start"):
                self.state_badge = ui.label("disconnected").classes("px-2 py-1 rounded font-bold bg-red-700").props(
                    'data-testid="bridge-state" role="status"'
                )
                self.state_detail = ui.label("").classes("text-xs text-gray-300 truncate max-w-[16rem]")
            with ui.column().classes("gap-0 text-xs"):
                self.hdr_serial = ui.label("serial —").props('data-testid="serial-number"')
                self.hdr_fw = ui.label("firmware —")
            with ui.column().classes("gap-0 text-xs"):
                self.hdr_rate = ui.label("data — Hz").props('data-testid="data-rate"')
                self.hdr_watchdog = ui.label("watchdog —")
            ui.space()
            ui.button("Emergency stop", color="red", on_click=self.estop_on).props("no-caps").classes("text-xl px-8 py-3 font-bold")
            ui.button("Release emergency stop", color="green-8", on_click=self.estop_off).props("no-caps").classes("px-4 py-3")

        with ui.row().classes("w-full gap-4 items-start no-wrap max-lg:flex-wrap"):
            with ui.column().classes("gap-3 w-96 shrink-0"):
                self._build_pad()
                self._build_values()
                with ui.card().classes("w-full"):
                    ui.label("Messages").classes("font-bold")
                    self.messages = ui.log(max_lines=30).classes("h-28 text-xs").props('aria-label="Messages" role="log"')
            with ui.column().classes("gap-3 grow min-w-0"):
                self._build_plots()
                with ui.tabs().classes("w-full") as tabs:
                    t_pid = ui.tab("PID tuner")
                    t_mag = ui.tab("Magnetometer calibration")
                with ui.tab_panels(tabs, value=t_pid, animated=False).classes("w-full"):
                    with ui.tab_panel(t_pid):
                        self._build_pid()
                    with ui.tab_panel(t_mag):
                        self._build_mag()

        ui.timer(REFRESH_S, self.refresh)
        ui.on("mcub_page_hidden", self._page_gone)
        ui.on("mcub_page_blur", self._page_blur)
        ui.on("mcub_hold", lambda: self.pad.heartbeat())
        self.client.on_disconnect(self._page_gone)
        PAGES.add(self)
        self.client.on_delete(self._deleted)
        ui.timer(0.2, self.get_pid_quietly, once=True)

    def _build_values(self) -> None:
        with ui.card().classes("w-full gap-1"):
            with ui.row().classes("w-full items-center"):
                ui.label("Live values").classes("font-bold")
                self.live_note = ui.label("no data").classes("text-xs text-red-700")
            ui.label("pose (transform)").classes("text-xs font-bold mt-1")
            with ui.row().classes("gap-3"):
                for k, lab in (("tx", "x m"), ("ty", "y m"), ("tr", "rot rad")):
                    self._value(k, lab)
            ui.label("forward kinematics").classes("text-xs font-bold")
            with ui.row().classes("gap-3"):
                for k, lab in (("fx", "x m/s"), ("fy", "y m/s"), ("fr", "rot rad/s")):
                    self._value(k, lab)
            ui.label("wheels: target / desired / actual rad/s, CCR").classes("text-xs font-bold")
            with ui.grid(columns="4em repeat(4, 4.5em)").classes("gap-x-2 gap-y-0 text-xs"):
                for head in ("", "target", "desired", "actual", "CCR"):
                    ui.label(head).classes("text-gray-600")
                for m in range(MOTORS):
                    ui.label(f"wheel {m + 1}").classes("text-gray-600")
                    for k in ("wt", "wd", "wa", "wc"):
                        self.values[f"{k}{m}"] = ui.label(DASH).classes("font-mono").props(f'data-value="{k}{m}"')
            ui.label("batteries").classes("text-xs font-bold")
            for b in (1, 2):
                with ui.row().classes("gap-3"):
                    self._value(f"b{b}v", f"battery {b} V")
                    self._value(f"b{b}c", "A")
            ui.label("emergency stops").classes("text-xs font-bold")
            with ui.row().classes("gap-3"):
                self._value("es_sw", "software", width="2em")
                self._value("es_hw", "hardware", width="2em")
                self._value("es_bat", "battery low", width="2em")
            ui.label("IMU (2026-02 firmware)").classes("text-xs font-bold")
            for k, lab in (("acc", "accel m/s²"), ("gyr", "gyro rad/s"), ("mag", "mag µT")):
                self._value(k, lab, width="14em")

    def _build_pad(self) -> None:
        with ui.card().classes("w-full"):
            ui.label("Drive (hold; keys W A S D, Q E rotate)").classes("font-bold")
            with ui.row().classes("items-center gap-2"):
                ui.number("speed m/s", value=0.2, min=0, max=1.0, step=0.05, on_change=lambda e: setattr(self.pad, "speed", float(e.value or 0))).props(
                    'aria-label="Drive speed (m/s)" dense'
                ).classes("w-28")
                ui.number("turn rad/s", value=1.0, min=0, max=4.0, step=0.1, on_change=lambda e: setattr(self.pad, "turn", float(e.value or 0))).props(
                    'aria-label="Drive turn rate (rad/s)" dense'
                ).classes("w-28")
            layout = [
                ("rotate_left", "↺", "Rotate left"), ("forward", "▲", "Drive forward"), ("rotate_right", "↻", "Rotate right"),
                ("left", "◀", "Drive left"), (None, "■", "Stop driving"), ("right", "▶", "Drive right"),
                (None, "", ""), ("back", "▼", "Drive back"), (None, "", ""),
            ]  # fmt: skip
            with ui.grid(columns=3).classes("gap-1"):
                for direction, glyph, name in layout:
                    if not name:
                        ui.label("")
                        continue
                    b = ui.button(glyph).props(f'aria-label="{name}" data-drive="{direction or "stop"}"').classes("w-16 h-12 text-lg")
                    if direction is None:
                        b.on("click", lambda: self.pad.stop())
                        continue
                    b.on("pointerdown", lambda d=direction: self.pad.press(d))
                    for ev in ("pointerup", "pointerleave", "pointercancel"):
                        b.on(ev, lambda d=direction: self.pad.release(d))
            self.pad_state = ui.label("not moving").classes("text-xs").props('data-testid="drive-state"')
        keys = {"w": "forward", "arrowup": "forward", "s": "back", "arrowdown": "back", "a": "left", "arrowleft": "left",
                "d": "right", "arrowright": "right", "q": "rotate_left", "e": "rotate_right"}  # fmt: skip

        async def on_key(e) -> None:
            d = keys.get(str(e.key.name).lower())
            if d is None or e.action.repeat:
                return
            if e.action.keydown:
                self.pad.press(d)
            elif e.action.keyup:
                await self.pad.release(d)

        # Not ignored on buttons: after a click on the pad, the keys still drive.
        ui.keyboard(on_key=on_key, ignore=["input", "select", "textarea"])

    def _build_plots(self) -> None:
        with ui.card().classes("w-full"):
            with ui.grid(columns=2).classes("w-full gap-2"):
                self.wheel_charts = []
                for m in range(MOTORS):
                    c = _line_chart(f"wheel {m + 1}", [("target", WHEEL_COLORS[0]), ("actual", WHEEL_COLORS[1])], y_name="rad/s")
                    c.props(f'data-plot="wheel{m}"')
                    self.wheel_charts.append(c)
            self.battery_chart = _line_chart("batteries", [("battery 1", "#2ca02c"), ("battery 2", "#9467bd")], y_name="V", height="160px")
            self.battery_chart.props('data-plot="batteries"')
            self.plot_note = ui.label("").classes("text-xs text-gray-600").props('data-testid="plot-note"')

    def _build_pid(self) -> None:
        with ui.row().classes("gap-2 items-center"):
            ui.button("Get PID", on_click=self.get_pid)
            ui.button("Save PID to flash", on_click=self.confirm_save).props("outline")
            self.pid_note = ui.label("").classes("text-xs")
        self.gain_inputs: dict[tuple[str, int, int], ui.number] = {}
        with ui.grid(columns=8).classes("gap-1 items-center text-sm mt-2"):
            for head in ("level", "motor", "P", "I", "D", "", "", ""):
                ui.label(head).classes("font-bold")
            for level in range(LEVELS):
                for m in range(MOTORS):
                    ui.label(f"{level + 1}")
                    ui.label(f"{m + 1}")
                    for g in ("p", "i", "d"):
                        n = ui.number(value=None, format="%.6g").props(f'dense outlined aria-label="{g.upper()} level {level + 1} motor {m + 1}"').classes("w-24")
                        self.gain_inputs[(g, level, m)] = n
                    ui.button("Apply", on_click=lambda lv=level, mo=m: self.apply_pid(lv, mo)).props(
                        f'dense aria-label="Apply PID level {level + 1} motor {m + 1}"'
                    )
                    ui.label("")
                    ui.label("")
        with ui.row().classes("gap-2 items-end mt-3"):
            self.speed_inputs = [
                ui.number(f"level {lv + 1} speed rad/s", value=None, format="%.6g").props(f'dense outlined aria-label="PID speed level {lv + 1} (rad/s)"').classes("w-32")
                for lv in range(LEVELS)
            ]
            ui.button("Set PID speed", on_click=self.apply_pid_speed).props("dense")
        with ui.row().classes("gap-2 items-end mt-2"):
            self.max_inputs = [
                ui.number(f"motor {m + 1} max rad/s", value=None, format="%.6g").props(f'dense outlined aria-label="Maximum speed motor {m + 1} (rad/s)"').classes("w-32")
                for m in range(MOTORS)
            ]
            ui.button("Set maximum speeds", on_click=self.apply_max_speed).props("dense")
            ui.label("(this also stops the robot)").classes("text-xs text-gray-600")
        with ui.dialog() as self.save_dialog, ui.card():
            ui.label("Save the PID gains, PID speeds and maximum speeds to the MCU's flash?")
            with ui.row():
                ui.button("Save", on_click=self.save_pid)
                ui.button("Cancel", on_click=self.save_dialog.close).props("flat")

        ui.separator().classes("my-3")
        ui.label("Step test").classes("font-bold")
        with ui.row().classes("gap-2 items-end"):
            self.step_motor = ui.select({m: f"motor {m + 1}" for m in range(MOTORS)}, value=0, label="motor").props('dense aria-label="Step test motor"').classes("w-28")
            self.step_level = ui.select({lv: f"level {lv + 1}" for lv in range(LEVELS)}, value=0, label="level").props('dense aria-label="Step test level"').classes("w-28")
            self.step_custom = ui.checkbox("custom velocity").props('aria-label="Use a custom step velocity"')
            self.step_velocity = ui.number("velocity rad/s", value=2.0).props('dense aria-label="Step velocity (rad/s)"').classes("w-28")
            self.step_duration = ui.number("seconds", value=3.0, min=0.2, max=30).props('dense aria-label="Step test duration (s)"').classes("w-24")
            ui.button("Run step test", on_click=self.run_step)
            ui.button("Stop step test", on_click=self.stop_step).props("outline")
        self.step_result = ui.label("").classes("font-mono text-sm").props('data-testid="step-result"')
        self.step_chart = _line_chart("step: target vs actual", [("target", WHEEL_COLORS[0]), ("actual", WHEEL_COLORS[1])], y_name="rad/s", height="220px")
        self.step_chart.options["xAxis"].update({"min": 0, "max": None})
        self.step_chart.props('data-plot="step"')

    def _build_mag(self) -> None:
        with ui.row().classes("gap-2 items-center"):
            ui.button("Get calibration", on_click=self.get_mag)
            ui.button("Start collecting", on_click=self.mag_start)
            ui.button("Stop collecting", on_click=self.mag_stop).props("outline")
            self.mag_soft = ui.checkbox("include soft-iron scale", value=True).props('aria-label="Include the soft-iron scale"')
            ui.button("Send calibration", on_click=self.mag_send)
        self.mag_current = ui.label("current: —").classes("font-mono text-xs").props('data-testid="mag-current"')
        self.mag_fit_label = ui.label("turn the robot slowly through every heading (and tip it if you can) while collecting").classes(
            "font-mono text-xs"
        ).props('data-testid="mag-fit"')
        with ui.grid(columns=3).classes("w-full gap-2"):
            self.mag_charts = []
            for a, b in (("x", "y"), ("y", "z"), ("x", "z")):
                c = ui.echart(
                    {
                        "animation": False,
                        "title": {"text": f"{a.upper()}{b.upper()} µT", "textStyle": {"fontSize": 12}},
                        "grid": {"left": 40, "right": 8, "top": 26, "bottom": 24},
                        "xAxis": {"type": "value", "scale": True},
                        "yAxis": {"type": "value", "scale": True},
                        "series": [{"type": "scatter", "symbolSize": 3, "data": []}],
                    }
                ).style("height: 220px")
                c.props(f'data-plot="mag-{a}{b}"')
                self.mag_charts.append(c)

    # --- periodic refresh --------------------------------------------------------------

    def refresh(self) -> None:
        link = self.link
        st = link.state()
        if self.state_badge.text != st.state:
            self.state_badge.text = st.state
            color = {"connected": "bg-green-700", "stalled": "bg-amber-600"}.get(st.state, "bg-red-700")
            self.state_badge.classes(replace=f"px-2 py-1 rounded font-bold {color}")
        self.state_detail.text = st.detail
        status = link.status
        self.hdr_serial.text = f"serial {link.serial_number or DASH}"
        self.hdr_fw.text = f"firmware {status.firmware_revision if status and status.firmware_revision else DASH}"
        if status is not None and st.state != "disconnected":
            self.hdr_rate.text = f"data {status.data_rate_hz:.1f} Hz" if st.live else "data 0 Hz (no telemetry)"
            armed = "armed" if status.watchdog_armed else "idle"
            wd = f"off" if status.motion_timeout == 0 else f"{armed}, {status.motion_timeout:g} s, {status.watchdog_stops} stops"
            self.hdr_watchdog.text = f"watchdog {wd}" + (" · READ-ONLY" if status.read_only else "")
        else:
            self.hdr_rate.text = "data — Hz"
            self.hdr_watchdog.text = "watchdog —"
        self.pad_state.text = f"moving {self.pad.vector()}" if self.pad.moving else "not moving"
        # Numbers are read, not watched: 5 a second is enough and halves the
        # page updates (the plots, below, redraw at 10 Hz). Going stale shows at once.
        if self.redraws % 2 == 0 or not st.live:
            self._refresh_values(link.data if st.live else None)
        self.live_note.text = "" if st.live else f"not live: {st.detail}"
        if not st.live:
            self._plots_not_live(st)
        elif self._backlog() > OUTBOX_BACKLOG:
            # The browser (or this process) is not keeping up: skip this
            # redraw rather than queue it; the next one shows the same data.
            self.skipped += 1
        else:
            self._refresh_plots()
        if self.step is not None:
            self._refresh_step()
        if self.mag_collecting or self._mag_dirty:
            self._refresh_mag()
        self.redraws += 1

    _mag_dirty = False
    skipped = 0

    def _backlog(self) -> int:
        outbox = getattr(self.client, "outbox", None)
        return len(getattr(outbox, "messages", ()))

    def _refresh_values(self, d: McuData | None) -> None:
        s = self._set
        if d is None:
            for key in self.values:
                s(key, DASH)
            return
        t, f = d.transform, d.forward_kinematic
        s("tx", f"{t.x:.3f}"), s("ty", f"{t.y:.3f}"), s("tr", f"{t.rotation:.3f}")
        s("fx", f"{f.x:.3f}"), s("fy", f"{f.y:.3f}"), s("fr", f"{f.rotation:.3f}")
        for m in range(MOTORS):
            s(f"wt{m}", f"{d.motors_target_velocity[m]:.2f}")
            s(f"wd{m}", f"{d.motors_desired_velocity[m]:.2f}")
            s(f"wa{m}", f"{d.motors_actual_velocity[m]:.2f}")
            s(f"wc{m}", str(d.motors_ccr[m]))
        s("b1v", f"{d.battery1.voltage:.2f}"), s("b1c", f"{d.battery1.current:.2f}")
        s("b2v", f"{d.battery2.voltage:.2f}"), s("b2c", f"{d.battery2.current:.2f}")
        onoff = lambda b: "ON" if b else "off"  # noqa: E731
        s("es_sw", onoff(d.software_emergency_stop_enabled))
        s("es_hw", onoff(d.hardware_emergency_stop_enabled))
        s("es_bat", onoff(d.battery_low_emergency_stop_enabled))
        if d.imu is None:
            for k in ("acc", "gyr", "mag"):
                s(k, "not on this firmware")
        else:
            for k, ax in (("acc", d.imu.accelerometer), ("gyr", d.imu.gyroscope), ("mag", d.imu.magnetometer)):
                s(k, f"{ax.x:.2f} {ax.y:.2f} {ax.z:.2f}")

    def _refresh_plots(self) -> None:
        wheels, batt = self.link.wheels, self.link.batteries
        newest = wheels.last_time()
        if newest is None or newest == self._drawn_newest:
            return
        self._drawn_newest = newest
        t, cols = wheels.window(newest - HISTORY_S)
        x = [round(ti - newest, 3) for ti in t]  # fewer bytes on the websocket
        for m, chart in enumerate(self.wheel_charts):
            series = [{"data": [[a, round(b, 3)] for a, b in decimate_minmax(x, cols[c], PLOT_BUCKETS)]} for c in (m, m + 4)]
            chart.run_chart_method("setOption", {"series": series})
        bt, bcols = batt.window(newest - HISTORY_S)
        bx = [round(ti - newest, 3) for ti in bt]
        self.battery_chart.run_chart_method(
            "setOption", {"series": [{"data": [[a, round(b, 3)] for a, b in decimate_minmax(bx, bcols[c], PLOT_BUCKETS)]} for c in (0, 1)]}
        )
        lost = self.link.samples_lost
        self.plot_note.text = f"plot buffer: {len(t)} samples in the last {HISTORY_S:g} s, {self.link.samples} received, {lost} lost"

    def _plots_not_live(self, st) -> None:
        # The curves stay for reading, but say they are history.
        text = f"NOT LIVE ({st.detail}): the plots show the last data received"
        if self.plot_note.text != text:
            self.plot_note.text = text

    _drawn_newest: float | None = None

    # --- safety ----------------------------------------------------------------------

    async def estop_on(self) -> None:
        # The e-stop goes out first; the pad's own hold is ended before it
        # (no further motion is sent) and its stop follows.
        moving = self.pad.moving
        self.pad.held.clear()
        await self.command("Emergency stop", lambda: self.link.client.software_emergency_stop(True), done="software emergency stop ON")
        if moving:
            await self.pad.stop()
        if self.step is not None and self.step.running:
            await self.stop_step()

    async def estop_off(self) -> None:
        await self.command(
            "Release emergency stop", lambda: self.link.client.software_emergency_stop(False), done="software emergency stop released"
        )

    async def _page_gone(self) -> None:
        # Hidden, closed or disconnected: whoever was holding the pad no longer is.
        if self.pad.moving or self.pad.held:
            await self.pad.stop()
        if self.step is not None and self.step.running:
            await self.stop_step()

    async def _deleted(self) -> None:
        PAGES.discard(self)
        self.mag_stop()
        await self._page_gone()

    async def _page_blur(self) -> None:
        # Focus left the page: a key held now will never report its release here.
        if self.pad.moving:
            await self.pad.stop()

    async def shutdown(self) -> None:
        await self._page_gone()

    # --- PID ---------------------------------------------------------------------------

    async def get_pid_quietly(self) -> None:
        # Fetched on load; a bridge that is not up yet is already shown in the header.
        try:
            self._show_pid(await self.link.get_pid())
        except Exception as e:
            self.pid_note.text = f"PID not fetched on load ({getattr(e, 'code', type(e).__name__)}); use Get PID"

    async def get_pid(self) -> None:
        pid = await self.command("Get PID", self.link.get_pid)
        if isinstance(pid, McuPid):
            self._show_pid(pid)

    def _show_pid(self, pid: McuPid) -> None:
        for level in range(LEVELS):
            for m in range(MOTORS):
                for g in ("p", "i", "d"):
                    self.gain_inputs[(g, level, m)].value = getattr(pid, g)[level][m]
        for lv in range(LEVELS):
            self.speed_inputs[lv].value = pid.pid_speed[lv]
        for m in range(MOTORS):
            self.max_inputs[m].value = pid.motors_maximum_speed[m]
        self.pid_speed = list(pid.pid_speed)
        self.pid_note.text = f"PID read from the MCU at {time.strftime('%H:%M:%S')}"

    pid_speed: list[float] | None = None

    async def apply_pid(self, level: int, motor: int) -> None:
        vals = [self.gain_inputs[(g, level, motor)].value for g in ("p", "i", "d")]
        if any(v is None for v in vals):
            self.message(f"set_pid level {level + 1} motor {motor + 1}: fill in P, I and D first")
            return
        p, i, d = (float(v) for v in vals)
        await self.command(
            f"set_pid level {level + 1} motor {motor + 1}",
            lambda: self.link.client.set_pid(motor, level, p, i, d),
            done=f"set_pid level {level + 1} motor {motor + 1}: P {p:g} I {i:g} D {d:g} sent",
        )

    async def apply_pid_speed(self) -> None:
        vals = [n.value for n in self.speed_inputs]
        if any(v is None for v in vals):
            self.message("set_pid_speed: fill in all three levels first")
            return
        speeds = [float(v) for v in vals]
        if await self.command("set_pid_speed", lambda: self.link.client.set_pid_speed(speeds), done=f"set_pid_speed {speeds} sent"):
            self.pid_speed = speeds

    async def apply_max_speed(self) -> None:
        vals = [n.value for n in self.max_inputs]
        if any(v is None for v in vals):
            self.message("set_motor_maximum_speed: fill in all four motors first")
            return
        speeds = [float(v) for v in vals]
        await self.command(
            "set_motor_maximum_speed", lambda: self.link.client.set_motor_maximum_speed(speeds), done=f"maximum speeds {speeds} sent"
        )

    def confirm_save(self) -> None:
        self.save_dialog.open()

    async def save_pid(self) -> None:
        self.save_dialog.close()
        await self.command("save_pid", self.link.client.save_pid, done="PID settings saved to flash")

    # --- step test -----------------------------------------------------------------

    async def run_step(self) -> None:
        if self.step is not None and self.step.running:
            self.message("a step test is already running")
            return
        motor = int(self.step_motor.value)
        if self.step_custom.value:
            if self.step_velocity.value is None:
                self.message("step test: enter a velocity")
                return
            velocity = float(self.step_velocity.value)
        else:
            if self.pid_speed is None:
                self.message("step test: get the PID first (the level's speed comes from it), or use a custom velocity")
                return
            velocity = float(self.pid_speed[int(self.step_level.value)])
        duration = float(self.step_duration.value or 3.0)
        if velocity == 0:
            self.message("step test: the velocity must not be 0")
            return
        await self.pad.stop() if self.pad.moving else None
        self.step = StepTest(self, motor, velocity, duration)
        self.step_result.text = f"running: motor {motor + 1} at {velocity:g} rad/s for {duration:g} s"
        self.step.start()

    async def stop_step(self) -> None:
        if self.step is not None:
            await self.step.finish(aborted=True)

    def _refresh_step(self) -> None:
        step = self.step
        if step.drawn == len(step.t):
            return
        pts_a = decimate_minmax(step.t, step.actual, 300)
        pts_t = decimate_minmax(step.t, step.target, 300)
        self.step_chart.run_chart_method(
            "setOption",
            {"series": [{"data": [[round(a, 3), round(b, 3)] for a, b in pts_t]}, {"data": [[round(a, 3), round(b, 3)] for a, b in pts_a]}]},
        )
        step.drawn = len(step.t)

    # --- magnetometer -------------------------------------------------------------

    async def get_mag(self) -> None:
        cal = await self.command("get_mag_calibration", self.link.get_mag_calibration)
        if isinstance(cal, McuMagCalibrationData):
            m = cal.soft_iron_matrix
            self.mag_current.text = (
                f"current: hard_iron_max {[round(v, 3) for v in cal.hard_iron_max]} hard_iron_min {[round(v, 3) for v in cal.hard_iron_min]} "
                f"soft_iron {[round(v, 4) for v in m]}"
            )

    def _mag_listener(self, t: float, d: McuData) -> None:
        if d.imu is not None and len(self.mag_samples) < MAG_MAX_SAMPLES:
            a = d.imu.magnetometer
            self.mag_samples.append((a.x, a.y, a.z))

    def mag_start(self) -> None:
        status = self.link.status
        if status is not None and status.firmware_revision == "2025-11":
            self.message("magnetometer: the 2025-11 firmware has no IMU")
            return
        self.mag_samples = []
        if not self.mag_collecting:
            self.link.listeners.append(self._mag_listener)
        self.mag_collecting = True
        self.mag_fit_label.text = "collecting: turn the robot through every heading"

    def mag_stop(self) -> None:
        if self.mag_collecting:
            self.link.listeners.remove(self._mag_listener)
        self.mag_collecting = False
        self._mag_dirty = True

    def _mag_fit(self):
        if len(self.mag_samples) < 2:
            return None
        return fit_magnetometer(self.mag_samples, soft_iron=bool(self.mag_soft.value))

    def _refresh_mag(self) -> None:
        self._mag_dirty = False
        s = self.mag_samples
        step = max(1, len(s) // MAG_DRAWN)
        drawn = s[::step]
        for chart, (a, b) in zip(self.mag_charts, ((0, 1), (1, 2), (0, 2))):
            chart.run_chart_method("setOption", {"series": [{"data": [[round(p[a], 2), round(p[b], 2)] for p in drawn]}]})
        fit = self._mag_fit()
        if fit is None:
            self.mag_fit_label.text = f"{len(s)} samples"
            return
        self.mag_fit_label.text = (
            f"{fit.samples} samples · offset {[round(v, 2) for v in fit.offset]} µT · max {[round(v, 2) for v in fit.hard_iron_max]} "
            f"min {[round(v, 2) for v in fit.hard_iron_min]} · soft-iron diag {[round(fit.soft_iron_matrix[4 * k], 3) for k in range(3)]}"
        )

    async def mag_send(self) -> None:
        fit = self._mag_fit()
        if fit is None:
            self.message("magnetometer: collect samples first")
            return
        await self.command(
            "set_mag_calibration",
            lambda: self.link.client.set_mag_calibration(fit.hard_iron_max, fit.hard_iron_min, fit.soft_iron_matrix),
            done=f"magnetometer calibration sent ({fit.samples} samples)",
        )


class StepTest:
    """A velocity step on one motor: the `motor` command at 10 Hz (so the
    bridge's watchdog is fed) for `duration` s, recording target and actual
    from the MCU's own telemetry; then the motor is stopped and the metrics
    computed. Time zero is the first sample whose target shows the step."""

    def __init__(self, page: Page, motor: int, velocity: float, duration: float) -> None:
        self.page = page
        self.motor = motor
        self.velocity = velocity
        self.duration = duration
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
        self.page.link.listeners.append(self._listener)
        self._task = asyncio.create_task(self._run(), name="step test")

    async def _run(self) -> None:
        client = self.page.link.client
        loop = asyncio.get_running_loop()
        end = loop.time() + self.duration
        try:
            while loop.time() < end:
                await client.motor(self.motor, self.velocity)
                await asyncio.sleep(min(0.1, max(0.0, end - loop.time())))
        except McuError as e:
            self.page.message(f"step test failed: {e.code}: {e.message}")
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
        page = self.page
        # motor 0 disarms the watchdog for this wheel; the stop makes sure of every wheel.
        await page.command("step test stop", lambda: page.link.client.motor(self.motor, 0.0))
        await page.command("step test stop", page.link.client.stop)
        with _suppress_value_error():
            page.link.listeners.remove(self._listener)
        page._refresh_step()
        if len(self.t) < 2:
            page.step_result.text = "step test: no telemetry for the step (is the bridge connected, the e-stop off?)"
            return
        target = self.target[-1] or self.velocity
        m = step_metrics(self.t, self.actual, target)
        rise = f"{m.rise_time_s:.3f} s" if m.rise_time_s is not None else "not reached"
        page.step_result.text = (
            f"{'stopped early · ' if aborted else ''}motor {self.motor + 1} step to {target:g} rad/s: rise time {rise} · "
            f"overshoot {m.overshoot_pct:.1f} % · steady-state error {m.steady_state_error:+.3f} rad/s ({m.samples} samples)"
        )


class _suppress_value_error:
    def __enter__(self):
        return self

    def __exit__(self, et, e, tb):
        return et is ValueError


# --- the server ---------------------------------------------------------------------------


def serve(link: RobotLink, host: str, port: int) -> None:
    """Run the web server (blocking) until SIGINT/SIGTERM."""

    @app.on_startup
    async def _start() -> None:
        await link.start()

    @app.on_shutdown
    async def _stop() -> None:
        for page in list(PAGES):
            await page.shutdown()
        await link.close()

    @ui.page("/")
    async def index(client: Client) -> None:
        Page(link, client).build()

    ui.run(
        host=host,
        port=port,
        title=f"mcu-bridge {link.prefix}",
        reload=False,
        show=False,
        show_welcome_message=False,
        favicon="🤖",
        uvicorn_logging_level="warning",
        # The socket's own timeouts scale with this (ping every 8 s, 4 s to
        # answer): generous, so a busy browser is not reloaded; the drive
        # pad does not rely on them (see HOLD_TIMEOUT_S).
        reconnect_timeout=10.0,
    )
