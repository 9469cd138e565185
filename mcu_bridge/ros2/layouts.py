"""Precompiled CDR layouts: one message as one `struct.Struct`. Sans-IO.

A published message is mostly fixed: its frame ids, joint names, sequence
lengths and unmeasured fields never change, only a few numbers do. So each
message's whole CDR (the encapsulation header included) is one little-endian
struct format, built once: the numbers that change are its fields; every
run of fixed bytes between them is folded into one `Ns` field (packed from
bytes encoded once) or, when it is all zeros (padding, zero covariances),
into `Nx` pad bytes, which `struct` writes for nothing. Per frame a message
is then a single `Struct.pack` call.

Alignment follows CDR (XCDR1, what rmw_zenoh and rosbags write): a primitive
of n bytes starts at a multiple of n counted from the end of the 4-byte
encapsulation header; strings are a uint32 length (with the NUL) and the
UTF-8 bytes and a NUL; sequences a uint32 count and their elements. rosbags'
serializer is the reference: tests/test_ros2_messages.py checks every
message byte for byte against it.
"""

from __future__ import annotations

import struct

#: The CDR encapsulation header: CDR, little-endian, no options.
CDR_LE_HEADER = b"\x00\x01\x00\x00"


class CdrLayout:
    """Builds one message's layout, field by field in CDR order.

    `field` adds numbers given per frame; `const` and `string` add fixed
    values. `build` gives the Struct and the fixed runs, in order: a frame's
    `pack` call takes each run at its place among the numbers."""

    def __init__(self) -> None:
        self._fmt = ["<"]
        self._at = 0  # bytes so far, the encapsulation header included
        self._run = bytearray()  # fixed bytes not yet in the format
        self._runs: list[bytes] = []
        self._const(CDR_LE_HEADER)

    def field(self, code: str, count: int = 1) -> CdrLayout:
        """`count` numbers of one struct type code (`d`, `f`, `i`, `I`, `?`...), given per frame."""
        size = struct.calcsize("<" + code)
        self._align(size)
        self._flush()
        self._fmt.append(f"{count}{code}" if count > 1 else code)
        self._at += count * size
        return self

    def const(self, code: str, *values) -> CdrLayout:
        """Fixed numbers of one struct type code."""
        self._align(struct.calcsize("<" + code))
        self._const(struct.pack(f"<{len(values)}{code}", *values))
        return self

    def zeros(self, code: str, count: int) -> CdrLayout:
        return self.const(code, *([0] * count))

    def string(self, text: str) -> CdrLayout:
        """A fixed string: uint32 length with the NUL, UTF-8 bytes, NUL."""
        raw = text.encode()
        self.const("I", len(raw) + 1)
        self._const(raw + b"\0")
        return self

    def header(self, frame_id: str) -> CdrLayout:
        """std_msgs/msg/Header: the stamp (sec int32, nanosec uint32) given
        per frame, a fixed frame_id."""
        return self.field("i").field("I").string(frame_id)

    def build(self) -> tuple[struct.Struct, tuple[bytes, ...]]:
        self._flush()
        return struct.Struct("".join(self._fmt)), tuple(self._runs)

    def _align(self, size: int) -> None:
        pad = -(self._at - len(CDR_LE_HEADER)) % size
        self._const(bytes(pad))

    def _const(self, raw: bytes) -> None:
        self._run += raw
        self._at += len(raw)

    def _flush(self) -> None:
        run, self._run = bytes(self._run), bytearray()
        if not run:
            return
        if run.count(0) == len(run):
            self._fmt.append(f"{len(run)}x")
        else:
            self._fmt.append(f"{len(run)}s")
            self._runs.append(run)
