"""VirtualMcu: the asyncio shell around FirmwareModel, on a pseudo-terminal.

Models what sits between the firmware's logic and the host: the USB CDC
port (usbd_cdc_if.c) and the timers that run the firmware (main.c), of
github yukaitung/lgdxrobot2-mcu. `VirtualMcu` composes three parts and
keeps the controls, the fault injection and the record of commands:

- `FirmwareModel` (firmware.py): the firmware's behaviour, pure and tickable;
- `PtyPort` (pty_port.py): the pty a client opens, plug and unplug, the
  USB receive and transmit, the bounded output with its overflow flush;
- `FirmwareClock` (timing.py): the PID tick on absolute deadlines, the boot
  window, the flash-write stall.

Timing traps of the firmware (docs/FIRMWARE.md), each an option:

- `boot_delay` (default: the revision's, `firmware.BOOT_DELAY`: 6.01 s on
  2026-02, 0 on 2025-11): no telemetry that long after start (the IMU
  calibration); commands are taken, but main.c then loads the flash and
  zeroes the targets and the transform.
- `flash_write_time` (default: the revision's, `firmware.FLASH_WRITE_TIME`,
  about 1 s): `R` erases and programs flash inside the USB interrupt; for
  that long nothing ticks, nothing is sent and no command runs. The
  HAL tick stands still meanwhile, so the next frame's response_time (and
  the PID's dt) covers only the time from the last tick to the `R`.
- `usb_packets` (default off): commands are parsed like the firmware, one
  per USB packet at its first byte (`UsbPacketParser`), each read of the pty
  standing for one USB transfer. Off by default because a pty merges
  writes the host made separately when the simulator reads late. During a
  flash write the pty is still read, each read held as a transfer of its
  own and run after the stall: the firmware NAKs then and the host retries
  each write, so none merges with the next.
- `usb_busy_drop` (default off): a frame or reply submitted while the
  previous one is still going out (`usb_packet_time` per 64-byte packet) is
  dropped, as `CDC_Transmit_FS` returns USBD_BUSY.
"""

from __future__ import annotations

import asyncio
import logging
import math
import os
import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcu_bridge.protocol import Command, SavePid, encode_frame

from .delegate import Delegate
from .firmware import (
    BOOT_DELAY,
    DEFAULT_BATTERY1_VOLTAGE,
    DEFAULT_BATTERY2_VOLTAGE,
    DEFAULT_SERIAL,
    FLASH_WRITE_TIME,
    FirmwareModel,
)
from .flash import FlashSettings, load_flash, save_flash
from .pty_port import USB_PACKET_TIME, PtyPort
from .timing import FirmwareClock

log = logging.getLogger("mcu_bridge.sim")

#: Commands kept in `VirtualMcu.commands`; the oldest half goes when full.
MAX_COMMANDS_KEPT = 20000


@dataclass
class Faults:
    """Fault injection, all off by default; change the fields at any time.

    - drop_reply_ratio: probability of silently dropping a P/S/G reply (the
      firmware does so when its USB buffer is busy).
    - garbage_ratio: probability per tick of writing 1..garbage_max random
      bytes just before the telemetry frame.
    - split_writes: write every frame in 2 or 3 pieces with a tiny gap
      (min(1 ms, period / 4)) between them.
    - stalled: write nothing at all (telemetry and replies; replies are
      counted in replies_dropped) while the model keeps ticking and commands
      are still read and applied.
    """

    drop_reply_ratio: float = 0.0
    garbage_ratio: float = 0.0
    garbage_max: int = 32
    split_writes: bool = False
    stalled: bool = False


