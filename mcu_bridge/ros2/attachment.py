"""The attachment rmw_zenoh puts on every sample (docs/design.md, "Publishers";
attachment_helpers.cpp): sequence number, source timestamp, publisher GID.

Layout (rmw_zenoh Jazzy >= 0.2.4 and Kilted on; zenoh-ext serialization):
i64 LE sequence number, i64 LE source timestamp (ns since the epoch), one
byte 16 (the GID's length), the 16-byte GID. 33 bytes. rmw_zenoh
subscriptions drop samples that carry none.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

GID_SIZE = 16
_LAYOUT = struct.Struct("<qqB16s")
SIZE = _LAYOUT.size  # 33


class AttachmentError(ValueError):
    pass


@dataclass(frozen=True)
class Attachment:
    sequence_number: int
    source_timestamp: int
    gid: bytes


#: `pack(sequence_number, source_timestamp_ns, GID_SIZE, gid)`: the
#: attachment with no check, for the per-frame path, whose GIDs are checked
#: once (`check_gid`) when its publishers are made.
pack_attachment = _LAYOUT.pack


def check_gid(gid: bytes) -> bytes:
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    return gid


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    return pack_attachment(sequence_number, source_timestamp_ns, GID_SIZE, check_gid(gid))


def decode_attachment(data: bytes) -> Attachment:
    if len(data) != SIZE:
        raise AttachmentError(f"{len(data)} bytes, an rmw_zenoh attachment has {SIZE}")
    seq, stamp, n, gid = _LAYOUT.unpack(data)
    if n != GID_SIZE:
        raise AttachmentError(f"GID length byte is {n}, expected {GID_SIZE}")
    return Attachment(seq, stamp, gid)
