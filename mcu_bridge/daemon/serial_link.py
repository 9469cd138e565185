"""SerialLink: owns the serial port. Reads frames, writes commands, reconnects.

The bytes are handled by the sans-IO FrameDecoder; this module only moves
them. Reading happens on a thread of its own (`_Reader`): it waits in
poll() on the port, reads, feeds the decoder and hands complete frames to
`on_frames`, all without the event loop, so a frame costs no loop wake-up
(at 100 Hz that wake-up, asyncio's select and dispatch, was a third of the
daemon's CPU per frame). What must stay safe stays on the loop: the writer,
the reconnects, the silence watch, and whatever `on_frames` hands over.
The thread reads its own duplicate of the port's fd, so the transport may
close the port at any time; the link waits for the thread to end before it
opens the port again. Writing happens in one writer task on the loop that
sends one command per write and waits until the transport's buffer is
empty before taking the next, because the firmware only looks at the start
of each USB packet: two commands in one write would lose the second.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import logging
import math
import os
import select
import termios
import threading
import time
from collections.abc import Callable

import serial
import serial_asyncio

from ..protocol import FrameDecoder
from . import ports
from .send_threads import in_own_thread

log = logging.getLogger(__name__)

#: USB ids of the LGDXRobot2 MCU: Nov 2025 firmware, current firmware.
USB_IDS = ((0x0483, 0x5740), (0x1209, 0x7689))


#: The 2026-02 firmware sends no telemetry for about 6 s after USB comes up
#: (IMU calibration): a silence timeout does not count that window.
BOOT_GRACE = 7.0

#: The reader thread's poll() timeout (ms): how often an idle reader looks
#: whether it was asked to stop, should its wake-up byte ever be lost.
READER_POLL_MS = 1000
#: How long the link waits for the reader thread to end before it gives up
#: on the port (the thread ends within a read; this bounds a bug).
READER_JOIN_TIMEOUT = 5.0
#: How long a reset waits for the old port's close (on its thread) before
#: it opens the port again (a close can wait on the device for 30 s).
PORT_CLOSE_WAIT = 1.0
#: Bytes read at most per read: fewer wake-ups at high rates.
READ_SIZE = 65536
#: While bytes come, a blocking read returns after this long without any
#: (deciseconds, the tty's VTIME): how late a stop may be noticed then.
VTIME_DECISECONDS = 1


class NotConnected(Exception):
    """The serial link is down: nothing is queued."""


class WriteTimeout(Exception):
    """A write did not drain in time; the link is reset."""


class MotionRefused(Exception):
    """A command that moves the robot was dropped unwritten: the link no
    longer takes motion (shutdown), or it waited longer than its deadline."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason  # "closing" or "stale"


def _settle(fut: asyncio.Future, exc: BaseException | None = None) -> None:
    """Resolve a caller's future unless it is already done: a caller that
    was cancelled (or timed out) must never make the writer raise."""
    if fut.done():
        return
    if exc is None:
        fut.set_result(None)
    else:
        fut.set_exception(exc)


class _Item:
    """One queued command: its bytes, the caller's future, whether it moves
    the robot (only those are dropped on shutdown or when stale), and
    whether it is written even when its caller stopped waiting (a stop).
    `data` None: submit() already wrote it; the writer waits for its drain."""

    __slots__ = ("data", "fut", "moves", "deadline", "must")

    def __init__(self, data: bytes | None, fut: asyncio.Future, moves: bool, deadline: float | None, must: bool = False) -> None:
        self.data = data
        self.fut = fut
        self.moves = moves
        self.deadline = deadline
        self.must = must


def find_mcu_port() -> str | None:
    """The device path of the first attached LGDXRobot2 MCU, by USB id (blocking)."""
    from serial.tools import list_ports

    for info in sorted(list_ports.comports(), key=lambda i: i.device):
        if (info.vid, info.pid) in USB_IDS:
            return info.device
    return None


