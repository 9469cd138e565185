"""VirtualMcu: the asyncio shell around FirmwareModel, on a pseudo-terminal.

The bridge opens the pty's slave side (`mcu.path`) like any serial port. The
simulator keeps the slave open itself (so the master never sees a hang-up
when a client closes), reads commands from the master and writes frames to
it. The master is non-blocking: when nobody reads the slave and the pty's
buffer (about 15 kB) fills up, frames are dropped and the stale backlog is
flushed, like a USB CDC device whose host is not reading; the loop never
blocks and memory stays bounded.

The PID tick runs on the loop's monotonic clock against absolute deadlines
(start + k * period), so the rate does not drift with the loop's overhead;
a tick that is late runs at once, and if the loop falls more than
`max(5 periods, 100 ms)` behind, the missed ticks are skipped (one tick then
covers the gap, as its dt and response_time show) instead of bursting.

Timing traps of the firmware (docs/FIRMWARE.md), each an option:

- `boot_delay` (default: the revision's, `firmware.BOOT_DELAY`: 6.01 s on
  2026-02, 0 on 2025-11): no telemetry that long after start (the IMU
  calibration); commands are taken, but main.c then loads the flash and
  zeroes the targets and the transform.
- `flash_write_time` (default: the revision's, `firmware.FLASH_WRITE_TIME`,
  about 1 s): `R` erases and programs flash inside the USB interrupt; for
  that long nothing ticks, nothing is sent and no command is read. The
  HAL tick stands still meanwhile, so the next frame's response_time (and
  the PID's dt) covers only the time from the last tick to the `R`.
- `usb_packets` (default off): commands are parsed like the firmware, one
  per USB packet at its first byte (`UsbPacketParser`), each read of the pty
  standing for one USB transfer. Off by default because a pty merges
  writes the host made separately when the simulator reads late.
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
import termios
import time
import tty
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from mcu_bridge.protocol import (
    Command,
    CommandDecoder,
    SavePid,
    UsbPacketParser,
    encode_frame,
)
from mcu_bridge.protocol.command_decoder import USB_PACKET_SIZE

from .firmware import (
    BOOT_DELAY,
    DEFAULT_BATTERY1_VOLTAGE,
    DEFAULT_BATTERY2_VOLTAGE,
    DEFAULT_SERIAL,
    FLASH_WRITE_TIME,
    FirmwareModel,
)
from .flash import FlashSettings, load_flash, save_flash

log = logging.getLogger("mcu_bridge.sim")

#: Frames (or frames being written in pieces) waiting for the pty at most.
MAX_QUEUED_FRAMES = 16
#: Commands kept in `VirtualMcu.commands`; the oldest half goes when full.
MAX_COMMANDS_KEPT = 20000
#: A pty that takes nothing for this long has no reader: its backlog is flushed.
OVERFLOW_AFTER = 0.5
#: Raw chunks kept in `VirtualMcu.reads`.
MAX_READS_KEPT = 10000
#: Seconds one 64-byte USB packet keeps the transmitter busy: about 1 MB/s,
#: a full-speed CDC device whose host polls all the time (an estimate).
USB_PACKET_TIME = 64e-6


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
        self.boot_delay = float(boot_delay or 0.0)
        self.flash_write_time = float(flash_write_time or 0.0)
        self.usb_packets = bool(usb_packets)
        self.usb_busy_drop = bool(usb_busy_drop)
        self.usb_packet_time = float(usb_packet_time)
        self.rate_hz = float(rate_hz)
        self._period = 1.0 / self.rate_hz
        self.flash = Path(flash) if flash is not None else None
        self.link = Path(link) if link is not None else None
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
            booting=self.boot_delay > 0,
        )
        self.faults = faults if faults is not None else Faults()
        self._rng = random.Random(f"{seed}/faults" if seed is not None else None)

        #: (time.monotonic() at receipt, command), oldest first.
        self.commands: list[tuple[float, Command]] = []
        #: Each raw chunk read from the pty master.
        self.reads: deque[bytes] = deque(maxlen=MAX_READS_KEPT)
        #: Called with each decoded command, after the model has applied it.
        self.on_command: list[Callable[[Command], object]] = []
        #: Called with each McuData frame the model makes (sent or dropped).
        self.on_frame: list[Callable[[object], object]] = []
        self.frames_sent = 0  # frames (telemetry and replies) fully written
        self.replies_dropped = 0  # by drop_reply_ratio or while stalled
        self.frames_dropped = 0  # not written: buffer full, stalled or unplugged
        self.overflows = 0  # times the pty buffer was full and flushed
        self.flash_writes = 0
        self.ticks_skipped = 0
        self.usb_busy_drops = 0  # frames and replies dropped while the transmitter was busy
        self.stalls = 0  # flash writes that held the firmware
        #: True until the boot delay has passed (no telemetry yet).
        self.booting = self.model.booting
        self.plug_count = 0  # ptys opened so far (1 after start, +1 per replug)

        self._loop: asyncio.AbstractEventLoop | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._device_path: str | None = None
        self._decoder: CommandDecoder | UsbPacketParser = CommandDecoder()
        self._waiters: list[tuple[asyncio.Future, Callable[[Command], bool] | None]] = []
        self._outq: deque[list[bytes]] = deque()
        self._out_started = False
        self._pump_timer: asyncio.TimerHandle | None = None
        self._writer_armed = False
        self._blocked_since: float | None = None
        self._tick_handle: asyncio.TimerHandle | None = None
        self._t0 = 0.0
        self._k = 0
        self._running = False
        self._last_tick = 0.0
        self._tx_busy_until = 0.0
        self._stall_handle: asyncio.TimerHandle | None = None
        self._deferred: list[Command] = []
        self._stall_ms: int | None = None
        self._boot_started = 0.0

    # --- properties ---------------------------------------------------------

    @property
    def path(self) -> str:
        """What to open: the link when one was given, else the pts device
        (after an unplug without a link: the last, vanished, pts path)."""
        if self.link is not None:
            return str(self.link)
        if self._device_path is None:
            raise RuntimeError("the simulator has not been started")
        return self._device_path

    @property
    def device_path(self) -> str | None:
        """The current /dev/pts/N, None while unplugged or not started."""
        return self._device_path if self.plugged else None

    @property
    def plugged(self) -> bool:
        return self._master is not None

    @property
    def running(self) -> bool:
        return self._running

    @property
    def usb_packets_ignored(self) -> int:
        """USB packets that ran no command (usb_packets mode), since the last plug."""
        d = self._decoder
        return d.packets_ignored if isinstance(d, UsbPacketParser) else 0

    @property
    def revision(self) -> str:
        return self.model.revision

    # --- lifecycle -------------------------------------------------------------

    async def start(self) -> None:
        if self._running:
            return
        self._loop = asyncio.get_running_loop()
        self._open_pty()
        self._running = True
        now = self._loop.time()
        self._boot_started = now
        if self.booting:
            self._tick_handle = self._loop.call_at(now + self.boot_delay, self._boot_done)
        else:
            self._start_ticks(now)

    def _start_ticks(self, now: float) -> None:
        assert self._loop is not None
        self._t0 = now
        self._k = 0
        self._last_tick = now
        self._tick_handle = self._loop.call_at(self._t0 + self._period, self._on_tick)

    def _boot_done(self) -> None:
        assert self._loop is not None
        self.model.finish_boot()
        self.booting = False
        log.info("virtual MCU booted after %.3f s", self.boot_delay)
        self._start_ticks(self._loop.time())

    async def stop(self) -> None:
        if not self._running:
            return
        self._running = False
        if self._tick_handle is not None:
            self._tick_handle.cancel()
            self._tick_handle = None
        if self._stall_handle is not None:
            self._stall_handle.cancel()
            self._stall_handle = None
        self.unplug()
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
        if self._master is None:
            return
        loop = self._loop
        if loop is not None:
            if self._stall_handle is None:
                loop.remove_reader(self._master)
            if self._writer_armed:
                loop.remove_writer(self._master)
        self._writer_armed = False
        if self._pump_timer is not None:
            self._pump_timer.cancel()
            self._pump_timer = None
        self.frames_dropped += len(self._outq)
        self._outq.clear()
        self._out_started = False
        master, slave = self._master, self._slave
        self._master = self._slave = None
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self._remove_link()
        log.info("pty %s closed", self._device_path)

    async def replug(self) -> None:
        """A new pty (new pts path; the link, if any, re-pointed at it). The
        model state is kept, like re-plugging the USB cable of a powered MCU."""
        if self._master is not None:
            return
        if not self._running:
            raise RuntimeError("the simulator is not running")
        self._open_pty()

    def _open_pty(self) -> None:
        self._blocked_since = None
        master, slave = os.openpty()
        try:
            # Raw at once: no echo, no CR/LF translation, no signals, 8 bits.
            # Frames are binary: 0x0D, 0x11, 0x03 ... occur inside floats.
            tty.setraw(slave, termios.TCSANOW)
            os.set_blocking(master, False)
            device_path = os.ttyname(slave)
            self._device_path = device_path
            if self.link is not None:
                self._make_link(device_path)
            assert self._loop is not None
            if self._stall_handle is None:  # a stalled firmware reads nothing
                self._loop.add_reader(master, self._on_readable)
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self._master, self._slave = master, slave
        self._decoder = UsbPacketParser() if self.usb_packets else CommandDecoder()
        self.plug_count += 1
        log.info("virtual MCU (%s) on %s", self.model.revision, device_path)

    def _make_link(self, target: str) -> None:
        link = self.link
        assert link is not None
        if link.exists() or link.is_symlink():
            if not link.is_symlink():
                raise FileExistsError(f"{link} exists and is not a symlink; not replacing it")
        tmp = link.with_name(f".{link.name}.{os.getpid()}.tmp")
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        try:
            os.symlink(target, tmp)
            os.replace(tmp, link)  # atomic: a client never sees the link missing or half made
        except OSError as exc:
            try:
                tmp.unlink()
            except OSError:
                pass
            raise OSError(exc.errno, f"cannot create the link {link}: {exc.strerror}") from None

    def _remove_link(self) -> None:
        link = self.link
        if link is None:
            return
        try:
            if os.readlink(link) == self._device_path:
                link.unlink()
        except OSError:
            pass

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

    # --- input ----------------------------------------------------------------

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            log.warning("reading the pty master failed: %s", exc)
            return
        if not data:
            return
        self.reads.append(data)
        self._process(self._decoder.feed(data))

    def _process(self, commands: list[Command]) -> None:
        now = time.monotonic()
        assert self._loop is not None
        received = self._loop.time()
        for n, cmd in enumerate(commands):
            self._received(now, cmd)
            if isinstance(cmd, SavePid) and self.flash_write_time > 0 and self._running:
                # Nothing else runs until the flash is written: the rest waits.
                self._deferred = list(commands[n + 1 :])
                self._stall(received)
                return

    # --- the flash-write stall ---------------------------------------------------

    def _stall(self, received: float) -> None:
        """The R came in at loop time `received`; the stall runs from there
        (writing the flash file in the shell may have taken a while already)."""
        loop = self._loop
        assert loop is not None
        now = received
        self.stalls += 1
        if not self.booting and now >= self._t0 + (self._k + 1) * self._period:
            # A tick the loop has not run yet was due before the R: on the
            # firmware it would have come first.
            self._on_tick()
        if self._tick_handle is not None:
            self._tick_handle.cancel()
            self._tick_handle = None
        if self._master is not None:
            loop.remove_reader(self._master)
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
        if self._master is not None:
            loop.add_reader(self._master, self._on_readable)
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
        deferred, self._deferred = self._deferred, []
        if deferred:
            self._process(deferred)

    def _boot_end(self) -> float:
        return self._boot_started + self.boot_delay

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
            elif not self._usb_transmit(len(encode_frame(reply))):
                self.replies_dropped += 1
            else:
                self._send(encode_frame(reply))

    def _usb_transmit(self, length: int) -> bool:
        """CDC_Transmit_FS: False (USBD_BUSY, the data is dropped) while the
        previous transfer is still going out, when usb_busy_drop is on."""
        if not self.usb_busy_drop:
            return True
        assert self._loop is not None
        now = self._loop.time()
        if now < self._tx_busy_until:
            self.usb_busy_drops += 1
            return False
        packets = length // USB_PACKET_SIZE + 1  # a full last packet needs a zero-length one
        self._tx_busy_until = now + packets * self.usb_packet_time
        return True

    # --- the tick ---------------------------------------------------------------

    def _on_tick(self) -> None:
        loop = self._loop
        assert loop is not None
        now = loop.time()
        k_prev = self._k
        self._k += 1
        deadline = self._t0 + self._k * self._period
        if now - deadline > max(5 * self._period, 0.1):
            # Far behind (the loop was blocked): skip the missed ticks.
            k_now = int((now - self._t0) / self._period)
            self.ticks_skipped += k_now - self._k
            self._k = k_now
        # dt on the tick schedule (the firmware's hardware timer), not the
        # wake-up jitter of the loop; a skip shows as one long tick.
        dt = (self._k - k_prev) * self._period
        self._last_tick = self._t0 + self._k * self._period
        self._run_tick(dt, None)
        self._tick_handle = loop.call_at(self._t0 + (self._k + 1) * self._period, self._on_tick)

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
            if not self.plugged or f.stalled:
                self.frames_dropped += 1
            elif not self._usb_transmit(len(data)):
                self.frames_dropped += 1
            else:
                if f.garbage_ratio > 0 and self._rng.random() < f.garbage_ratio:
                    count = self._rng.randint(1, max(1, int(f.garbage_max)))
                    data = self._rng.randbytes(count) + data
                self._send(data)

    # --- output -----------------------------------------------------------------

    def _send(self, data: bytes) -> None:
        if self._master is None:
            self.frames_dropped += 1
            return
        if len(self._outq) >= MAX_QUEUED_FRAMES:
            blocked = self._blocked_since
            if blocked is not None and time.monotonic() - blocked > OVERFLOW_AFTER:
                # Nobody has read for a long while: start afresh.
                self._overflow()
            else:
                # A reader that is only slow for a moment: this frame is lost,
                # as on a USB device whose host does not poll in time.
                self.frames_dropped += 1
                return
        if self.faults.split_writes and len(data) > 1:
            cuts = sorted(self._rng.sample(range(1, len(data)), min(len(data) - 1, self._rng.randint(1, 2))))
            pieces = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)])]
        else:
            pieces = [data]
        self._outq.append(pieces)
        if self._pump_timer is None and not self._writer_armed:
            self._pump()

    def _pump(self) -> None:
        self._pump_timer = None
        q = self._outq
        while q and self._master is not None:
            pieces = q[0]
            piece = pieces[0]
            try:
                n = os.write(self._master, piece)
            except (BlockingIOError, InterruptedError):
                # The pty is full. Wait for the reader; _send decides when it
                # has been gone long enough to flush the backlog.
                if self._blocked_since is None:
                    self._blocked_since = time.monotonic()
                self._arm_writer()
                return
            except OSError as exc:
                log.warning("writing the pty master failed: %s", exc)
                self.frames_dropped += len(q)
                q.clear()
                self._out_started = False
                return
            if n < len(piece):
                # Partly taken: the pty is full now, as after an EAGAIN.
                if self._blocked_since is None:
                    self._blocked_since = time.monotonic()
                pieces[0] = piece[n:]
                self._out_started = True
                self._arm_writer()
                return
            self._blocked_since = None
            pieces.pop(0)
            if pieces:
                self._out_started = True
                assert self._loop is not None
                self._pump_timer = self._loop.call_later(min(0.001, self._period / 4), self._pump)
                return
            q.popleft()
            self._out_started = False
            self.frames_sent += 1

    def _arm_writer(self) -> None:
        if not self._writer_armed and self._master is not None and self._loop is not None:
            self._loop.add_writer(self._master, self._on_writable)
            self._writer_armed = True

    def _on_writable(self) -> None:
        if self._writer_armed and self._master is not None and self._loop is not None:
            self._loop.remove_writer(self._master)
        self._writer_armed = False
        self._pump()

    def _overflow(self) -> None:
        """The pty is full: nobody reads it. Drop what is queued and flush the
        unread backlog, so a client that opens the port later gets fresh
        frames, not ones from when the buffer filled up."""
        self.overflows += 1
        self._blocked_since = None
        self.frames_dropped += len(self._outq)
        self._outq.clear()
        self._out_started = False
        if self._pump_timer is not None:
            self._pump_timer.cancel()
            self._pump_timer = None
        if self._writer_armed and self._master is not None and self._loop is not None:
            self._loop.remove_writer(self._master)
        self._writer_armed = False
        if self._slave is not None:
            try:
                termios.tcflush(self._slave, termios.TCIFLUSH)
            except termios.error as exc:
                log.warning("flushing the pty failed: %s", exc)

    # --- flash ------------------------------------------------------------------

    def _write_flash(self, settings: FlashSettings) -> None:
        if self.flash is None:
            return
        try:
            save_flash(self.flash, settings)
            self.flash_writes += 1
        except OSError as exc:
            log.error("cannot write flash file %s: %s", self.flash, exc)
