"""Every live bridge under a key pattern, from the `<p>/alive` liveliness
tokens, each one's status, and its telemetry for the battery and emergency
stops: once, for `mcu-bridge list` and `status --prefix '*'` (`discover`),
or kept current for the fleet's front ends (`FleetWatch` feeding a
`fleet_snapshot.FleetSnapshot`: the exporter, the dashboard's fleet page).

`fleet_row`, `row_cells` and `format_rows` are pure; `discover` and
`FleetWatch` are the Zenoh shells.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Callable

import zenoh

from ..common.zenoh_async import get_replies
from .fleet_snapshot import FleetSnapshot

#: Seconds to wait for one McuData frame of each connected bridge.
DATA_WAIT = 0.5


def _stops(data: dict | None) -> list[str] | None:
    if data is None:
        return None
    names = (
        ("software", "software_emergency_stop_enabled"),
        ("hardware", "hardware_emergency_stop_enabled"),
        ("battery_low", "battery_low_emergency_stop_enabled"),
    )
    return [short for short, field in names if data.get(field)]


def fleet_row(prefix: str, status: dict | None, data: dict | None) -> dict:
    """One bridge as a flat JSON object (`list --json` prints these)."""
    status = status or {}

    def volts(name: str):
        b = (data or {}).get(name)
        return b.get("voltage") if isinstance(b, dict) else None

    return {
        "prefix": prefix,
        # A replay's status is the recorded one: say it is no live robot.
        "state": "replay" if status.get("replay") else status.get("state", "unknown"),
        "firmware_revision": status.get("firmware_revision"),
        "serial_number": status.get("serial_number"),
        "data_rate_hz": status.get("data_rate_hz"),
        "battery1_v": volts("battery1"),
        "battery2_v": volts("battery2"),
        "emergency_stops": _stops(data),
        "last_error": status.get("last_error"),
    }


#: The columns of `row_cells`, as `list` heads them.
HEADERS = ("PREFIX", "STATE", "FIRMWARE", "SERIAL", "RATE", "BATT1", "BATT2", "E-STOP")


def row_cells(r: dict, *, dash: str = "-", sep: str = "") -> list[str]:
    """One fleet_row as the texts of its HEADERS columns (`dash` where a
    value is unknown, `sep` between a number and its unit)."""

    def cell(value, fmt: str = "{}") -> str:
        return dash if value is None else fmt.format(value)

    stops = r["emergency_stops"]
    return [
        r["prefix"],
        r["state"],
        cell(r["firmware_revision"]),
        cell(r["serial_number"]),
        cell(r["data_rate_hz"], "{:.1f}" + sep + "Hz"),
        cell(r["battery1_v"], "{:.2f}" + sep + "V"),
        cell(r["battery2_v"], "{:.2f}" + sep + "V"),
        dash if stops is None else (",".join(stops) if stops else "none"),
    ]


def format_rows(rows: list[dict], *, header: bool = True) -> list[str]:
    """Aligned text lines, one per bridge."""
    table = [list(HEADERS)] if header else []
    table += [row_cells(r) for r in rows]
    if not table:
        return []
    widths = [max(len(row[i]) for row in table) for i in range(len(table[0]))]
    return ["  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in table]


async def _get_all(session: zenoh.Session, selector: str, timeout: float, *, liveliness: bool = False) -> list:
    """Every reply (no consolidation: replies of several bridges to one
    wildcard query may share a key expression)."""
    return await get_replies(session, selector, timeout=timeout, liveliness=liveliness, every_reply=not liveliness)


def prefix_of(key: str, suffix: str) -> str:
    return key[: -len(suffix) - 1] if key.endswith("/" + suffix) else key


async def statuses(session: zenoh.Session, pattern: str, timeout: float) -> dict[str, dict]:
    """prefix -> status document, for every bridge answering `<pattern>/status`."""
    out: dict[str, dict] = {}
    for reply in await _get_all(session, f"{pattern}/status", timeout):
        if reply.ok is None:
            continue  # e.g. a bridge's cmd/** catch-all refusing a wildcard
        try:
            doc = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        if isinstance(doc, dict) and "state" in doc:
            out[doc.get("prefix") or prefix_of(str(reply.ok.key_expr), "status")] = doc
    return out


async def discover(session: zenoh.Session, pattern: str, timeout: float) -> list[dict]:
    """A fleet_row for every bridge with a live `<pattern>/alive` token, sorted by prefix."""
    from ..common.zenoh_async import Subscription

    data: dict[str, dict] = {}
    with Subscription(session, f"{pattern}/data", maxlen=100) as sub:
        tokens, docs = await asyncio.gather(
            _get_all(session, f"{pattern}/alive", timeout, liveliness=True), statuses(session, pattern, timeout)
        )
        alive = {prefix_of(str(r.ok.key_expr), "alive") for r in tokens if r.ok is not None}
        # Bridges that answer but whose token we missed still count as live.
        alive |= set(docs)
        want = {p for p in alive if docs.get(p, {}).get("state") == "connected"}
        deadline = asyncio.get_running_loop().time() + DATA_WAIT
        while want - set(data):
            left = deadline - asyncio.get_running_loop().time()
            if left <= 0:
                break
            try:
                sample = await sub.next(left)
            except asyncio.TimeoutError:
                break
            try:
                data[prefix_of(str(sample.key_expr), "data")] = json.loads(sample.payload.to_bytes())
            except ValueError:
                pass
    return [fleet_row(p, docs.get(p), data.get(p)) for p in sorted(alive)]


class FleetWatch:
    """The three subscriptions under a key pattern that keep a FleetSnapshot
    current. Its callbacks run on Zenoh's threads and only store what came
    (nothing is decoded there); `on_token(prefix, alive)`, if given, is told
    of each token change after the snapshot has it, on that thread too (it
    must only hand the news on, to the event loop say)."""

    def __init__(
        self,
        session: zenoh.Session,
        pattern: str,
        snapshot: FleetSnapshot,
        on_token: Callable[[str, bool], None] | None = None,
    ) -> None:
        self._snapshot = snapshot
        self._on_token_change = on_token
        self._subs = [
            session.declare_subscriber(f"{pattern}/status", self._on_status),
            session.declare_subscriber(f"{pattern}/data", self._on_data),
            # history: the tokens of bridges that were up before we started.
            session.liveliness().declare_subscriber(f"{pattern}/alive", self._on_token, history=True),
        ]

    def _on_token(self, sample: zenoh.Sample) -> None:
        prefix, alive = prefix_of(str(sample.key_expr), "alive"), sample.kind == zenoh.SampleKind.PUT
        self._snapshot.token(prefix, alive)
        if self._on_token_change is not None:
            self._on_token_change(prefix, alive)

    def _on_status(self, sample: zenoh.Sample) -> None:
        self._snapshot.status(prefix_of(str(sample.key_expr), "status"), sample.payload)

    def _on_data(self, sample: zenoh.Sample) -> None:
        # 100 Hz per robot: kept, not decoded (a reader decodes the latest).
        self._snapshot.data(prefix_of(str(sample.key_expr), "data"), sample.payload)

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self._subs.clear()