class _Protocol(asyncio.Protocol):
    def __init__(self, link: SerialLink) -> None:
        self.link = link
        self.lost: asyncio.Future = asyncio.get_running_loop().create_future()
        self.drained = asyncio.Event()
        self.drained.set()

    def connection_lost(self, exc) -> None:
        self.drained.set()
        if not self.lost.done():
            self.lost.set_result(exc)

    def pause_writing(self) -> None:
        self.drained.clear()

    def resume_writing(self) -> None:
        self.drained.set()


class _SerialTransport(serial_asyncio.SerialTransport):
    """pyserial-asyncio's transport for writing, closing and flow control;
    its reading is a thread's (`_Reader`), straight from the fd. (Its own
    read callback went through `Serial.read()`, which adds a select(), a
    Timeout object and a copy to every read.) Its closing is a thread's
    too (`_call_connection_lost`)."""

    def __init__(self, loop, protocol, serial_instance) -> None:
        super().__init__(loop, protocol, serial_instance)
        #: Done, on the loop, once the port's fd is closed (`_close_port`).
        self.closed: asyncio.Future = loop.create_future()

    def write(self, data) -> None:
        # Write at once when nothing is queued, as asyncio's own transports
        # do, instead of waiting a loop iteration for the fd to poll writable:
        # a command then leaves in the same iteration it was taken.
        if self._closing:
            return
        if not self._write_buffer:
            try:
                n = os.write(self._serial.fd, data)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError as e:
                self._fatal_error(serial.SerialException(f"write failed: {e.strerror or e}"), "serial write failed")
                return
            if n == len(data):
                return
            data = data[n:]
        super().write(data)  # queue the rest; the transport finishes it and pauses us meanwhile

    def _call_connection_lost(self, exc) -> None:
        """pyserial-asyncio's, but nothing here touches the tty: its flush()
        is a tcdrain(), which waits until the device has taken every byte
        queued, and on the loop a port that stopped taking bytes (the very
        reason a write timeout resets the link) would freeze the loop, and
        the watchdog with it. The port is closed on a thread of its own,
        its output discarded first on a reset (those bytes are stale, and
        every connect writes a stop first), or drained once the bridge
        shuts down (the link's close, or a reset after the shutdown began:
        the final stop must get out, and no connect follows to repeat it)."""
        if self._serial is None:  # a second abort before the first one's end ran
            return
        link = self._protocol.link
        ser, loop, closed = self._serial, self._loop, self.closed
        drain = link._motion_closed or link._closing
        try:
            self._protocol.connection_lost(exc)
        finally:
            self._write_buffer.clear()
            self._serial = self._protocol = self._loop = None
            try:
                threading.Thread(
                    target=_close_port, args=(ser, drain, loop, closed), name="serial-close", daemon=True
                ).start()
            except RuntimeError:  # out of threads: close it here, without waiting for the device
                _close_port(ser, False, None, None)
                _settle(closed)

    # The read path is not the loop's: instead of a reader on the selector,
    # a thread of its own (_Reader), started and stopped where asyncio would
    # add and remove the reader (after connection_made; on close and abort).

    _reader: _Reader | None = None

    def _ensure_reader(self) -> None:
        if self._reader is None and not self._closing:
            link = self._protocol.link
            try:
                self._reader = _Reader(self._serial.fd, link, self._reader_ended, self._loop)
                self._reader.start()
            except (OSError, RuntimeError) as e:  # out of fds or threads: a link that cannot read is down
                self._reader = None
                self._close(exc=serial.SerialException(f"cannot start the serial reader: {e}"))
                return
            self._has_reader = True

    def _remove_reader(self) -> None:
        if self._has_reader:
            self._reader.stop()
            self._has_reader = False

    def _reader_ended(self, exc: BaseException | None, fault: bool) -> None:
        """On the loop: the reader thread ended by itself. An I/O error or
        the end of file closes the link as a failed read did on the loop; an
        exception that is a bug in the read path ends it for good (the link
        raises it, as it raises a writer's)."""
        if fault:
            link = self._protocol.link if self._protocol is not None else None
            if self._closing or link is None:  # the link is going anyway: nobody raises it, so say it
                log.error("the serial reader failed", exc_info=exc)
            elif link._fault is None:
                link._fault = exc
            exc = serial.SerialException(f"serial reader failed: {type(exc).__name__}: {exc}")
        if not self._closing:
            self._close(exc=exc)


