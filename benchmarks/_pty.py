"""The MCU side of the benchmarks: a pty the bridge (or a baseline) reads
McuData frames from, the 256 realistic template frames written to it (with
sequence numbers stamped in), their JSON as the bridge publishes it, and
the pacing of frames against absolute deadlines.

The writers here are the stand-in for the firmware: one that waits for the
reader (nothing lost before the read) and one that drops a frame when the
reader is behind, as the firmware does when USB is busy.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import struct
import sys
import termios
import time
import tty
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import codec  # noqa: E402  (benchmarks/codec.py: the realistic frame stream)
import msgspec  # noqa: E402

from mcu_bridge.protocol import (  # noqa: E402
    CommandDecoder,
    FrameDecoder,
    GetSerialNumber,
    McuSerialNumber,
    encode_frame,
)

FRAME_LEN = 116
SEQ = struct.Struct("<I")


def paced(count: int, rate: float, start: float | None = None):
    """Yield (first, end) index ranges of items due at `rate` per second
    against absolute deadlines (item i at start + i / rate, CLOCK_MONOTONIC
    seconds), sleeping until the next one is due: no drift, and items that
    fell due together (after a descheduling) come out together."""
    period = 1.0 / rate
    t0 = time.monotonic() + 0.001 if start is None else start
    i = 0
    while i < count:
        now = time.monotonic()
        due = min(count, int((now - t0) / period) + 1)
        if due <= i:
            time.sleep(max(0.0, t0 + i * period - now))
            continue
        yield i, due
        i = due


def template_frames() -> list[bytes]:
    """256 distinct, realistic 116-byte McuData frames (from codec.make_stream)."""
    stream = codec.make_stream(256)
    return [stream[i : i + FRAME_LEN] for i in range(0, len(stream), FRAME_LEN)]


def template_json() -> list[tuple[bytes, bytes]]:
    """The bridge's JSON of each template frame, split around response_time:
    (b'{"response_time":', b',"transform":...}')."""
    dec = FrameDecoder()
    out = []
    for frame in dec.feed(b"".join(template_frames())):
        js = msgspec.json.encode(frame)
        head = b'{"response_time":'
        assert js.startswith(head)
        out.append((head, js[js.index(b",") :]))
    return out


def seq_of(payload: bytes) -> int:
    """response_time out of a McuData JSON payload (it is the first field)."""
    if payload.startswith(b'{"response_time":'):
        return int(payload[17 : payload.index(b",", 17)])
    return json.loads(payload)["response_time"]


#: The dropping writer drops a frame while this many bytes wait unread
#: (the tty's read buffer: FIONREAD on the slave counts up to 4095).
DROP_ABOVE = 4095


class Pty:
    """The MCU side of a pty: the benchmark writes frames to the master and
    reads the bridge's commands from it. The slave stays open here too, so
    the pty lives as long as this object whoever else opens or closes it."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.frames = template_frames()
        self.cmd = CommandDecoder()
        self._pending = b""  # bytes accepted by nobody yet (a short write)
        self.bytes_written = 0
        self.frames_dropped = 0  # by the dropping writer (write_paced(drop=True))

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Pty:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def frame(self, seq: int) -> bytes:
        f = bytearray(self.frames[seq & 0xFF])
        SEQ.pack_into(f, 3, seq & 0xFFFFFFFF)
        return bytes(f)

    def _write_all(self, data, deadline: float | None = None, stall: float = 20.0) -> bool:
        """Write every byte (waiting for room); False if `deadline` passed
        first (the rest is kept for the next write). Raises if the pty takes
        nothing for `stall` seconds (the daemon is gone or stuck)."""
        data = self._pending + bytes(data)
        self._pending = b""
        last_progress = time.monotonic()
        while data:
            try:
                n = os.write(self.master, data)
                self.bytes_written += n
                data = data[n:]
                last_progress = time.monotonic()
            except BlockingIOError:
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    self._pending = data
                    return False
                if now - last_progress > stall:
                    raise TimeoutError(f"the pty took no byte for {stall} s: is the daemon reading?")
                timeout = 0.5 if deadline is None else min(0.5, deadline - now)
                select.select([], [self.master], [], timeout)
            self.drain()
        return True

    def drain(self) -> list:
        """Read whatever the bridge wrote (commands) without blocking."""
        out = []
        while True:
            try:
                data = os.read(self.master, 65536)
            except (BlockingIOError, OSError):
                return out
            if not data:
                return out
            out += self.cmd.feed(data)

    def write_frames(self, first_seq: int, count: int) -> None:
        self._write_all(b"".join(self.frame(s) for s in range(first_seq, first_seq + count)))

    def write_paced(self, first_seq: int, count: int, rate: float, start: float | None = None,
                    *, drop: bool = False) -> dict[int, int]:
        """Write `count` frames at `rate` frames/s against absolute deadlines
        (frame i at `start` + i / rate, CLOCK_MONOTONIC seconds); each frame
        due by the time of a write goes out in that write. Returns
        {seq: monotonic_ns at write} of the frames written.

        The default writer blocks until the pty takes every byte: it waits
        for the daemon, so nothing can be lost before the daemon's read.
        `drop=True` behaves like the firmware, which drops a frame when USB
        is busy, i.e. when the host has not read what it was sent: a frame
        is not written (and not in the result; `frames_dropped` counts it)
        while more than DROP_ABOVE bytes wait unread in the pty. The pty
        itself would take about 19 KB before refusing; the tty's 4 KiB read
        buffer is the limit used, which is stricter than a real USB link
        (the host's cdc-acm buffers more)."""
        sent: dict[int, int] = {}
        for i, due in paced(count, rate, start):
            stamp = time.monotonic_ns()
            seqs = range(first_seq + i, first_seq + due)
            if drop:
                for s in seqs:
                    if self._write_or_drop(self.frame(s)):
                        sent[s] = stamp
                    else:
                        self.frames_dropped += 1
                self.drain()
                continue
            self._write_all(b"".join(self.frame(s) for s in seqs))
            for s in seqs:
                sent[s] = stamp
        return sent

    def unread(self) -> int:
        """Bytes written to the pty and not yet read by the daemon, as the
        tty's read buffer counts them (it holds 4095 at most; more waits
        behind it)."""
        return struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"))[0]

    def _write_or_drop(self, frame: bytes) -> bool:
        """One frame if the reader has kept up: True if it went in whole,
        False if it was dropped because more than DROP_ABOVE bytes (less
        one frame) were still unread, or the pty took nothing. A frame the
        pty took only part of is completed (a wire never carries half a frame)."""
        if self._pending:
            self._write_all(b"")
        if self.unread() > DROP_ABOVE - len(frame):
            return False
        try:
            n = os.write(self.master, frame)
        except BlockingIOError:
            return False
        self.bytes_written += n
        if n < len(frame):
            self._pending = frame[n:]
            self._write_all(b"")
        return True

    def write_flat_out(self, first_seq: int, seconds: float, batch: int = 64) -> int:
        """Write frames as fast as the pty takes them for `seconds`; returns
        the number of whole frames written (the rest of a short write is
        completed before returning). One prebuilt chunk of `batch` frames,
        sequence numbers patched in place, keeps the writer cheap."""
        start_bytes = self.bytes_written - len(self._pending)
        chunk = bytearray(b"".join(self.frames[i & 0xFF] for i in range(batch)))
        offsets = range(3, batch * FRAME_LEN, FRAME_LEN)
        pack = SEQ.pack_into
        seq = first_seq
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for j, off in enumerate(offsets):
                pack(chunk, off, (seq + j) & 0xFFFFFFFF)
            seq += batch
            self._write_all(chunk, deadline=end)
        self._write_all(b"")  # finish the frame in flight
        return (self.bytes_written - start_bytes) // FRAME_LEN

    def answer_serial_number(self, timeout: float = 3.0) -> bool:
        """Wait for the bridge's get_serial_number after connect and answer it,
        so the daemon is in its steady state before anything is measured."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(isinstance(c, GetSerialNumber) for c in self.drain()):
                self._write_all(encode_frame(McuSerialNumber("0000BEEF0000CAFE00001234", 0xBEEF, 0xCAFE, 0x1234)))
                return True
            select.select([self.master], [], [], 0.05)
        return False
