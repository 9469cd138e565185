"""What every panel of the dashboard page uses: the robot's shape (motors,
PID levels), the line chart, ChartUpdates, through which every panel
redraws its charts, and the Messages panel, through which every command a
panel sends reports how it went."""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import Awaitable, Callable
from typing import Any

from nicegui import Client, background_tasks, ui

from ..client import McuError
from .live import HISTORY_S

MOTORS, LEVELS = 4, 3
DASH = "—"
WHEEL_COLORS = ("#1f77b4", "#d62728")  # target, actual
#: Pixels above a chart's plot area: the title's line (up to 26 px), then
#: room for the top tick label, which is centred on the plot area's edge.
GRID_TOP = 38
#: How long a redraw waits for the browser to say it has applied the last
#: one before it sends anyway (a reply lost with a reloaded page).
REDRAW_TIMEOUT_S = 3.0


def line_chart(title: str, series: list[tuple[str, str]], *, y_name: str, x_name: str = "s", height: str = "190px") -> ui.echart:
    chart = ui.echart(
        {
            "animation": False,
            "title": {"text": f"{title} ({y_name})", "left": 4, "top": 4, "textStyle": {"fontSize": 13}},
            "tooltip": {"trigger": "axis"},
            "legend": {"top": 0, "right": 8, "itemWidth": 14},
            # The top tick label sits half its height above the grid: the
            # grid starts clear of the title's line, so the two never overlap.
            "grid": {"left": 40, "right": 16, "top": GRID_TOP, "bottom": 24},
            # Its labels a little lower than by default: clear of the y axis's lowest.
            "xAxis": {"type": "value", "name": x_name, "nameGap": 4, "min": -HISTORY_S, "max": 0, "axisLabel": {"margin": 10}},
            "yAxis": {"type": "value", "scale": True},
            "series": [
                {"name": n, "type": "line", "showSymbol": False, "data": [], "color": c, "lineStyle": {"width": 1.5}}
                for n, c in series
            ],
        }
    ).style(f"height: {height}; width: 100%")
    return chart


#: Applies a batch [[element id, option], ...] of chart options in the browser.
APPLY_JS = "for (const [id, o] of %s) { const e = getElement(id); if (e && e.chart) e.chart.setOption(o); }"


class ChartUpdates:
    """The page's chart redraws, as one message per refresh, and never more
    than one that the browser has not applied yet. A browser (or a socket)
    that falls behind gets fewer redraws, not a queue of them: a queue
    grows until the socket's pings time out, and the page reloads."""

    def __init__(self, client: Client) -> None:
        self.client = client
        self._pending: dict[int, dict] = {}
        self._in_flight: asyncio.Task | None = None
        self.sent = 0

    @property
    def busy(self) -> bool:
        """The last batch is not applied yet (a panel may skip computing a redraw)."""
        return self._in_flight is not None and not self._in_flight.done()

    def set_option(self, chart: ui.echart, option: dict) -> None:
        # A newer redraw of a chart replaces one not sent yet (each sets all its series).
        self._pending[chart.id] = option

    def flush(self) -> None:
        if self.busy or not self._pending:
            return
        batch, self._pending = list(self._pending.items()), {}
        code = APPLY_JS % json.dumps(batch, separators=(",", ":"))
        self._in_flight = background_tasks.create(self._send(code), name="chart redraw")
        self.sent += 1

    async def _send(self, code: str) -> None:
        with contextlib.suppress(TimeoutError):
            await self.client.run_javascript(code, timeout=REDRAW_TIMEOUT_S)


class Messages:
    """The Messages panel. A failed command is shown as a toast and kept
    here: never a silent failure."""

    def __init__(self, client: Client) -> None:
        self.client = client
        self.log: ui.log | None = None

    def build(self) -> None:
        with ui.card().classes("w-full"):
            ui.label("Messages").classes("font-bold")
            self.log = ui.log(max_lines=30).classes("h-28 text-xs").props('aria-label="Messages" role="log"')

    def push(self, text: str, *, error: bool = True) -> None:
        stamp = time.strftime("%H:%M:%S")
        self.log.push(f"{stamp} {text}")
        with self.client:
            ui.notify(text, type="negative" if error else "positive", position="top", timeout=4000)

    async def command(self, what: str, call: Callable[[], Awaitable[Any]], *, done: str | None = None) -> Any:
        """`call()`'s result (True for None), or None when it failed (and said so)."""
        try:
            result = await call()
        except McuError as e:
            self.push(f"{what} failed: {e.code}: {e.message}")
            return None
        except Exception as e:  # the session closing under us, for one
            self.push(f"{what} failed: {type(e).__name__}: {e}")
            return None
        if done:
            self.push(done, error=False)
        return result if result is not None else True