class _Reader:
    """The serial read path, on a thread of its own.

    It reads a file description of its own on the port (opened anew, so
    closing the port cannot make it read a recycled fd number, and its
    blocking mode is its own) and hands what came to the link
    (`_on_bytes`), on this thread. Nothing of the loop is touched per read.

    While bytes come it makes one blocking read per chunk, as the shortest
    relay does: a read returns with what came, or after VTIME (0.1 s) with
    nothing (VMIN 0). Then it waits in poll() on the port and a wake-up
    pipe instead, until bytes come again: idle, it costs nothing, and
    `stop()` wakes it at once (while streaming, within a read). A poll
    that times out is how it sees the MCU go quiet (the link's
    `on_quiet`). It ends when `stop()` is called (from the loop) or when
    the port fails; then, on the loop, `on_end(exc, fault)` (unless
    stopped) and `done` is set."""

    def __init__(self, fd: int, link: SerialLink, on_end, loop: asyncio.AbstractEventLoop) -> None:
        self._link = link
        self._on_end = on_end
        self._loop = loop
        self._stopping = False
        self._fd, own = _reopen(fd)
        #: Whether reads may block (a file description of its own, VMIN 0
        #: and VTIME set on the tty), else it only polls.
        self._can_block = own and _set_read_timeout(self._fd, VTIME_DECISECONDS)
        self._wake_r, self._wake_w = os.pipe()
        #: Set on the loop once the thread has ended and closed its fds.
        self.done: asyncio.Future = loop.create_future()
        self._thread = threading.Thread(target=self._run, name="serial-reader", daemon=True)

    def start(self) -> None:
        try:
            self._thread.start()
        except BaseException:
            for f in (self._fd, self._wake_r, self._wake_w):
                os.close(f)
            self._wake_w = None
            raise

    def stop(self) -> None:
        """Ask the thread to end (from the loop; returns at once)."""
        if self._stopping:
            return
        self._stopping = True
        if self._wake_w is not None:
            with contextlib.suppress(OSError):  # the thread ended already: the pipe has no reader
                os.write(self._wake_w, b"x")

    def _run(self) -> None:
        _name_thread(b"serial-reader")
        exc: BaseException | None = None
        fault = False
        fd = self._fd
        try:
            poller = select.poll()
            poller.register(fd, select.POLLIN)
            poller.register(self._wake_r, select.POLLIN)
            link = self._link
            read, on_bytes = os.read, link._on_bytes
            streaming = False  # reading blocking, while bytes come
            while not self._stopping:
                if streaming:
                    try:
                        data = read(fd, READ_SIZE)
                    except OSError as e:  # EIO: the device went away
                        exc = serial.SerialException(f"read failed: {e.strerror or e}")
                        break
                    if data:
                        on_bytes(data)
                        continue
                    # Nothing for VTIME, or the end of file: a hung-up tty
                    # says so at once.
                    if _hung_up(fd):
                        exc = serial.SerialException("device disconnected (end of file)")
                        break
                    streaming = False
                    os.set_blocking(fd, False)
                    continue
                ready = poller.poll(self._poll_timeout_ms())
                if self._stopping:
                    break
                if not ready:
                    if link.on_quiet is not None:
                        link._check_quiet()
                    continue
                try:
                    data = read(fd, READ_SIZE)
                except (BlockingIOError, InterruptedError):
                    continue
                except OSError as e:
                    exc = serial.SerialException(f"read failed: {e.strerror or e}")
                    break
                if not data:
                    exc = serial.SerialException("device disconnected (end of file)")
                    break
                on_bytes(data)
                if self._can_block:
                    streaming = True
                    os.set_blocking(fd, True)
        except BaseException as e:  # a bug in the read path: it must not end silently
            exc, fault = e, True
        finally:
            # The pipe's write end is the loop's (stop() writes to it): it
            # is closed there, so stop() never writes to a reused fd number.
            for f in (fd, self._wake_r):
                with contextlib.suppress(OSError):
                    os.close(f)
            with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
                self._loop.call_soon_threadsafe(self._ended, exc, fault)

    def _poll_timeout_ms(self) -> int:
        """Until the link would count the MCU as quiet, or the idle period."""
        link = self._link
        if link.on_quiet is None or link._quiet_told:
            return READER_POLL_MS
        last = link.last_frame_time or link.connected_since or time.monotonic()
        return max(1, min(READER_POLL_MS, math.ceil((last + link.quiet_after - time.monotonic()) * 1000) + 1))

    def _ended(self, exc: BaseException | None, fault: bool) -> None:
        with contextlib.suppress(OSError):
            os.close(self._wake_w)
        self._wake_w = None
        if not self._stopping or fault:
            self._on_end(exc, fault)
        if not self.done.done():
            self.done.set_result(None)


