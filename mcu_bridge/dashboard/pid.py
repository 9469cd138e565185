"""The PID tuner's settings, as the upstream ChassisTuner has them: gains
per level and motor, each level's speed (`pid_speed`), each motor's maximum
speed, and saving them to the MCU's flash behind a confirmation. The step
test under them is step.py's."""

from __future__ import annotations

import time

from nicegui import ui

from ..protocol import McuPid
from .live import RobotLink
from .widgets import LEVELS, MOTORS, Messages


class PidPanel:
    def __init__(self, link: RobotLink, messages: Messages) -> None:
        self.link = link
        self.messages = messages
        #: Each level's speed as last read from or sent to the MCU (None: not known yet).
        self.pid_speed: list[float] | None = None
        self.gain_inputs: dict[tuple[str, int, int], ui.number] = {}

    def build(self) -> None:
        with ui.row().classes("gap-2 items-center"):
            ui.button("Get PID", on_click=self.get_pid)
            ui.button("Save PID to flash", on_click=self.confirm_save).props("outline")
            self.note = ui.label("").classes("text-xs")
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

    async def get_pid_quietly(self) -> None:
        # Fetched on load; a bridge that is not up yet is already shown in the header.
        try:
            pid = await self.link.get_pid()
        except Exception as e:
            self.note.text = f"PID not fetched on load ({getattr(e, 'code', type(e).__name__)}); use Get PID"
            return
        # On a slow machine the answer can come after the user has typed
        # (or clicked Get PID): it fills only what is still empty.
        self._show_pid(pid, only_empty=True)

    async def get_pid(self) -> None:
        pid = await self.messages.command("Get PID", self.link.get_pid)
        if isinstance(pid, McuPid):
            self._show_pid(pid)

    def _show_pid(self, pid: McuPid, *, only_empty: bool = False) -> None:
        def show(field: ui.number, value: float) -> None:
            if not (only_empty and field.value is not None):
                field.value = value

        for level in range(LEVELS):
            for m in range(MOTORS):
                for g in ("p", "i", "d"):
                    show(self.gain_inputs[(g, level, m)], getattr(pid, g)[level][m])
        for lv in range(LEVELS):
            show(self.speed_inputs[lv], pid.pid_speed[lv])
        for m in range(MOTORS):
            show(self.max_inputs[m], pid.motors_maximum_speed[m])
        if not (only_empty and self.pid_speed is not None):
            self.pid_speed = list(pid.pid_speed)
            self.note.text = f"PID read from the MCU at {time.strftime('%H:%M:%S')}"

    async def apply_pid(self, level: int, motor: int) -> None:
        vals = [self.gain_inputs[(g, level, motor)].value for g in ("p", "i", "d")]
        if any(v is None for v in vals):
            self.messages.push(f"set_pid level {level + 1} motor {motor + 1}: fill in P, I and D first")
            return
        p, i, d = (float(v) for v in vals)
        await self.messages.command(
            f"set_pid level {level + 1} motor {motor + 1}",
            lambda: self.link.client.set_pid(motor, level, p, i, d),
            done=f"set_pid level {level + 1} motor {motor + 1}: P {p:g} I {i:g} D {d:g} sent",
        )

    async def apply_pid_speed(self) -> None:
        vals = [n.value for n in self.speed_inputs]
        if any(v is None for v in vals):
            self.messages.push("set_pid_speed: fill in all three levels first")
            return
        speeds = [float(v) for v in vals]
        if await self.messages.command("set_pid_speed", lambda: self.link.client.set_pid_speed(speeds), done=f"set_pid_speed {speeds} sent"):
            self.pid_speed = speeds

    async def apply_max_speed(self) -> None:
        vals = [n.value for n in self.max_inputs]
        if any(v is None for v in vals):
            self.messages.push("set_motor_maximum_speed: fill in all four motors first")
            return
        speeds = [float(v) for v in vals]
        await self.messages.command(
            "set_motor_maximum_speed", lambda: self.link.client.set_motor_maximum_speed(speeds), done=f"maximum speeds {speeds} sent"
        )

    def confirm_save(self) -> None:
        self.save_dialog.open()

    async def save_pid(self) -> None:
        self.save_dialog.close()
        await self.messages.command("save_pid", self.link.client.save_pid, done="PID settings saved to flash")
