"""Section 1 of RESULTS.md: the codec's throughput against a bare
`struct.unpack_from` loop (benchmarks/codec.py).
"""

from __future__ import annotations

from .formatting import MISSING, fmt, md_table, measured


def block_codec(res: dict) -> str:
    c = measured(res, "codec")
    if not c:
        return MISSING
    floor = c["struct_unpack_fps"]
    rows = [
        ["FrameDecoder.feed, 116-byte frames in 4 KiB chunks", c["decode_fps"], fmt(floor / c["decode_fps"])],
        ["decode + msgspec JSON encode", c["decode_json_fps"], fmt(floor / c["decode_json_fps"])],
        ["`struct.unpack_from` loop over the same bytes (floor)", floor, "1.00"],
    ]
    if "relay_json_fps" in c:
        rows += [
            ["the relay baseline's dicts → msgspec JSON (what the relay does)", c["relay_json_fps"], fmt(floor / c["relay_json_fps"])],
            ["the same dicts → the standard library's `json.dumps`", c["relay_json_stdlib_fps"],
             fmt(floor / c["relay_json_stdlib_fps"])],
        ]
    return md_table(["what", "frames/s", "x the floor's cost"], rows)