def _close_port(ser: serial.Serial, drain: bool, loop: asyncio.AbstractEventLoop | None, closed) -> None:
    """Off the loop: let what was written reach the device (`drain`), or
    discard it, then close the port; then settle `closed` on the loop.
    Both steps can wait on the device: a tcdrain() for as long as it takes
    no bytes, and a tty's last close for its closing_wait (30 s by
    default) while output is pending. (The port's exclusive lock is gone
    as soon as the close starts, so the link may open it again meanwhile.)"""
    try:
        try:
            if ser.fd is not None:
                if drain:
                    termios.tcdrain(ser.fd)
                else:
                    termios.tcflush(ser.fd, termios.TCOFLUSH)
        except (termios.error, OSError):
            pass  # the device was unplugged: nothing is left to send
        try:
            ser.close()
        except OSError as e:
            log.debug("closing the port: %s", e)
    finally:
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits
                loop.call_soon_threadsafe(_settle, closed)


def _reopen(fd: int) -> tuple[int, bool]:
    """(fd, own): a new file description on the file open at `fd`
    (Linux's /proc/self/fd), whose blocking mode is its own, not the
    transport's, which must never block; where that cannot be had, a
    duplicate of `fd` (own False: then the reader only polls)."""
    try:
        new = os.open(f"/proc/self/fd/{fd}", os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return os.dup(fd), False
    if os.path.sameopenfile(new, fd):
        return new, True
    os.close(new)  # (not the same file: never read another one)
    return os.dup(fd), False


def _set_read_timeout(fd: int, deciseconds: int) -> bool:
    """VMIN 0 and VTIME on the tty, so a blocking read returns after
    `deciseconds` without bytes. They bear on blocking reads only, which
    only the reader makes (the transport's fd is non-blocking). False if
    the fd is no tty."""
    try:
        attrs = termios.tcgetattr(fd)
        attrs[6][termios.VMIN] = 0
        attrs[6][termios.VTIME] = deciseconds
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
    except (termios.error, OSError):
        return False
    return True


def _hung_up(fd: int) -> bool:
    """After a read that returned nothing: whether the tty was hung up (the
    device went away) rather than the read timed out."""
    p = select.poll()
    p.register(fd, select.POLLIN)
    return any(ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL) for _, ev in p.poll(0))


def _name_thread(name: bytes) -> None:
    """Give the calling thread its name in the OS too (Linux: what top,
    /proc/<pid>/task/*/comm and the benchmarks' thread tables show)."""
    try:
        import ctypes

        ctypes.CDLL(None).prctl(15, name[:15], 0, 0, 0)  # PR_SET_NAME
    except Exception:
        pass


