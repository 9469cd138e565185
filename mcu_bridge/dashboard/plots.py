"""The live plots: each wheel's target and actual velocity and both
batteries over the last HISTORY_S seconds. RobotLink keeps every sample;
only the drawing is thinned (min/max per bucket, so spikes stay visible).
A wheel's y axis spans at least +-1 rad/s (analysis.velocity_axis).
"Pause plots" holds the curves still for reading (and spares the browser
their redraws); the samples keep coming into the buffers, so "Resume
plots" draws the last HISTORY_S seconds, the paused ones included."""

from __future__ import annotations

from nicegui import ui

from .analysis import decimate_minmax, velocity_axis
from .live import HISTORY_S, BridgeState, RobotLink
from .widgets import MOTORS, WHEEL_COLORS, ChartUpdates, line_chart

PLOT_BUCKETS = 100  # per series: <= 200 points drawn out of 1,000 kept


class Plots:
    def __init__(self, link: RobotLink, chart_updates: ChartUpdates) -> None:
        self.link = link
        self.chart_updates = chart_updates
        self._drawn_newest: float | None = None
        self.skipped = 0  # redraws skipped: the browser had not applied the last one
        self.paused = False

    def build(self) -> None:
        with ui.card().classes("w-full"):
            with ui.grid(columns=2).classes("w-full gap-2"):
                self.wheel_charts = []
                for m in range(MOTORS):
                    c = line_chart(f"wheel {m + 1}", [("target", WHEEL_COLORS[0]), ("actual", WHEEL_COLORS[1])], y_name="rad/s")
                    c.props(f'data-plot="wheel{m}"')
                    self.wheel_charts.append(c)
            self.battery_chart = line_chart("batteries", [("battery 1", "#2ca02c"), ("battery 2", "#9467bd")], y_name="V", height="160px")
            self.battery_chart.options["yAxis"]["splitNumber"] = 3  # 160 px: 5 labels, not 9 touching ones
            self.battery_chart.props('data-plot="batteries"')
            with ui.row().classes("w-full items-center gap-2"):
                self.pause_button = ui.button("Pause plots", on_click=self.toggle_pause).props("flat dense no-caps")
                self.note = ui.label("").classes("text-xs text-gray-600").props('data-testid="plot-note"')

    def toggle_pause(self) -> None:
        self.paused = not self.paused
        # Its name says what a click does (no aria-pressed: a toggle's name must not change too).
        self.pause_button.text = "Resume plots" if self.paused else "Pause plots"
        self._drawn_newest = None  # a resume redraws at once, whatever the last drawing was

    def refresh(self, st: BridgeState) -> None:
        if not st.live:
            if not self.paused and not self.chart_updates.busy:
                self._draw()  # a resume after the bridge went: what came before it
            self._not_live(st)
        elif self.paused:
            text = f"PAUSED: the plots hold still; the buffer keeps the last {HISTORY_S:g} s for Resume plots"
            if self.note.text != text:
                self.note.text = text
        elif self.chart_updates.busy:
            # The browser (or this process) is not keeping up: skip this
            # redraw rather than queue it; the next one shows the same data.
            self.skipped += 1
        else:
            self._draw()

    def _draw(self) -> None:
        wheels, batt = self.link.wheels, self.link.batteries
        newest = wheels.last_time()
        if newest is None or newest == self._drawn_newest:
            return
        self._drawn_newest = newest
        t, cols = wheels.window(newest - HISTORY_S)
        x = [round(ti - newest, 3) for ti in t]  # fewer bytes on the websocket
        for m, chart in enumerate(self.wheel_charts):
            series = [[[a, round(b, 3)] for a, b in decimate_minmax(x, cols[c], PLOT_BUCKETS)] for c in (m, m + 4)]
            lo, hi, step = velocity_axis(p[1] for data in series for p in data)
            axis = {"min": lo, "max": hi, "interval": step}
            self.chart_updates.set_option(chart, {"yAxis": axis, "series": [{"data": data} for data in series]})
        bt, bcols = batt.window(newest - HISTORY_S)
        bx = [round(ti - newest, 3) for ti in bt]
        self.chart_updates.set_option(
            self.battery_chart,
            {"series": [{"data": [[a, round(b, 3)] for a, b in decimate_minmax(bx, bcols[c], PLOT_BUCKETS)]} for c in (0, 1)]},
        )
        lost = self.link.samples_lost
        self.note.text = f"plot buffer: {len(t)} samples in the last {HISTORY_S:g} s, {self.link.samples} received, {lost} lost"

    def _not_live(self, st: BridgeState) -> None:
        # The curves stay for reading, but say they are history.
        text = f"NOT LIVE ({st.detail}): the plots show the last data received"
        if self.note.text != text:
            self.note.text = text
