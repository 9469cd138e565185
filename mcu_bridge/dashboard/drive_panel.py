"""The drive pad's panel: its buttons and keys (W A S D, Q E, arrows), its
speed inputs, and the script that confirms a hold while it lasts. What is
sent and when is DrivePad's (drive.py); this maps the page's events to it."""

from __future__ import annotations

from collections.abc import Callable

from nicegui import ui

from .drive import DrivePad, Send

#: A held drive pad, or a running step test (step.py), stops when the page
#: has not confirmed the hold for this long (it confirms 10 times a second),
#: as the bridge's default watchdog.
HOLD_TIMEOUT_S = 0.5

HOLD_JS = """
<script>
// While a drive control is held, or a step test runs, confirm it 10 times a
// second: the server stops the robot when these stop coming, whatever the
// socket says. A step test is held from its button's click (data-hold) until
// the server ends it: mcubHold('step', false).
(() => {
  const held = new Set(), kept = new Set();
  let timer = null;
  const update = () => {
    const on = held.size || kept.size;
    if (on && !timer) timer = setInterval(() => emitEvent('mcub_hold'), 100);
    if (!on && timer) { clearInterval(timer); timer = null; }
  };
  window.mcubHold = (name, on) => { if (on) kept.add(name); else kept.delete(name); update(); };
  document.addEventListener('click', (e) => {
    const b = e.target.closest && e.target.closest('[data-hold]');
    if (b) mcubHold(b.dataset.hold, true);
  });
  const keys = new Set(['w', 'a', 's', 'd', 'q', 'e', 'arrowup', 'arrowdown', 'arrowleft', 'arrowright']);
  document.addEventListener('pointerdown', (e) => {
    const b = e.target.closest && e.target.closest('[data-drive]');
    if (b && b.dataset.drive !== 'stop') { held.add('pointer'); update(); }
  });
  for (const t of ['pointerup', 'pointercancel']) document.addEventListener(t, () => { held.delete('pointer'); update(); });
  document.addEventListener('keydown', (e) => {
    const k = (e.key || '').toLowerCase();
    if (keys.has(k) && !(e.target.closest && e.target.closest('input, textarea, select'))) { held.add(k); update(); }
  });
  document.addEventListener('keyup', (e) => { held.delete((e.key || '').toLowerCase()); update(); });
  window.addEventListener('blur', () => { held.clear(); update(); });
})();
</script>
"""

KEYS = {"w": "forward", "arrowup": "forward", "s": "back", "arrowdown": "back", "a": "left", "arrowleft": "left",
        "d": "right", "arrowright": "right", "q": "rotate_left", "e": "rotate_right"}  # fmt: skip

#: The pad's 3 x 3 grid: (direction, glyph, accessible name); None is the stop button.
LAYOUT = [
    ("rotate_left", "↺", "Rotate left"), ("forward", "▲", "Drive forward"), ("rotate_right", "↻", "Rotate right"),
    ("left", "◀", "Drive left"), (None, "■", "Stop driving"), ("right", "▶", "Drive right"),
    (None, "", ""), ("back", "▼", "Drive back"), (None, "", ""),
]  # fmt: skip


class DrivePanel:
    """`send(x, y, rotation)` is the bridge query; a failed one goes to `on_error`."""

    def __init__(self, send: Send, on_error: Callable[[Exception], None]) -> None:
        self.pad = DrivePad(send, on_error, hold_timeout=HOLD_TIMEOUT_S)

    def build(self) -> None:
        ui.add_head_html(HOLD_JS)
        pad = self.pad
        with ui.card().classes("w-full"):
            ui.label("Drive (hold; keys W A S D, Q E rotate)").classes("font-bold")
            with ui.row().classes("items-center gap-2"):
                ui.number("speed m/s", value=0.2, min=0, max=1.0, step=0.05, on_change=lambda e: setattr(pad, "speed", float(e.value or 0))).props(
                    'aria-label="Drive speed (m/s)" dense'
                ).classes("w-28")
                ui.number("turn rad/s", value=1.0, min=0, max=4.0, step=0.1, on_change=lambda e: setattr(pad, "turn", float(e.value or 0))).props(
                    'aria-label="Drive turn rate (rad/s)" dense'
                ).classes("w-28")
            with ui.grid(columns=3).classes("gap-1"):
                for direction, glyph, name in LAYOUT:
                    if not name:
                        ui.label("")
                        continue
                    b = ui.button(glyph).props(f'aria-label="{name}" data-drive="{direction or "stop"}"').classes("w-16 h-12 text-lg")
                    if direction is None:
                        b.on("click", lambda: pad.stop())
                        continue
                    b.on("pointerdown", lambda d=direction: pad.press(d))
                    for ev in ("pointerup", "pointerleave", "pointercancel"):
                        b.on(ev, lambda d=direction: pad.release(d))
            self.state = ui.label("not moving").classes("text-xs").props('data-testid="drive-state"')

        async def on_key(e) -> None:
            d = KEYS.get(str(e.key.name).lower())
            if d is None or e.action.repeat:
                return
            if e.action.keydown:
                pad.press(d)
            elif e.action.keyup:
                await pad.release(d)

        # Not ignored on buttons: after a click on the pad, the keys still drive.
        ui.keyboard(on_key=on_key, ignore=["input", "select", "textarea"])
        ui.on("mcub_hold", lambda: pad.heartbeat())

    def refresh(self) -> None:
        self.state.text = f"moving {self.pad.vector()}" if self.pad.moving else "not moving"