class SerialLink:
    """The serial side of the bridge.

    `run()` opens the port, keeps it open, and when it fails (EOF, I/O error,
    the device vanishing, a write that does not drain, or an optional
    silence timeout) closes it, reports `on_state(False)` and retries with a
    backoff up to `max_backoff` seconds, forever.
    """

    def __init__(
        self,
        port: str,
        *,
        on_frames: Callable[[list, int], None],
        on_state: Callable[[bool], None] = lambda up: None,
        max_backoff: float = 2.0,
        write_timeout: float = 1.0,
        silence_timeout: float = 0.0,
        min_backoff: float = 0.05,
        connect_command: bytes | None = None,
        on_quiet: Callable[[], None] | None = None,
        quiet_after: float = 0.5,
    ) -> None:
        self.port = port
        self.on_frames = on_frames
        self.on_state = on_state
        #: Called on the loop with True once no frame has come for
        #: `quiet_after` seconds since the last one (or since the connect),
        #: and with False at the next frame: the reader thread tells, so
        #: nothing on the loop has to wake up while frames stream to look
        #: for a stall, nor look at each frame to see one end. (`quiet`.)
        self.on_quiet = on_quiet
        self.quiet_after = quiet_after
        self._quiet_told = False  # (written by the reader thread only)
        self._loop_of_reader: asyncio.AbstractEventLoop | None = None
        self.max_backoff = max_backoff
        self.min_backoff = min_backoff
        self.write_timeout = write_timeout
        self.silence_timeout = silence_timeout
        #: Written first on every (re)connect, before anything queued: the stop.
        self.connect_command = connect_command
        self.decoder = FrameDecoder()
        self.device: str | None = None  # the path actually opened
        self.connected = False
        self.reconnects = 0  # successful connects after the first
        self.connects = 0
        #: Set once the first open was tried, whatever came of it (systemd's READY).
        self.tried = asyncio.Event()
        self.bytes_in = 0
        self.commands_written = 0
        self.last_error: str | None = None
        self.last_frame_time: float | None = None  # monotonic
        self.connected_since: float | None = None
        self._silence_hold_until = 0.0  # monotonic; see hold_silence()
        self._data_at_connect = 0
        self._transport = None
        self._protocol: _Protocol | None = None
        self._queue: collections.deque[_Item] = collections.deque()
        self._queued = asyncio.Event()
        #: The writer task waits for work with nothing queued: submit() may write itself.
        self._writer_idle = False
        self._fault: BaseException | None = None  # what broke submit()'s write: the writer raises it
        self._closing = False
        self._motion_closed = False
        self.motion_dropped = 0  # moving commands dropped unwritten (closing or stale)

    # --- reading ----------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        # On the reader thread. Every counter here and in the decoder has
        # this one writer; the loop only reads them (the status).
        rx_ns = time.time_ns()  # before decoding: a large chunk takes a while
        self.bytes_in += len(data)
        frames = self.decoder.feed(data)
        if frames:
            self.last_frame_time = time.monotonic()
            if self._quiet_told:  # the first frame after a quiet spell
                self._quiet_told = False
                self._tell_quiet(False)
            self.on_frames(frames, rx_ns)
        elif self.on_quiet is not None and not self._quiet_told:
            self._check_quiet()  # bytes, but no frame among them

    @property
    def quiet(self) -> bool:
        """Connected, and no frame for `quiet_after` since the last one (or
        since the connect), as the reader has told (`on_quiet`), or as the
        clock says: a reader thread that hangs tells nothing, and its
        silence must still show as a stall."""
        if not self.connected:
            return False
        if self._quiet_told:
            return True
        last = self.last_frame_time or self.connected_since
        return last is not None and time.monotonic() - last >= self.quiet_after

    def _check_quiet(self) -> bool:
        """On the reader thread: tell the loop (once) that no frame came
        for `quiet_after`. True if it was told, now or before."""
        if not self._quiet_told:
            last = self.last_frame_time or self.connected_since
            if last is None or time.monotonic() - last < self.quiet_after:
                return False
            self._quiet_told = True
            self._tell_quiet(True)
        return True

    def _tell_quiet(self, quiet: bool) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: shutting down
            self._loop_of_reader.call_soon_threadsafe(self.on_quiet, quiet)

    # --- writing ----------------------------------------------------------

    async def send(self, data: bytes, *, moves: bool = False, deadline: float | None = None, must: bool = False) -> None:
        """Write one command and wait until it has drained to the device.

        Raises NotConnected at once when the link is down (commands are
        never queued for later), and also when it goes down before the
        command was written. Raises WriteTimeout if it does not drain.
        A command that `moves` the robot raises MotionRefused instead of
        being written once motion is closed, or when its turn comes after
        `deadline` (monotonic): a backlog must not replay old velocities.
        A `must` command (a stop) is written even if the caller gave up."""
        fut = self.submit(data, moves=moves, deadline=deadline, must=must)
        if fut is not None:
            await fut

    def submit(self, data: bytes, *, moves: bool = False, deadline: float | None = None, must: bool = False) -> asyncio.Future | None:
        """`send` without the await: None when the command was written and
        drained at once, else the future `send` would wait for. Raises
        NotConnected and MotionRefused at once, as `send` does.

        The writer task is the only other writer, and it is idle with
        nothing queued: writing here keeps one command per write and a
        drain between commands, and saves the caller two loop iterations
        (its own task and the writer's wake-up) on the usual, idle path."""
        if not self.connected or self._fault is not None:
            raise NotConnected("serial link is down")
        if moves and self._motion_closed:
            raise MotionRefused("closing", "the bridge is shutting down")
        protocol, transport = self._protocol, self._transport
        if self._writer_idle and not self._queue and protocol.drained.is_set() and not transport.is_closing():
            try:
                transport.write(data)
            except Exception as e:
                # A bug, not an I/O error (those close the transport): it must
                # end the link as it would in the writer task, not just this command.
                self._fault = e
                self._writer_idle = False  # no one else writes through it before the writer raises
                self._queued.set()
                raise NotConnected(f"serial link failed: {type(e).__name__}: {e}") from e
            if transport.is_closing():  # the write failed, which closes the transport
                raise NotConnected("serial link closed during write")
            if protocol.drained.is_set():
                self.commands_written += 1
                return None
            # Part of it waits in the transport's buffer: the writer waits
            # for that drain before it writes anything else, and settles us.
            fut = asyncio.get_running_loop().create_future()  # (only now: the usual command needs none)
            self._queue.append(_Item(None, fut, False, None, must))
        else:
            fut = asyncio.get_running_loop().create_future()
            self._queue.append(_Item(data, fut, moves, deadline, must))
        self._queued.set()
        return fut

    def close_motion(self) -> None:
        """From now on refuse every command that moves the robot, and drop
        the queued ones unwritten (the shutdown stop is not one of them)."""
        self._motion_closed = True
        keep = collections.deque()
        for item in self._queue:
            if item.moves:
                self.motion_dropped += 1
                _settle(item.fut, MotionRefused("closing", "the bridge is shutting down"))
            else:
                keep.append(item)
        self._queue = keep

    async def _next(self) -> _Item:
        while not self._queue:
            if self._fault is not None:
                raise self._fault
            self._queued.clear()
            self._writer_idle = True
            try:
                await self._queued.wait()
            finally:
                self._writer_idle = False
        if self._fault is not None:
            raise self._fault
        return self._queue.popleft()

    async def _writer(self, transport, protocol: _Protocol) -> None:
        if self.connect_command is not None:
            # Before anything queued: a restarted bridge (or a replugged MCU)
            # must not leave the wheels at the last velocity they were given.
            fut = asyncio.get_running_loop().create_future()
            fut.add_done_callback(lambda f: f.cancelled() or f.exception())  # nobody awaits it
            self._queue.appendleft(_Item(self.connect_command, fut, False, None, True))
        while True:
            item = await self._next()
            fut = item.fut
            if item.data is not None:  # (None: submit() wrote it; only its drain is left)
                if fut.done() and not item.must:  # the caller gave up (cancelled)
                    continue
                if item.moves:
                    if self._motion_closed:
                        self.motion_dropped += 1
                        _settle(fut, MotionRefused("closing", "the bridge is shutting down"))
                        continue
                    if item.deadline is not None and time.monotonic() > item.deadline:
                        self.motion_dropped += 1
                        _settle(fut, MotionRefused("stale", "waited too long for the serial port; dropped unwritten"))
                        continue
                if transport.is_closing():
                    _settle(fut, NotConnected("serial link closed during write"))
                    return
                transport.write(item.data)
            try:
                if not protocol.drained.is_set():
                    await asyncio.wait_for(protocol.drained.wait(), self.write_timeout)
            except asyncio.TimeoutError:
                _settle(fut, WriteTimeout(f"write did not drain within {self.write_timeout} s"))
                self.last_error = "write timeout"
                transport.abort()
                return
            except asyncio.CancelledError:
                _settle(fut, NotConnected("serial link closed during write"))
                raise
            if protocol.lost.done() or transport.is_closing():  # a failed write closes the transport
                _settle(fut, NotConnected("serial link closed during write"))
                return
            self.commands_written += 1
            _settle(fut)

    def _fail_queued(self) -> None:
        while self._queue:
            _settle(self._queue.popleft().fut, NotConnected("serial link went down"))

    # --- connection -------------------------------------------------------

    async def _open(self):
        if self.port == "auto":
            device = await asyncio.to_thread(find_mcu_port)
            if device is None:
                raise OSError(ports.no_mcu_message())
        else:
            device = self.port
        # The open itself can block on a misbehaving USB device: keep it off
        # the loop, on a thread that cannot hold the daemon's exit.
        ser = await in_own_thread(
            functools.partial(serial.Serial, device, timeout=0, write_timeout=0, exclusive=True), name="serial-open")
        try:
            ser.reset_input_buffer()  # stale bytes from before we opened are not news
        except (serial.SerialException, OSError):
            pass
        loop = asyncio.get_running_loop()
        protocol = _Protocol(self)
        transport = _SerialTransport(loop, protocol, ser)
        # high=0: pause_writing fires on every write, resume_writing once the
        # buffer is empty again, so `drained` means "this command is out".
        transport.set_write_buffer_limits(high=0, low=0)
        return device, transport, protocol

    async def run(self) -> None:
        backoff = self.min_backoff
        try:
            while not self._closing:
                try:
                    device, transport, protocol = await self._open()
                except (OSError, serial.SerialException, ValueError) as e:
                    msg = await asyncio.to_thread(ports.describe_open_error, self.port, e)
                    if msg != self.last_error:
                        log.warning("cannot open the port: %s (retrying)", msg)
                    self.last_error = msg
                    self.tried.set()
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, self.max_backoff)
                    continue
                if self._closing:  # close() came while the port opened: nothing was written
                    transport.abort()
                    break
                got_frames = await self._serve(device, transport, protocol)
                if got_frames:
                    backoff = self.min_backoff
                else:
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, self.max_backoff)
        finally:
            self._fail_queued()

    async def _serve(self, device: str, transport, protocol: _Protocol) -> bool:
        self.device = device
        self.decoder.reset()
        self._transport, self._protocol = transport, protocol
        self.connects += 1
        if self.connects > 1:
            self.reconnects += 1
        frames_before = sum(self.decoder.frames.values())
        self._data_at_connect = self.decoder.frames["D"]
        self.connected = True
        self.tried.set()
        self.connected_since = time.monotonic()
        self.last_frame_time = None
        self._quiet_told = False
        self._loop_of_reader = asyncio.get_running_loop()
        self.last_error = None
        log.info("serial link up on %s", device)
        writer = asyncio.create_task(self._writer(transport, protocol), name="serial-writer")
        silence = asyncio.create_task(self._silence_watch(transport), name="serial-silence")
        try:
            self.on_state(True)
            # The writer only returns once the link is lost or reset; if it
            # ends any other way it has a bug, and that must not leave a
            # bridge that looks alive but never writes again.
            await asyncio.wait({protocol.lost, writer}, return_when=asyncio.FIRST_COMPLETED)
            if writer.done() and not writer.cancelled() and writer.exception() is not None:
                raise writer.exception()
            if self._fault is not None:  # the link was lost before the writer could raise it
                raise self._fault
            exc = await protocol.lost
            if exc is not None:
                self.last_error = str(exc) or type(exc).__name__
            log.warning("serial link down on %s: %s", device, self.last_error or "closed")
        finally:
            self.connected = False
            self.connected_since = None
            for task in (writer, silence):
                task.cancel()
            for task in (writer, silence):
                # A failed writer was raised above already; here only wait.
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            self._fail_queued()
            if not transport.is_closing():
                transport.abort()
            # connection_lost closes the serial fd (on a thread); let it run before retrying.
            with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(protocol.lost), 1.0)
                await asyncio.wait_for(asyncio.shield(transport.closed), PORT_CLOSE_WAIT)
            self._transport = self._protocol = None
            try:
                # The reader thread feeds the decoder and holds the port
                # open: it must be gone before the link is reported down
                # and the port is opened again.
                await self._reader_gone(transport._reader)
            finally:
                self.on_state(False)
        return sum(self.decoder.frames.values()) > frames_before

    async def _reader_gone(self, reader: _Reader | None) -> None:
        if reader is None:
            return
        reader.stop()  # (the transport stopped it already when it closed)
        try:
            await asyncio.wait_for(asyncio.shield(reader.done), READER_JOIN_TIMEOUT)
        except asyncio.TimeoutError:
            # Two readers on one decoder would corrupt it: end the link instead.
            raise RuntimeError(f"the serial reader thread did not end within {READER_JOIN_TIMEOUT} s") from None
        except asyncio.CancelledError:
            # Cancelled (the shutdown): the thread ends within a read; give
            # it that moment, bounded, then end cancelled, as asked.
            with contextlib.suppress(asyncio.TimeoutError, asyncio.CancelledError):
                await asyncio.wait_for(asyncio.shield(reader.done), 1.0)
            raise

    @property
    def telemetry_since_connect(self) -> bool:
        """Whether a McuData frame came since the port opened (the 2026-02
        firmware is still booting until one does)."""
        return self.connected and self.decoder.frames["D"] > self._data_at_connect

    def hold_silence(self, seconds: float) -> None:
        """The MCU is known to go quiet now (a flash write stops its loop):
        the silence timeout does not count the next `seconds`."""
        self._silence_hold_until = max(self._silence_hold_until, time.monotonic() + seconds)

    async def _silence_watch(self, transport) -> None:
        if self.silence_timeout <= 0:
            return
        period = min(self.silence_timeout / 4, 0.25)
        while True:
            await asyncio.sleep(period)
            now = time.monotonic()
            if not self.telemetry_since_connect:  # no McuData yet: the MCU may be booting (it answers gets meanwhile)
                last, limit = self.connected_since or now, max(self.silence_timeout, BOOT_GRACE)
            else:
                last, limit = max(self.last_frame_time, self._silence_hold_until), self.silence_timeout
            if now - last > limit:
                self.last_error = f"no frame for {self.silence_timeout} s"
                log.warning("serial link silent for %.1f s: reopening %s", self.silence_timeout, self.device)
                transport.abort()
                return

    async def close(self) -> None:
        """Stop reconnecting and close the port (pending writes fail). What
        was written goes out first (the shutdown's stop): off the loop, and
        waited for up to write_timeout."""
        self._closing = True
        transport = self._transport
        if transport is None:
            return
        if not transport.is_closing():
            transport.abort()  # (drained: the link is closing)
        try:
            await asyncio.wait_for(asyncio.shield(transport.closed), self.write_timeout)
        except asyncio.TimeoutError:
            log.warning("the port has not taken the last bytes written within %g s; going on without waiting",
                        self.write_timeout)
