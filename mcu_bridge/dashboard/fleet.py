"""The fleet page's view model: one row per robot under the key pattern,
made from the fleet snapshot (the `<p>/alive` tokens, each bridge's latest
status and telemetry; client/fleet_snapshot.py), with the columns of
`mcu-bridge list` (client/discovery.py's `fleet_row` and `row_cells`), and
the address of each robot's page.

Pure: no Zenoh, no UI, no clock of its own (the snapshot's). Who is listed
is the tokens' business: a row comes with its token's put and goes with its
delete. A bridge whose token is still live but whose status has stopped for
the snapshot's status timeout (a hung loop, or a link Zenoh has not yet
declared lost: its lease runs 10 s) keeps its row, marked "silent", with no
numbers: it is there, but nothing it said is current.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass
from urllib.parse import quote

from ..client.discovery import fleet_row, row_cells
from ..client.fleet_snapshot import STATUS_TIMEOUT, RobotView

DASH = "—"
#: Where a robot's page is served: ROBOT_ROUTE + its prefix (which may hold "/").
ROBOT_ROUTE = "/robot/"
#: The page's columns after the robot's prefix and state: (key, heading),
#: in row_cells' order.
COLUMNS = (
    ("firmware", "Firmware"),
    ("serial", "Serial"),
    ("rate", "Data rate"),
    ("battery1", "Battery 1"),
    ("battery2", "Battery 2"),
    ("estops", "Emergency stops"),
)


def robot_path(prefix: str) -> str:
    """The address of a robot's page: its prefix's chunks kept, each one
    escaped (a space, `%`, `?` or `#` in a key must not end the path). A
    chunk `.` or `..` (a valid key chunk) would be resolved away by the
    browser, to another robot's page: such a prefix is one segment, its `/`
    escaped too (the server decodes it back)."""
    dots = any(chunk in (".", "..") for chunk in prefix.split("/"))
    return ROBOT_ROUTE + quote(prefix, safe="" if dots else "/")


@dataclass(frozen=True, slots=True)
class FleetRow:
    prefix: str
    href: str
    #: "connected", "stalled", "disconnected" (no MCU), "replay",
    #: "connecting" (no status yet) or "silent" (see the module's docstring).
    state: str
    #: Why, in a few words; "" when all is well.
    detail: str
    #: Texts of COLUMNS, by key.
    cells: dict[str, str]


def _doc(payload: object | None) -> dict | None:
    if payload is None:
        return None
    try:
        doc = json.loads(payload.to_bytes())
    except ValueError:
        return None
    return doc if isinstance(doc, dict) else None


def fleet_rows(views: Iterable[RobotView], *, status_timeout: float = STATUS_TIMEOUT) -> list[FleetRow]:
    """A row for every robot of the snapshot's `views()`, in their order."""
    rows = []
    for v in views:
        status, data = _doc(v.status), _doc(v.data)
        row = fleet_row(v.prefix, status, data)
        _, state, *values = row_cells(row, dash=DASH, sep=" ")
        if not v.up:
            state, detail = "silent", f"its token is live, but no status for {status_timeout:g} s"
        elif status is None:
            state, detail = "connecting", "waiting for its first status"
        elif state == "connected" and status.get("stalled"):
            state, detail = "stalled", "serial link up, but no telemetry arrives"
        elif state == "disconnected":
            detail = f"serial link down ({row['last_error'] or 'no port'})"
        elif state == "connected" and data is None:
            detail = "no telemetry"
        else:
            detail = ""
        cells = dict(zip((key for key, _ in COLUMNS), values, strict=True))
        rows.append(FleetRow(v.prefix, robot_path(v.prefix), state, detail, cells))
    return rows
