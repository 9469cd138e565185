"""The dashboard's robot page (NiceGUI). One RobotLink per robot (for a
plain prefix, the process's only one, at `/`; under a pattern, one per
robot a page shows, see fleet_page.py), one Page per browser tab;
everything the page sends goes through the bridge's queries.

Page composes the panels (header.py, drive_panel.py, values.py, plots.py,
pid.py, step.py, mag.py), owns the refresh timer that redraws them, and
owns the page's lifetime: a page that is hidden, closed, disconnected or
left without focus stops what it drives.

NiceGUI serves its own Vue, Quasar, ECharts and fonts from the package, so
the page loads nothing from the internet."""

from __future__ import annotations

import logging
import time
from collections.abc import Awaitable, Callable

from nicegui import Client, app, ui

from ..client import McuError
from .drive_panel import DrivePanel
from .header import Header
from .live import RobotLink
from .mag import MagPanel
from .pid import PidPanel
from .plots import Plots
from .step import StepPanel
from .values import LiveValues
from .widgets import ChartUpdates, Messages

log = logging.getLogger("mcu_bridge.dashboard")

# Header and plots; a little faster than 10 Hz so that timer and event-loop
# jitter still leave at least 10 redraws a second.
REFRESH_S = 0.09

#: Every page currently open, so a shutdown can stop each drive pad.
PAGES: set[Page] = set()

PAGE_JS = """
<script>
// A page that is hidden or left can no longer see what the robot does:
// the server stops the drive pad at once.
document.addEventListener('visibilitychange', () => { if (document.hidden) emitEvent('mcub_page_hidden'); });
window.addEventListener('pagehide', () => emitEvent('mcub_page_hidden'));
window.addEventListener('blur', () => emitEvent('mcub_page_blur'));
</script>
"""


