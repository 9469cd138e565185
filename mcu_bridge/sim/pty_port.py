"""PtyPort: the virtual MCU's USB port, a pseudo-terminal.

Models the USB CDC side of github yukaitung/lgdxrobot2-mcu: usbd_cdc_if.c's
`CDC_Receive_FS` (one command per USB packet, `UsbPacketParser`, when
`usb_packets` is on) and `CDC_Transmit_FS` (USBD_BUSY while the previous
transfer is still going out, when `usb_busy_drop` is on), on a pty instead
of a cable.

The bridge opens the pty's slave side (`path`) like any serial port. The
port keeps the slave open itself (so the master never sees a hang-up when a
client closes), reads commands from the master and writes frames to it. The
master is non-blocking: when nobody reads the slave and the pty's buffer
(about 15 kB) fills up, frames are dropped and the stale backlog is
flushed, like a USB CDC device whose host is not reading; the loop never
blocks and memory stays bounded. Unplugging closes both sides (the pts path
vanishes, like the cable pulled), replugging opens a new pty, and an
optional symlink (`link`) follows it as udev would.
"""

from __future__ import annotations

import asyncio
import logging
import os
import random
import termios
import time
import tty
from collections import deque
from collections.abc import Callable
from pathlib import Path

from mcu_bridge.protocol import Command, CommandDecoder, UsbPacketParser
from mcu_bridge.protocol.command_decoder import USB_PACKET_SIZE

log = logging.getLogger("mcu_bridge.sim")

#: Frames (or frames being written in pieces) waiting for the pty at most.
MAX_QUEUED_FRAMES = 16
#: A pty that takes nothing for this long has no reader: its backlog is flushed.
OVERFLOW_AFTER = 0.5
#: Raw chunks kept in `PtyPort.reads`.
MAX_READS_KEPT = 10000
#: Bytes read and held during a flash write at most (one read per host write:
#: a few bytes each); past that the rest waits in the pty, where it merges.
MAX_HELD_BYTES = 64 * 1024
#: Seconds one 64-byte USB packet keeps the transmitter busy: about 1 MB/s,
#: a full-speed CDC device whose host polls all the time (an estimate).
USB_PACKET_TIME = 64e-6


