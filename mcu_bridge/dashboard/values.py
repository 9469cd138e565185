"""The Live values panel: the newest telemetry sample as numbers (pose,
with the heading in (-pi, pi], forward kinematics, each wheel, batteries,
emergency stops, IMU), or a dash in every field when the data is not current."""

from __future__ import annotations

from nicegui import ui

from ..protocol import McuData
from .analysis import wrap_angle
from .widgets import DASH, MOTORS


class LiveValues:
    def __init__(self) -> None:
        self.values: dict[str, ui.label] = {}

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

    def build(self) -> None:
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

    def refresh_note(self, live: bool, detail: str) -> None:
        self.live_note.text = "" if live else f"not live: {detail}"

    def refresh(self, d: McuData | None) -> None:
        """The numbers of `d`, or a dash everywhere (None: not current)."""
        s = self._set
        if d is None:
            for key in self.values:
                s(key, DASH)
            return
        t, f = d.transform, d.forward_kinematic
        s("tx", f"{t.x:.3f}"), s("ty", f"{t.y:.3f}"), s("tr", f"{wrap_angle(t.rotation):.3f}")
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
