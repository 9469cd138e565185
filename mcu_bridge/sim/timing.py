"""FirmwareClock: when the virtual MCU's firmware runs, on the loop's clock.

Models the timing of github yukaitung/lgdxrobot2-mcu: TIM9, whose interrupt
runs the PID tick and sends the telemetry (main.c); the boot window before
TIM9 starts (main.c, imu.c: 2026-02 calibrates the IMU first); and the
flash write of `R` (flash.c, motor.c), which holds the CPU inside the USB
interrupt (usbd_cdc_if.c) while SysTick, and so the HAL tick, stands still.
docs/FIRMWARE.md lists every trap with file and line.

The PID tick runs on the loop's monotonic clock against absolute deadlines
(start + k * period), so the rate does not drift with the loop's overhead;
a tick that is late runs at once, and if the loop falls more than
`max(5 periods, 100 ms)` behind, the missed ticks are skipped (one tick then
covers the gap, as its dt and response_time show) instead of bursting.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable

log = logging.getLogger("mcu_bridge.sim")


class FirmwareClock:
    """Runs `run_tick(dt, elapsed_ms)` once per period, after a boot window
    of `boot_delay` seconds (`booting`; `finish_boot()` is called at its
    end), and holds everything for `flash_write_time` on `stall()`, then
    calls `resume()`."""

    def __init__(
        self,
        *,
        rate_hz: float,
        boot_delay: float,
        flash_write_time: float,
        booting: bool,
        run_tick: Callable[[float, int | None], None],
        finish_boot: Callable[[], None],
        resume: Callable[[], None],
    ) -> None:
        self.period = 1.0 / rate_hz
        self.boot_delay = boot_delay
        self.flash_write_time = flash_write_time
        #: True until the boot delay has passed (no telemetry yet).
        self.booting = booting
        self.ticks_skipped = 0
        self.stalls = 0  # flash writes that held the firmware
        self._run_tick = run_tick
        self._finish_boot = finish_boot
        self._resume = resume
        self._loop: asyncio.AbstractEventLoop | None = None
        self._running = False
        self._tick_handle: asyncio.TimerHandle | None = None
        self._t0 = 0.0
        self._k = 0
        self._last_tick = 0.0
        self._stall_handle: asyncio.TimerHandle | None = None
        self._stall_ms: int | None = None
        self._boot_started = 0.0

    # --- lifecycle -------------------------------------------------------------

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Power on: the boot window, or the ticks at once."""
        self._loop = loop
        self._running = True
        now = loop.time()
        self._boot_started = now
        if self.booting:
            self._tick_handle = loop.call_at(now + self.boot_delay, self._boot_done)
        else:
            self._start_ticks(now)

    def stop(self) -> None:
        self._running = False
        if self._tick_handle is not None:
            self._tick_handle.cancel()
            self._tick_handle = None
        if self._stall_handle is not None:
            self._stall_handle.cancel()
            self._stall_handle = None

    def _start_ticks(self, now: float) -> None:
        assert self._loop is not None
        self._t0 = now
        self._k = 0
        self._last_tick = now
        self._tick_handle = self._loop.call_at(self._t0 + self.period, self._on_tick)

    def _boot_done(self) -> None:
        assert self._loop is not None
        self._finish_boot()
        self.booting = False
        log.info("virtual MCU booted after %.3f s", self.boot_delay)
        self._start_ticks(self._loop.time())

    def _boot_end(self) -> float:
        return self._boot_started + self.boot_delay

    # --- the tick ---------------------------------------------------------------

    def _on_tick(self) -> None:
        loop = self._loop
        assert loop is not None
        now = loop.time()
        k_prev = self._k
        self._k += 1
        deadline = self._t0 + self._k * self.period
        if now - deadline > max(5 * self.period, 0.1):
            # Far behind (the loop was blocked): skip the missed ticks.
            k_now = int((now - self._t0) / self.period)
            self.ticks_skipped += k_now - self._k
            self._k = k_now
        # dt on the tick schedule (the firmware's hardware timer), not the
        # wake-up jitter of the loop; a skip shows as one long tick.
        dt = (self._k - k_prev) * self.period
        self._last_tick = self._t0 + self._k * self.period
        self._run_tick(dt, None)
        self._tick_handle = loop.call_at(self._t0 + (self._k + 1) * self.period, self._on_tick)

    # --- the flash-write stall ---------------------------------------------------

    def stall(self, received: float) -> None:
        """An R came in at loop time `received`: hold the firmware from
        there (writing the flash file in the shell may have taken a while
        already) for flash_write_time, then call resume()."""
        loop = self._loop
        assert loop is not None
        now = received
        self.stalls += 1
        if not self.booting and now >= self._t0 + (self._k + 1) * self.period:
            # A tick the loop has not run yet was due before the R: on the
            # firmware it would have come first. Its pending handle goes, or
            # it would run anyway and restart the ticks during the stall.
            if self._tick_handle is not None:
                self._tick_handle.cancel()
            self._on_tick()
        if self._tick_handle is not None:
            self._tick_handle.cancel()
            self._tick_handle = None
        # SysTick (priority 15) cannot preempt the USB interrupt: HAL_GetTick()
        # stands still, so the next PID tick sees only the time up to the R.
        self._stall_ms = int((now - self._last_tick) * 1000) if not self.booting else None
        self._stall_handle = loop.call_at(received + self.flash_write_time, self._stall_done)

    def _stall_done(self) -> None:
        loop = self._loop
        assert loop is not None
        self._stall_handle = None
        if not self._running:
            return
        now = loop.time()
        if self.booting:
            # Still in the boot window: its timer went on; let it finish.
            remaining = max(0.0, self._boot_end() - now)
            self._tick_handle = loop.call_at(now + remaining, self._boot_done)
        else:
            # TIM9's interrupt was pending all along: it runs first, once.
            self._run_tick(now - self._last_tick, self._stall_ms)
            self._stall_ms = None
            self._start_ticks(now)
        self._resume()