class Page:
    """One browser tab. `home` is the fleet page's address, for a link back
    to it; `on_deleted` is awaited once the tab is gone and has stopped what
    it drove (the fleet lets go of the robot's link then)."""

    def __init__(
        self, link: RobotLink, client: Client, *, home: str | None = None, on_deleted: Callable[[], Awaitable[None]] | None = None
    ) -> None:
        self.link = link
        self.client = client
        self.home = home
        self._on_deleted = on_deleted
        self.messages = Messages(client)
        self.header = Header(link)
        self.drive = DrivePanel(self._drive_send, self._drive_error)
        self.pad = self.drive.pad
        self.values = LiveValues()
        self.chart_updates = ChartUpdates(client)
        self.plots = Plots(link, self.chart_updates)
        self.pid = PidPanel(link, self.messages)
        self.step = StepPanel(link, self.messages, self.chart_updates, level_speeds=lambda: self.pid.pid_speed, before_start=self._stop_pad_if_moving)
        self.mag = MagPanel(link, self.messages, self.chart_updates)
        self.redraws = 0

    async def _drive_send(self, x: float, y: float, rotation: float) -> None:
        await self.link.client.inverse_kinematics(x, y, rotation)

    def _drive_error(self, e: Exception) -> None:
        code = f"{e.code}: {e.message}" if isinstance(e, McuError) else f"{type(e).__name__}: {e}"
        self.messages.push(f"drive failed: {code}")

    # --- layout ----------------------------------------------------------------------

    def build(self) -> None:
        ui.add_head_html(PAGE_JS)
        ui.page_title(f"mcu-bridge {self.link.prefix}")
        self.header.build(estop_on=self.estop_on, estop_off=self.estop_off, home=self.home)
        with ui.row().classes("w-full gap-4 items-start no-wrap max-lg:flex-wrap"):
            with ui.column().classes("gap-3 w-96 shrink-0"):
                self.drive.build()
                self.values.build()
                self.messages.build()
            with ui.column().classes("gap-3 grow min-w-0"):
                self.plots.build()
                with ui.tabs().classes("w-full") as tabs:
                    t_pid = ui.tab("PID tuner")
                    t_mag = ui.tab("Magnetometer calibration")
                # Neither tool is open until its tab is clicked: the browser
                # builds a panel only when it is first shown, and the tuner's
                # gain table is 1,000 of the page's 1,600 elements. A page that
                # only watches and drives loads lighter (each panel stays
                # built once opened).
                with ui.tab_panels(tabs, value=None, animated=False).classes("w-full"):
                    with ui.tab_panel(t_pid):
                        self.pid.build()
                        ui.separator().classes("my-3")
                        self.step.build()
                    with ui.tab_panel(t_mag):
                        self.mag.build()

        self._timer = ui.timer(REFRESH_S, self.refresh)
        ui.on("mcub_page_hidden", self._page_gone)
        ui.on("mcub_page_blur", self._page_blur)
        self.client.on_disconnect(self._page_gone)
        PAGES.add(self)
        self.client.on_delete(self._deleted)
        ui.timer(0.2, self.pid.get_pid_quietly, once=True)

    # --- periodic refresh --------------------------------------------------------------

    def refresh(self) -> None:
        if not self.client.has_socket_connection:
            # A closed tab stays for reconnect_timeout, a dropped socket
            # until it is back: nothing drawn now would reach the browser.
            return
        started = time.monotonic()
        self._refresh()
        # The timer waits out the rest of its interval after each refresh.
        # A refresh that takes half of it or more (a machine short of CPU)
        # gets as long again of rest: fewer redraws, instead of redraws back
        # to back that leave the loop no time for the data, the socket and
        # the user's clicks.
        took = time.monotonic() - started
        interval = REFRESH_S if took < REFRESH_S / 2 else 2 * took
        if self._timer.interval != interval:
            self._timer.interval = interval

    def _refresh(self) -> None:
        st = self.link.state()
        self.header.refresh(st)
        self.drive.refresh()
        # Numbers are read, not watched: 5 a second is enough and halves the
        # page updates (the plots, below, redraw at 10 Hz). Going stale shows at once.
        if self.redraws % 2 == 0 or not st.live:
            self.values.refresh(self.link.data if st.live else None)
        self.values.refresh_note(st.live, st.detail)
        self.plots.refresh(st)
        self.step.refresh()
        self.mag.refresh()
        self.chart_updates.flush()
        self.redraws += 1

    # --- safety ----------------------------------------------------------------------

    async def estop_on(self) -> None:
        # The e-stop goes out first; the pad's own hold is ended before it
        # (no further motion is sent) and its stop follows.
        moving = self.pad.moving
        self.pad.held.clear()
        await self.messages.command("Emergency stop", lambda: self.link.client.software_emergency_stop(True), done="software emergency stop ON")
        if moving:
            await self.pad.stop()
        if self.step.running:
            await self.step.stop()

    async def estop_off(self) -> None:
        await self.messages.command(
            "Release emergency stop", lambda: self.link.client.software_emergency_stop(False), done="software emergency stop released"
        )

    async def _stop_pad_if_moving(self) -> None:
        if self.pad.moving:
            await self.pad.stop()

    async def _page_gone(self) -> None:
        # Hidden, closed or disconnected: whoever was holding the pad no longer is.
        if self.pad.moving or self.pad.held:
            await self.pad.stop()
        if self.step.running:
            await self.step.stop()

    async def _deleted(self) -> None:
        PAGES.discard(self)
        self.mag.stop()
        await self._page_gone()
        if self._on_deleted is not None:
            await self._on_deleted()

    async def _page_blur(self) -> None:
        # Focus left the page: a key held now will never report its release here.
        await self._stop_pad_if_moving()

    async def shutdown(self) -> None:
        await self._page_gone()


# --- the server ---------------------------------------------------------------------------


def run_server(title: str, host: str, port: int, *, start: Callable[[], Awaitable[None]], close: Callable[[], Awaitable[None]]) -> None:
    """Run the web server (blocking) until SIGINT/SIGTERM, with the pages
    registered before: `start` once it runs, and at the end every open
    page's drive pad and step test stopped before `close`."""

    @app.on_startup
    async def _start() -> None:
        await start()

    @app.on_shutdown
    async def _stop() -> None:
        for page in list(PAGES):
            await page.shutdown()
        await close()

    ui.run(
        host=host,
        port=port,
        title=title,
        reload=False,
        show=False,
        show_welcome_message=False,
        favicon="🤖",
        uvicorn_logging_level="warning",
        # The socket's own timeouts scale with this (ping every 8 s, 4 s to
        # answer): generous, so a busy browser is not reloaded; the drive
        # pad does not rely on them (see drive_panel.HOLD_TIMEOUT_S).
        reconnect_timeout=10.0,
    )


def serve(link: RobotLink, host: str, port: int) -> None:
    """One robot's page at `/` (blocking) until SIGINT/SIGTERM."""

    @ui.page("/")
    async def index(client: Client) -> None:
        Page(link, client).build()

    run_server(f"mcu-bridge {link.prefix}", host, port, start=link.start, close=link.close)
