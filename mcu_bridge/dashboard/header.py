"""The page's header: the bridge's state in one word (and why), serial
number, firmware, data rate and watchdog, and the two emergency-stop
buttons, which stay visible whatever else the page shows."""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from nicegui import ui

from .live import BridgeState, RobotLink
from .widgets import DASH

STATE_COLORS = {"connected": "bg-green-700", "stalled": "bg-amber-600", "connecting": "bg-slate-500"}  # else red
BADGE = "px-2 py-1 rounded font-bold"


def state_color(state: str) -> str:
    return STATE_COLORS.get(state, "bg-red-700")


class Header:
    def __init__(self, link: RobotLink) -> None:
        self.link = link

    def build(
        self, *, estop_on: Callable[[], Awaitable[None]], estop_off: Callable[[], Awaitable[None]], home: str | None = None
    ) -> None:
        with ui.header().classes("bg-slate-800 items-center gap-4 py-2 px-4 flex-wrap"):
            if home is not None:  # opened from the fleet page
                ui.link("← all robots", home).classes("text-white text-sm")
            ui.label(f"mcu-bridge · {self.link.prefix}").classes("text-lg font-bold").props('data-testid="robot-prefix"')
            # The first paint already says what the link knows (at first,
            # "connecting"), not a "disconnected" that the first refresh takes back.
            st = self.link.state()
            with ui.column().classes("gap-0 items-start"):
                self.state_badge = ui.label(st.state).classes(f"{BADGE} {state_color(st.state)}").props('data-testid="bridge-state" role="status"')
                self.state_detail = ui.label(st.detail).classes("text-xs text-gray-300 truncate max-w-[16rem]").props('data-testid="bridge-detail"')
            with ui.column().classes("gap-0 text-xs"):
                self.serial = ui.label("serial —").props('data-testid="serial-number"')
                self.firmware = ui.label("firmware —")
            with ui.column().classes("gap-0 text-xs"):
                self.rate = ui.label("data — Hz").props('data-testid="data-rate"')
                self.watchdog = ui.label("watchdog —")
            ui.space()
            ui.button("Emergency stop", color="red", on_click=estop_on).props("no-caps").classes("text-xl px-8 py-3 font-bold")
            ui.button("Release emergency stop", color="green-8", on_click=estop_off).props("no-caps").classes("px-4 py-3")

    def refresh(self, st: BridgeState) -> None:
        link = self.link
        if self.state_badge.text != st.state:
            self.state_badge.text = st.state
            self.state_badge.classes(replace=f"{BADGE} {state_color(st.state)}")
        self.state_detail.text = st.detail
        status = link.status
        self.serial.text = f"serial {link.serial_number or DASH}"
        self.firmware.text = f"firmware {status.firmware_revision if status and status.firmware_revision else DASH}"
        if status is not None and st.state in ("connected", "stalled"):
            self.rate.text = f"data {status.data_rate_hz:.1f} Hz" if st.live else "data 0 Hz (no telemetry)"
            armed = "armed" if status.watchdog_armed else "idle"
            wd = "off" if status.motion_timeout == 0 else f"{armed}, {status.motion_timeout:g} s, {status.watchdog_stops} stops"
            self.watchdog.text = f"watchdog {wd}" + (" · READ-ONLY" if status.read_only else "")
        else:
            self.rate.text = "data — Hz"
            self.watchdog.text = "watchdog —"