class VirtualMcu:
    """A simulated LGDXRobot2 MCU on a pty. `async with VirtualMcu() as mcu:`
    then open `mcu.path`. See the module docstring."""

    # --- the parts' settings and counters, under the device's names -----------
    link = Delegate("_port")
    usb_packets = Delegate("_port")
    usb_busy_drop = Delegate("_port")
    usb_packet_time = Delegate("_port")
    #: Each raw chunk read from the pty master.
    reads = Delegate("_port")
    frames_sent = Delegate("_port")  # frames (telemetry and replies) fully written
    frames_dropped = Delegate("_port")  # not written: buffer full, stalled or unplugged
    overflows = Delegate("_port")  # times the pty buffer was full and flushed
    usb_busy_drops = Delegate("_port")  # frames and replies dropped while the transmitter was busy
    plug_count = Delegate("_port")  # ptys opened so far (1 after start, +1 per replug)
    boot_delay = Delegate("_clock")
    flash_write_time = Delegate("_clock")
    ticks_skipped = Delegate("_clock")
    stalls = Delegate("_clock")  # flash writes that held the firmware

    def __init__(
        self,
        *,
        revision: str = "2025-11",
        serial: tuple[int, int, int] = DEFAULT_SERIAL,
        flash: str | os.PathLike | None = None,
        link: str | os.PathLike | None = None,
        rate_hz: float = 100.0,
        seed: int | None = None,
        sequence_mode: bool = False,
        battery1_voltage: float = DEFAULT_BATTERY1_VOLTAGE,
        battery2_voltage: float = DEFAULT_BATTERY2_VOLTAGE,
        hardware_estop: bool = False,
        faults: Faults | None = None,
        noise: bool = True,
        boot_delay: float | None = None,
        flash_write_time: float | None = None,
        usb_packets: bool = False,
        usb_busy_drop: bool = False,
        usb_packet_time: float = USB_PACKET_TIME,
    ) -> None:
        if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a positive number, got {rate_hz!r}")
        if revision in BOOT_DELAY:
            boot_delay = BOOT_DELAY[revision] if boot_delay is None else boot_delay
            flash_write_time = FLASH_WRITE_TIME[revision] if flash_write_time is None else flash_write_time
        for name, value in (("boot_delay", boot_delay), ("flash_write_time", flash_write_time), ("usb_packet_time", usb_packet_time)):
            if value is not None and not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        boot_delay = float(boot_delay or 0.0)
        self.rate_hz = float(rate_hz)
        period = 1.0 / self.rate_hz
        self.flash = Path(flash) if flash is not None else None
        # Like the firmware at reset: read the flash page (FlashError if corrupt).
        settings = load_flash(self.flash) if self.flash is not None else None
        self.model = FirmwareModel(
            revision=revision,
            serial=serial,
            seed=seed,
            sequence_mode=sequence_mode,
            battery1_voltage=battery1_voltage,
            battery2_voltage=battery2_voltage,
            hardware_estop=hardware_estop,
            settings=settings,
            noise=noise,
            on_save=self._write_flash,
            booting=boot_delay > 0,
        )
        self.faults = faults if faults is not None else Faults()
        self._rng = random.Random(f"{seed}/faults" if seed is not None else None)
        self._port = PtyPort(
            link=link,
            usb_packets=usb_packets,
            usb_busy_drop=usb_busy_drop,
            usb_packet_time=usb_packet_time,
            rng=self._rng,
            piece_gap=min(0.001, period / 4),
            on_commands=self._process,
            name=self.model.revision,
        )
        self._clock = FirmwareClock(
            rate_hz=self.rate_hz,
            boot_delay=boot_delay,
            flash_write_time=float(flash_write_time or 0.0),
            booting=self.model.booting,
            run_tick=self._run_tick,
            finish_boot=self.model.finish_boot,
            resume=self._stall_done,
        )

        #: (time.monotonic() at receipt, command), oldest first.
        self.commands: list[tuple[float, Command]] = []
        #: Called with each decoded command, after the model has applied it.
        self.on_command: list[Callable[[Command], object]] = []
        #: Called with each McuData frame the model makes (sent or dropped).
        self.on_frame: list[Callable[[object], object]] = []
        self.replies_dropped = 0  # by drop_reply_ratio or while stalled
        self.flash_writes = 0

        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiters: list[tuple[asyncio.Future, Callable[[Command], bool] | None]] = []
        self._running = False
        self._deferred: list[Command] = []
        self._held = False  # a flash write holds the firmware

    # --- properties ---------------------------------------------------------

    @property
    def path(self) -> str:
        """What to open: the link when one was given, else the pts device
        (after an unplug without a link: the last, vanished, pts path)."""
        return self._port.path

    @property
    def device_path(self) -> str | None:
        """The current /dev/pts/N, None while unplugged or not started."""
        return self._port.device_path

    @property
    def plugged(self) -> bool:
        return self._port.plugged

    @property
    def running(self) -> bool:
        return self._running

    @property
    def booting(self) -> bool:
        """True until the boot delay has passed (no telemetry yet)."""
        return self._clock.booting

    @property
    def usb_packets_ignored(self) -> int:
        """USB packets that ran no command (usb_packets mode), since the last plug."""
        return self._port.usb_packets_ignored

    @property
    def revision(self) -> str:
        return self.model.revision

    # --- lifecycle -------------------------------------------------------------

    async def start(self) -> None:
        if self._running:
            return
        self._loop = asyncio.get_running_loop()
        self._port.open(self._loop)
        self._running = True
        self._clock.start(self._loop)

    async def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        self._clock.stop()
        self.unplug()
        self._held = False
        self._port.set_reading(True)  # a stall cut short: the next start reads again
        for fut, _ in self._waiters:
            if not fut.done():
                fut.set_exception(RuntimeError("the virtual MCU was stopped"))
        self._waiters.clear()

    async def __aenter__(self) -> VirtualMcu:
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()

    def unplug(self) -> None:
        """Close the pty (both sides): the pts path vanishes, a client's reads
        hit end-of-file / EIO, and the link is removed, as udev would. The
        model keeps running (a battery-powered MCU keeps its state)."""
        self._port.close()

    async def replug(self) -> None:
        """A new pty (new pts path; the link, if any, re-pointed at it). The
        model state is kept, like re-plugging the USB cable of a powered MCU."""
        if self._port.plugged:
            return
        if not self._running:
            raise RuntimeError("the simulator is not running")
        assert self._loop is not None
        self._port.open(self._loop)

    # --- controls -------------------------------------------------------------

    def set_hardware_estop(self, enabled: bool) -> None:
        """Press (True) or release (False) the hardware emergency-stop button.
        Only the 2026-02 firmware reads it (power.c, after the next tick);
        2025-11 has no e-stop input, its hardware flag is the over-current stop."""
        self.model.hardware_estop = bool(enabled)

    def set_battery(self, battery: int, voltage: float) -> None:
        """Set battery 1 (logic) or 2 (actuators) source voltage; battery 2
        below 12 V triggers the battery-low stop."""
        if not math.isfinite(voltage) or voltage < 0:
            raise ValueError(f"voltage must be a finite number >= 0, got {voltage!r}")
        if battery == 1:
            self.model.battery1_voltage = float(voltage)
        elif battery == 2:
            self.model.battery2_voltage = float(voltage)
        else:
            raise ValueError(f"battery must be 1 or 2, got {battery!r}")

    async def wait_for_command(
        self, predicate: Callable[[Command], bool] | None = None, *, timeout: float
    ) -> Command:
        """The next command received after this call (matching predicate, if
        given). Raises TimeoutError after timeout seconds."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()
        entry = (fut, predicate)
        self._waiters.append(entry)
        try:
            return await asyncio.wait_for(fut, timeout)
        finally:
            try:
                self._waiters.remove(entry)
            except ValueError:
                pass

    # --- commands ---------------------------------------------------------------

    def _process(self, commands: list[Command]) -> None:
        now = time.monotonic()
        assert self._loop is not None
        received = self._loop.time()
        for n, cmd in enumerate(commands):
            self._received(now, cmd)
            if isinstance(cmd, SavePid) and self.flash_write_time > 0 and self._running:
                # Nothing else runs until the flash is written: the rest of
                # this transfer waits, and the port holds the reads that come
                # meanwhile, each a transfer of its own (PtyPort.set_reading).
                self._deferred = list(commands[n + 1 :])
                self._held = True
                self._clock.stall(received)
                self._port.set_reading(False)
                return

    def _stall_done(self) -> None:
        """The flash is written: the rest of the R's transfer runs, then the
        transfers held meanwhile, in order, until one holds the firmware again."""
        self._held = False
        deferred, self._deferred = self._deferred, []
        if deferred:
            self._process(deferred)
        if not self._held:
            self._port.set_reading(True)

    def _received(self, now: float, cmd: Command) -> None:
        commands = self.commands
        commands.append((now, cmd))
        if len(commands) > MAX_COMMANDS_KEPT:
            del commands[: MAX_COMMANDS_KEPT // 2]
        try:
            reply = self.model.handle(cmd)
        except Exception:  # the simulator must survive any command
            log.exception("command %r failed in the model", cmd)
            reply = None
        for hook in list(self.on_command):
            try:
                hook(cmd)
            except Exception:
                log.exception("on_command hook failed")
        for entry in list(self._waiters):
            fut, predicate = entry
            if fut.done():
                continue
            try:
                matched = predicate is None or predicate(cmd)
            except Exception as exc:
                fut.set_exception(exc)
                continue
            if matched:
                fut.set_result(cmd)
        if reply is not None:
            f = self.faults
            if f.stalled or not self.plugged or (
                f.drop_reply_ratio > 0 and self._rng.random() < f.drop_reply_ratio
            ):
                self.replies_dropped += 1
            elif not self._port.usb_transmit(len(encode_frame(reply))):
                self.replies_dropped += 1
            else:
                self._port.send(encode_frame(reply), split=f.split_writes)

    # --- the tick ---------------------------------------------------------------

    def _run_tick(self, dt: float, elapsed_ms: int | None) -> None:
        try:
            frame = self.model.tick(dt, elapsed_ms)
            data = encode_frame(frame)
        except Exception:
            log.exception("model tick failed")
            data = None
        else:
            for hook in list(self.on_frame):
                try:
                    hook(frame)
                except Exception:
                    log.exception("on_frame hook failed")
        if data is not None:
            f = self.faults
            port = self._port
            if not self.plugged or f.stalled:
                port.frames_dropped += 1
            elif not port.usb_transmit(len(data)):
                port.frames_dropped += 1
            else:
                if f.garbage_ratio > 0 and self._rng.random() < f.garbage_ratio:
                    count = self._rng.randint(1, max(1, int(f.garbage_max)))
                    data = self._rng.randbytes(count) + data
                port.send(data, split=f.split_writes)

    # --- flash ------------------------------------------------------------------

    def _write_flash(self, settings: FlashSettings) -> None:
        if self.flash is None:
            return
        try:
            save_flash(self.flash, settings)
            self.flash_writes += 1
        except OSError as exc:
            log.error("cannot write flash file %s: %s", self.flash, exc)
