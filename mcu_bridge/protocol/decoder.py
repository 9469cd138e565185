"""FrameDecoder: the MCU's byte stream in, frame Structs out. Sans-IO."""

from __future__ import annotations

from .frames import unpack_data, unpack_mag, unpack_pid, unpack_serial
from .wire import (
    DATA_BODY,
    DATA_LEN_2025_11,
    DATA_LEN_2026_02,
    HEADER,
    HEADER0,
    HEADER1,
    MAG_LEN,
    PID_LEN,
    REVISION_BY_DATA_LEN,
    SERIAL_LEN,
    TRAILER0,
    TRAILER1,
    TYPE_DATA,
    TYPE_MAG,
    TYPE_PID,
    TYPE_SERIAL,
)

_NEED = -1  # not enough bytes yet to decide
_BAD = 0  # not a frame at this position

_D116 = DATA_LEN_2025_11
_D188 = DATA_LEN_2026_02
_FIXED = {
    TYPE_SERIAL: (SERIAL_LEN, unpack_serial),
    TYPE_PID: (PID_LEN, unpack_pid),
    TYPE_MAG: (MAG_LEN, unpack_mag),
}


# software_emergency_stop_enabled..battery_low: the last 3 bytes of the shared body.
_BOOLS = 3 + DATA_BODY.size - 3
_BOOLS_END = _BOOLS + 3


def _bools_ok(buf, p: int) -> bool:
    return buf[p + _BOOLS] < 2 and buf[p + _BOOLS + 1] < 2 and buf[p + _BOOLS + 2] < 2


