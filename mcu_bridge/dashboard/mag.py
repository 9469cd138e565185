"""Magnetometer calibration (2026-02 firmware): the MCU's current
calibration, the raw readings collected while the robot is turned, drawn
in three planes, their hard- and soft-iron fit, and sending it to the MCU."""

from __future__ import annotations

from nicegui import ui

from ..protocol import McuData, McuMagCalibrationData
from .analysis import MagFit, fit_magnetometer
from .live import RobotLink
from .widgets import GRID_TOP, ChartUpdates, Messages

MAG_MAX_SAMPLES = 20_000
MAG_DRAWN = 600


class MagPanel:
    def __init__(self, link: RobotLink, messages: Messages, chart_updates: ChartUpdates) -> None:
        self.link = link
        self.messages = messages
        self.chart_updates = chart_updates
        self.samples: list[tuple[float, float, float]] = []
        self.collecting = False
        self._dirty = False  # stopped since the last redraw

    def build(self) -> None:
        with ui.row().classes("gap-2 items-center"):
            ui.button("Get calibration", on_click=self.get_calibration)
            ui.button("Start collecting", on_click=self.start)
            ui.button("Stop collecting", on_click=self.stop).props("outline")
            self.soft = ui.checkbox("include soft-iron scale", value=True).props('aria-label="Include the soft-iron scale"')
            ui.button("Send calibration", on_click=self.send)
        self.current = ui.label("current: —").classes("font-mono text-xs").props('data-testid="mag-current"')
        self.fit_label = ui.label("turn the robot slowly through every heading (and tip it if you can) while collecting").classes(
            "font-mono text-xs"
        ).props('data-testid="mag-fit"')
        with ui.grid(columns=3).classes("w-full gap-2"):
            self.charts = []
            for a, b in (("x", "y"), ("y", "z"), ("x", "z")):
                c = ui.echart(
                    {
                        "animation": False,
                        "title": {"text": f"{a.upper()}{b.upper()} µT", "top": 4, "textStyle": {"fontSize": 12}},
                        "grid": {"left": 40, "right": 8, "top": GRID_TOP, "bottom": 24},
                        "xAxis": {"type": "value", "scale": True, "axisLabel": {"margin": 10}},
                        "yAxis": {"type": "value", "scale": True},
                        "series": [{"type": "scatter", "symbolSize": 3, "data": []}],
                    }
                ).style("height: 220px")
                c.props(f'data-plot="mag-{a}{b}"')
                self.charts.append(c)

    async def get_calibration(self) -> None:
        cal = await self.messages.command("get_mag_calibration", self.link.get_mag_calibration)
        if isinstance(cal, McuMagCalibrationData):
            m = cal.soft_iron_matrix
            self.current.text = (
                f"current: hard_iron_max {[round(v, 3) for v in cal.hard_iron_max]} hard_iron_min {[round(v, 3) for v in cal.hard_iron_min]} "
                f"soft_iron {[round(v, 4) for v in m]}"
            )

    def _listener(self, t: float, d: McuData) -> None:
        if d.imu is not None and len(self.samples) < MAG_MAX_SAMPLES:
            a = d.imu.magnetometer
            self.samples.append((a.x, a.y, a.z))

    def start(self) -> None:
        status = self.link.status
        if status is not None and status.firmware_revision == "2025-11":
            self.messages.push("magnetometer: the 2025-11 firmware has no IMU")
            return
        self.samples = []
        if not self.collecting:
            self.link.listeners.append(self._listener)
        self.collecting = True
        self.fit_label.text = "collecting: turn the robot through every heading"

    def stop(self) -> None:
        if self.collecting:
            self.link.listeners.remove(self._listener)
        self.collecting = False
        self._dirty = True

    def _fit(self) -> MagFit | None:
        if len(self.samples) < 2:
            return None
        return fit_magnetometer(self.samples, soft_iron=bool(self.soft.value))

    def refresh(self) -> None:
        if not (self.collecting or self._dirty):
            return
        self._dirty = False
        s = self.samples
        step = max(1, len(s) // MAG_DRAWN)
        drawn = s[::step]
        for chart, (a, b) in zip(self.charts, ((0, 1), (1, 2), (0, 2))):
            self.chart_updates.set_option(chart, {"series": [{"data": [[round(p[a], 2), round(p[b], 2)] for p in drawn]}]})
        fit = self._fit()
        if fit is None:
            self.fit_label.text = f"{len(s)} samples"
            return
        self.fit_label.text = (
            f"{fit.samples} samples · offset {[round(v, 2) for v in fit.offset]} µT · max {[round(v, 2) for v in fit.hard_iron_max]} "
            f"min {[round(v, 2) for v in fit.hard_iron_min]} · soft-iron diag {[round(fit.soft_iron_matrix[4 * k], 3) for k in range(3)]}"
        )

    async def send(self) -> None:
        fit = self._fit()
        if fit is None:
            self.messages.push("magnetometer: collect samples first")
            return
        await self.messages.command(
            "set_mag_calibration",
            lambda: self.link.client.set_mag_calibration(fit.hard_iron_max, fit.hard_iron_min, fit.soft_iron_matrix),
            done=f"magnetometer calibration sent ({fit.samples} samples)",
        )