class PtyPort:
    """The pty a client opens, with the USB receive and transmit of the
    firmware. `on_commands` gets the commands decoded from each read;
    `rng` cuts split writes; `piece_gap` is the pause between the pieces.
    `name` (the revision) goes into the log line of each plug."""

    def __init__(
        self,
        *,
        link: str | os.PathLike | None,
        usb_packets: bool,
        usb_busy_drop: bool,
        usb_packet_time: float,
        rng: random.Random,
        piece_gap: float,
        on_commands: Callable[[list[Command]], None],
        name: str,
    ) -> None:
        self.link = Path(link) if link is not None else None
        self.usb_packets = bool(usb_packets)
        self.usb_busy_drop = bool(usb_busy_drop)
        self.usb_packet_time = float(usb_packet_time)
        self._rng = rng
        self._piece_gap = piece_gap
        self._on_commands = on_commands
        self._name = name
        #: Each raw chunk read from the pty master.
        self.reads: deque[bytes] = deque(maxlen=MAX_READS_KEPT)
        self.frames_sent = 0  # frames (telemetry and replies) fully written
        self.frames_dropped = 0  # not written: buffer full, stalled or unplugged
        self.overflows = 0  # times the pty buffer was full and flushed
        self.usb_busy_drops = 0  # frames and replies dropped while the transmitter was busy
        self.plug_count = 0  # ptys opened so far (1 after start, +1 per replug)

        self._loop: asyncio.AbstractEventLoop | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._device_path: str | None = None
        self._decoder: CommandDecoder | UsbPacketParser = CommandDecoder()
        self._reading = True  # False while the firmware is held (a flash write)
        self._reader_armed = False
        #: What was read while the firmware was held: one entry per read, each
        #: one USB transfer, run in order when it is released (set_reading).
        self._held: deque[bytes] = deque()
        self._held_bytes = 0
        self._outq: deque[list[bytes]] = deque()
        self._out_started = False
        self._pump_timer: asyncio.TimerHandle | None = None
        self._writer_armed = False
        self._blocked_since: float | None = None
        self._tx_busy_until = 0.0

    # --- state ------------------------------------------------------------------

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
    def usb_packets_ignored(self) -> int:
        """USB packets that ran no command (usb_packets mode), since the last plug."""
        d = self._decoder
        return d.packets_ignored if isinstance(d, UsbPacketParser) else 0

    # --- plug and unplug --------------------------------------------------------

    def open(self, loop: asyncio.AbstractEventLoop) -> None:
        """Plug in: a new pty (new pts path; the link, if any, pointed at it)."""
        self._loop = loop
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
        except BaseException:
            os.close(master)
            os.close(slave)
            raise
        self._master, self._slave = master, slave
        self._arm_reader()  # a held firmware too: see set_reading
        self._decoder = UsbPacketParser() if self.usb_packets else CommandDecoder()
        self.plug_count += 1
        log.info("virtual MCU (%s) on %s", self._name, device_path)

    def close(self) -> None:
        """Unplug: close the pty (both sides): the pts path vanishes, a
        client's reads hit end-of-file / EIO, and the link is removed, as
        udev would. What is queued is dropped."""
        if self._master is None:
            return
        loop = self._loop
        if loop is not None:
            if self._reader_armed:
                loop.remove_reader(self._master)
            if self._writer_armed:
                loop.remove_writer(self._master)
        self._reader_armed = self._writer_armed = False
        self._held.clear()  # the cable pulled: the transfers the host was retrying are gone
        self._held_bytes = 0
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

    # --- input ----------------------------------------------------------------

    def set_reading(self, on: bool) -> None:
        """Run commands (True), or hold them while the firmware is held
        (False: the USB interrupt is busy writing the flash).

        Held, the port still reads the pty and keeps each read as it came,
        to run in order on release (until one of them holds the firmware
        again). Leaving the bytes in the pty instead would lose commands in
        usb_packets mode: the firmware only NAKs during the write, and the
        host retries each of its writes as a transfer of its own, but the
        pty merges every write of the stall into one read, which the parser
        takes for one transfer and runs only its first command. Read at
        once, a host that writes one command at a time, each drained, gives
        one read per write, as it does when the firmware is not held."""
        if on == self._reading:
            return
        self._reading = on
        if not on:
            return
        while self._held and self._reading:
            data = self._held.popleft()
            self._held_bytes -= len(data)
            self._deliver(data)
        self._arm_reader()  # if the held reads had filled up

    def _arm_reader(self) -> None:
        loop, master = self._loop, self._master
        if loop is not None and master is not None and not self._reader_armed and self._held_bytes < MAX_HELD_BYTES:
            loop.add_reader(master, self._on_readable)
            self._reader_armed = True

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
        if self._reading:
            self._deliver(data)
            return
        self._held.append(data)
        self._held_bytes += len(data)
        if self._held_bytes >= MAX_HELD_BYTES and self._loop is not None:
            # Memory stays bounded: the rest waits in the pty (and merges there).
            self._loop.remove_reader(self._master)
            self._reader_armed = False

    def _deliver(self, data: bytes) -> None:
        """One read, one USB transfer: its commands to the firmware."""
        self._on_commands(self._decoder.feed(data))

    # --- output -----------------------------------------------------------------

    def usb_transmit(self, length: int) -> bool:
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

    def send(self, data: bytes, *, split: bool = False) -> None:
        """Queue data for the pty; `split` writes it in 2 or 3 pieces with
        `piece_gap` between them."""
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
        if split and len(data) > 1:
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
                # The pty is full. Wait for the reader; send decides when it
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
                self._pump_timer = self._loop.call_later(self._piece_gap, self._pump)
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