class FrameDecoder:
    """Turns the MCU's byte stream into frame Structs.

    `feed()` takes any chunk of bytes and returns the frames it completed.
    A frame is accepted only with a known type byte, its full length and the
    trailer at the offset that length gives; anything else is dropped one
    byte at a time until the next `AA 55`, so markers inside float payloads
    cannot derail it. At most one partial frame is kept between calls.

    The two McuData layouts (116 and 188 bytes) are told apart by where the
    trailer is. When a 188-byte frame happens to hold `A5 5A` at offset 114,
    the layout last seen breaks the tie.
    """

    __slots__ = ("_buf", "_in_sync", "_data_len", "frames", "bytes_discarded", "resyncs")

    def __init__(self) -> None:
        self._buf = bytearray()
        self._in_sync = True
        self._data_len = 0  # length of the last McuData frame, 0 = none yet
        #: Frames decoded, by type letter.
        self.frames: dict[str, int] = {"D": 0, "S": 0, "P": 0, "G": 0}
        #: Bytes that were not part of any frame.
        self.bytes_discarded = 0
        #: Times the decoder lost sync (each run of discarded bytes counts once).
        self.resyncs = 0

    @property
    def revision(self) -> str | None:
        """Firmware revision of the last McuData frame ("2025-11", "2026-02") or None."""
        return REVISION_BY_DATA_LEN.get(self._data_len)

    @property
    def buffered(self) -> int:
        """Bytes held back as the start of a frame not yet complete."""
        return len(self._buf)

    def reset(self) -> None:
        """Forget any partial frame and the firmware revision seen (after the
        serial port was reopened, another MCU may be behind it). The counters
        are kept: they describe the whole stream."""
        self._buf.clear()
        self._in_sync = True
        self._data_len = 0

    def _discard(self, count: int) -> None:
        if count:
            self.bytes_discarded += count
            if self._in_sync:
                self.resyncs += 1
                self._in_sync = False

    def _try(self, buf: bytearray, p: int, n: int):
        """Frame at p (header already checked): (length, frame), or (_NEED|_BAD, None)."""
        if n - p < 3:
            return _NEED, None
        kind = buf[p + 2]
        if kind == TYPE_DATA:
            avail = n - p
            if avail >= _BOOLS_END and not _bools_ok(buf, p):
                # Both layouts carry the three emergency-stop bools at 111..113,
                # and the firmware sends them as 0 or 1: anything else is not a
                # McuData, however well its trailer lines up.
                return _BAD, None
            ok116 = avail >= _D116 and buf[p + _D116 - 2] == TRAILER0 and buf[p + _D116 - 1] == TRAILER1
            ok188 = avail >= _D188 and buf[p + _D188 - 2] == TRAILER0 and buf[p + _D188 - 1] == TRAILER1
            if self._data_len == _D188:
                if ok188:
                    return _D188, unpack_data(buf, p + 3, True)
                if avail < _D188:
                    return _NEED, None
                if ok116:
                    return _D116, unpack_data(buf, p + 3, False)
                return _BAD, None
            if ok116:
                return _D116, unpack_data(buf, p + 3, False)
            if ok188:
                return _D188, unpack_data(buf, p + 3, True)
            return (_NEED if avail < _D188 else _BAD), None
        spec = _FIXED.get(kind)
        if spec is None:
            return _BAD, None
        length, unpack = spec
        if n - p < length:
            return _NEED, None
        if buf[p + length - 2] != TRAILER0 or buf[p + length - 1] != TRAILER1:
            return _BAD, None
        if self._ends_with_data_frame(buf, p, length):
            return _BAD, None
        return length, unpack(buf, p + 3)

    @staticmethod
    def _ends_with_data_frame(buf: bytearray, p: int, length: int) -> bool:
        """True when a McuData starts inside the reply candidate [p, p+length)
        and ends on the same trailer: the candidate is then a cut-off reply
        (or noise) glued to a real telemetry frame, which must win. Checked
        for replies only: they are rare, so the cost and the (2^-24 per
        reply) chance of a false match do not matter; telemetry frames are
        guarded by their bool bytes instead."""
        for dlen in (_D116, _D188):
            q = p + length - dlen
            if q > p and buf[q] == HEADER0 and buf[q + 1] == HEADER1 and buf[q + 2] == TYPE_DATA and _bools_ok(buf, q):
                return True
        return False

    def _complete_frame_after(self, buf: bytearray, p: int, n: int) -> int:
        """Start of a complete, well-formed frame after p, or -1.

        Used while the candidate at p waits for bytes: if a later frame is
        already whole, the candidate was garbage that looked like a header,
        and holding the real frame back would lose it at the end of a stream.
        """
        q = buf.find(HEADER, p + 1)
        while q >= 0:
            if n - q < 3:
                return -1
            length, _ = self._try(buf, q, n)
            if length > 0 or (length == _NEED and self._held_d116(buf, q, n)):
                return q
            q = buf.find(HEADER, q + 1)
        return -1

    @staticmethod
    def _held_d116(buf: bytearray, p: int, n: int) -> bool:
        """A whole 116-byte McuData at p (which _try holds back while the last
        McuData was 188 bytes, as it could still grow into one)."""
        return (
            n - p >= _D116
            and buf[p + 2] == TYPE_DATA
            and buf[p + _D116 - 2] == TRAILER0
            and buf[p + _D116 - 1] == TRAILER1
            and _bools_ok(buf, p)
        )

    def feed(self, data) -> list:
        """Add bytes; return the frames they completed, in stream order. Never raises
        for any bytes-like input."""
        buf = self._buf
        if not buf:
            # The usual read: exactly one whole McuData frame and nothing held
            # back. The same checks as _try() makes, in the same order, minus
            # the loop and the copy into the buffer: at 100 Hz each frame is
            # decoded cold, and the general path costs several times this.
            n = len(data)
            if (
                n == _D116 or (n == _D188 and self._data_len == _D188)
            ) and data[0] == HEADER0 and data[1] == HEADER1 and data[2] == TYPE_DATA and _bools_ok(data, 0) and (
                data[n - 2] == TRAILER0 and data[n - 1] == TRAILER1
            ) and (n == _D188 or self._data_len != _D188):
                frame = unpack_data(data, 3, n == _D188)
                self.frames["D"] += 1
                self._data_len = n
                self._in_sync = True
                return [frame]
        buf += data
        n = len(buf)
        out = []
        p = 0
        try_frame = self._try
        counts = self.frames
        while True:
            if not (p + 1 < n and buf[p] == HEADER0 and buf[p + 1] == HEADER1):
                q = buf.find(HEADER, p)
                if q < 0:
                    # Keep a trailing AA: it may be the first half of a header.
                    keep = 1 if n > p and buf[n - 1] == HEADER0 else 0
                    self._discard(n - keep - p)
                    p = n - keep
                    break
                self._discard(q - p)
                p = q
            length, frame = try_frame(buf, p, n)
            if length == _NEED:
                q = self._complete_frame_after(buf, p, n)
                if q < 0:
                    break
                if q >= p + _D116 and self._held_d116(buf, p, n):
                    # A whole 116-byte McuData held back only because the last
                    # one was 188 bytes: a complete frame at or after its end
                    # shows it is no 188-byte frame, so it must not be dropped.
                    length, frame = _D116, unpack_data(buf, p + 3, False)
                else:
                    self._discard(q - p)
                    p = q
                    continue
            if length > 0:
                out.append(frame)
                counts[chr(buf[p + 2])] += 1
                if length == _D116 or length == _D188:
                    if buf[p + 2] == TYPE_DATA:
                        self._data_len = length
                self._in_sync = True
                p += length
            else:  # _BAD
                self._discard(1)
                p += 1
        if p:
            del buf[:p]
        return out
