"""The dashboard for a key pattern (`--prefix` with a wildcard, NiceGUI):
`/` lists every live robot under it (fleet.py's rows, kept current by
fleet_link.py), each with an "Emergency stop" button that sends that robot
the ordinary software e-stop query, and a link to the robot's own page at
`/robot/<prefix>`, which is the single-robot page (app.Page), with its
safety rules unchanged, over the robot's shared RobotLink."""

from __future__ import annotations

import functools

from nicegui import Client, ui

from .app import Page, run_server
from .fleet import COLUMNS, ROBOT_ROUTE, FleetRow, fleet_rows
from .fleet_link import FleetLink, robot_under
from .header import BADGE, state_color
from .widgets import Messages

#: Seconds between two looks at the fleet snapshot: a token's change shows
#: within this, and the numbers are as fresh as the status (once a second).
REFRESH_S = 0.25
CELL = "px-3 py-1 text-left whitespace-nowrap"


class _RowView:
    """One robot's table row: its cells' labels, updated in place."""

    def __init__(self, row: FleetRow, estop) -> None:
        self.labels: dict[str, ui.label] = {}
        with ui.element("tr").classes("border-t") as self.tr:
            self.tr.props["data-prefix"] = row.prefix
            with ui.element("td").classes(CELL):
                ui.link(row.prefix, row.href).classes("font-mono font-bold").props('data-cell="prefix"')
            with ui.element("td").classes(CELL):
                self.state = ui.label().props('data-cell="state"')
                self.detail = ui.label().classes("text-xs text-gray-600 max-w-[18rem] truncate").props('data-cell="detail"')
            for key, _ in COLUMNS:
                with ui.element("td").classes(CELL):
                    self.labels[key] = ui.label().classes("font-mono text-sm").props(f'data-cell="{key}"')
            with ui.element("td").classes(CELL):
                # (partial, not a lambda with a default: NiceGUI hands a handler that takes
                # an argument the click's event.)
                button = ui.button("Emergency stop", color="red", on_click=functools.partial(estop, row.prefix))
                button.props("no-caps dense").classes("px-3 font-bold")
        self.shown: FleetRow | None = None
        self.update(row)

    def update(self, row: FleetRow) -> None:
        if row == self.shown:
            return
        if self.shown is None or row.state != self.shown.state:
            self.state.text = row.state
            self.state.classes(replace=f"{BADGE} text-white {state_color(row.state)}")
        self.detail.text = row.detail
        for key, label in self.labels.items():
            if label.text != row.cells[key]:
                label.text = row.cells[key]
        self.shown = row


class FleetPage:
    """One browser tab of the fleet page."""

    def __init__(self, fleet: FleetLink, client: Client) -> None:
        self.fleet = fleet
        self.client = client
        self.messages = Messages(client)
        self.rows: dict[str, _RowView] = {}
        self._order: list[str] | None = None

    def build(self) -> None:
        pattern = self.fleet.pattern
        ui.page_title(f"mcu-bridge fleet {pattern}")
        with ui.header().classes("bg-slate-800 items-center gap-4 py-2 px-4 flex-wrap"):
            ui.label(f"mcu-bridge · fleet {pattern}").classes("text-lg font-bold").props('data-testid="fleet-pattern"')
            self.count = ui.label().classes("text-sm").props('data-testid="fleet-count"')
        with ui.card().classes("w-full"):
            with ui.element("table").classes("w-full border-collapse").props('aria-label="Robots"'):
                with ui.element("thead"), ui.element("tr"):
                    for heading in ("Robot", "State", *(h for _, h in COLUMNS), ""):
                        with ui.element("th").classes(CELL + " text-xs text-gray-600"):
                            ui.label(heading)
                self.body = ui.element("tbody")
            self.note = ui.label().classes("text-sm text-gray-600").props('data-testid="fleet-note"')
        self.messages.build()
        self.refresh()
        ui.timer(REFRESH_S, self.refresh)

    async def estop(self, prefix: str) -> None:
        async def send() -> None:
            robot = await self.fleet.robot_client(prefix).open()  # at once: the fleet's session is open
            await robot.software_emergency_stop(True)

        await self.messages.command(f"Emergency stop {prefix}", send, done=f"{prefix}: software emergency stop ON")

    def _lay_out(self, rows: list[FleetRow]) -> None:
        """A robot came or went: its row is added or removed, in prefix
        order. The other rows stay the same elements, so a click on one of
        their buttons that is on its way to the server still finds its button
        (a row drawn anew has new elements, and a click for the old ones is
        dropped)."""
        wanted = {r.prefix for r in rows}
        for prefix in [p for p in self.rows if p not in wanted]:
            self.body.remove(self.rows.pop(prefix).tr)
        for i, r in enumerate(rows):
            view = self.rows.get(r.prefix)
            if view is None:
                with self.body:
                    view = self.rows[r.prefix] = _RowView(r, self.estop)
                view.tr.move(target_index=i)
            else:
                view.update(r)

    def refresh(self) -> None:
        if not self.client.has_socket_connection and self._order is not None:
            return  # nothing drawn now would reach the browser
        fleet = self.fleet
        rows = fleet_rows(fleet.snapshot.views(), status_timeout=fleet.status_timeout)
        order = [r.prefix for r in rows]
        if order != self._order:
            self._lay_out(rows)
            self._order = order
        else:
            for r in rows:
                self.rows[r.prefix].update(r)
        self.count.text = f"{len(rows)} robot{'s' if len(rows) != 1 else ''}"
        if fleet.session_error is not None:
            note = f"cannot reach Zenoh, retrying: {fleet.session_error}"
        elif not rows:
            note = f"no bridge is up under {fleet.pattern!r}"
        else:
            note = ""
        if self.note.text != note:
            self.note.text = note


def serve_fleet(fleet: FleetLink, host: str, port: int) -> None:
    """The fleet page at `/` and each robot's page at ROBOT_ROUTE + prefix
    (blocking) until SIGINT/SIGTERM."""

    @ui.page("/")
    async def index(client: Client) -> None:
        FleetPage(fleet, client).build()

    @ui.page(ROBOT_ROUTE + "{prefix:path}")
    async def robot(client: Client, prefix: str) -> None:
        if not robot_under(fleet.pattern, prefix):
            ui.page_title("mcu-bridge: no such robot")
            ui.label(f"{prefix!r} is not a robot's prefix under {fleet.pattern!r}.").props('data-testid="no-robot"')
            ui.link("All robots", "/")
            return
        link = await fleet.acquire(prefix, client)

        async def release() -> None:
            await fleet.release(prefix, client)

        try:
            Page(link, client, home="/", on_deleted=release).build()
        except BaseException:
            await release()
            raise

    run_server(f"mcu-bridge fleet {fleet.pattern}", host, port, start=fleet.start, close=fleet.close)
