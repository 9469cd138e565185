"""The golden vectors (the shared protocol-vectors.json, copied as the
project's reference): every frame decodes to exactly the given JSON and
re-encodes to the same bytes; every command encodes to exactly the given hex;
every invalid command is refused with a message naming what is wrong."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import msgspec
import pytest

from mcu_bridge.protocol import (
    COMMANDS,
    CommandDecoder,
    CommandError,
    FrameDecoder,
    McuData,
    McuMagCalibrationData,
    McuPid,
    McuSerialNumber,
    encode_command,
    encode_frame,
)

try:  # tests/ as a package or as a plain directory on sys.path
    from .streams import CONTRACT_COMMANDS, spec_pack, unambiguous
except ImportError:
    from streams import CONTRACT_COMMANDS, spec_pack, unambiguous

from conftest import SHARED_VECTORS  # noqa: E402  (shared/ beside the checkout)
from conftest import VECTORS as VECTORS_PATH  # noqa: E402  (the copy in tests/data)


def test_vendored_vectors_match_shared():
    """tests/data holds a copy so a clone tests on its own; where the shared
    documents are laid beside the checkout (as in CI), the copy must match."""
    if not SHARED_VECTORS.exists():
        pytest.skip("no upstream reference copy of the protocol vectors to compare with; the vendored copy in tests/data is what the other tests check")
    assert VECTORS_PATH.read_bytes() == SHARED_VECTORS.read_bytes()


def test_vendored_docs_match_shared():
    root = Path(__file__).resolve().parent.parent
    for name in ("PROTOCOL.md", "CONTRACT.md"):
        shared = SHARED_VECTORS.parent / name
        if not shared.exists():
            pytest.skip(f"no upstream reference copy of {name} to compare docs/{name} with")
        assert (root / "docs" / name).read_bytes() == shared.read_bytes(), name


def _nan(value):
    """The vectors spell NaN as the string 'nan' (JSON has no NaN)."""
    if value == "nan":
        return float("nan")
    if isinstance(value, list):
        return [_nan(v) for v in value]
    if isinstance(value, dict):
        return {k: _nan(v) for k, v in value.items()}
    return value


VECTORS = json.loads(VECTORS_PATH.read_text())
FRAME_VECTORS = VECTORS["frames"]
COMMAND_VECTORS = VECTORS["commands"]
INVALID_VECTORS = [dict(v, args=_nan(v["args"])) for v in VECTORS["invalid_commands"]]

FRAME_CLASS = {"D": McuData, "S": McuSerialNumber, "P": McuPid, "G": McuMagCalibrationData}

_RANGES = {"motor": (0, 3), "level": (0, 2)}


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def offending_field(vector) -> str:
    """Which field the invalid vector gets wrong, worked out from the contract
    table (not from the codec): unknown, missing, wrong type/length/range/NaN."""
    name, args = vector["name"], vector["args"]
    if name not in CONTRACT_COMMANDS:
        return name
    fields = CONTRACT_COMMANDS[name][1]
    names = [f for f, _, _ in fields]
    for key in args:
        if key not in names:
            return key
    for field in names:
        if field not in args:
            return field
    for field, kind, count in fields:
        value = args[field]
        if count and (not isinstance(value, list) or len(value) != count):
            return field
        for item in value if count else [value]:
            if kind in _RANGES:
                lo, hi = _RANGES[kind]
                if type(item) is not int or not lo <= item <= hi:
                    return field
            elif kind == "f":
                if type(item) not in (int, float) or not math.isfinite(item):
                    return field
            elif type(item) is not bool:
                return field
    raise AssertionError(f"vector {vector} looks valid against the contract table")


# --- frames ---------------------------------------------------------------------


@pytest.mark.parametrize("vector", FRAME_VECTORS, ids=lambda v: v["name"])
def test_frame_vector_decodes_to_the_json(vector):
    wire = bytes.fromhex(vector["hex"])
    decoder = FrameDecoder()
    out = decoder.feed(wire)
    assert len(out) == 1
    frame = out[0]
    assert type(frame) is FRAME_CLASS[vector["type"]]
    assert msgspec.to_builtins(frame) == vector["json"]
    # Through the JSON encoder too: exactly the contract's shape, `imu: null` included.
    assert json.loads(msgspec.json.encode(frame)) == vector["json"]
    # And the JSON decodes back to the same Struct.
    assert msgspec.json.decode(json.dumps(vector["json"]), type=FRAME_CLASS[vector["type"]]) == frame
    assert decoder.frames == {k: int(k == vector["type"]) for k in "DSPG"}
    assert decoder.bytes_discarded == 0 and decoder.resyncs == 0 and decoder.buffered == 0


@pytest.mark.parametrize("vector", FRAME_VECTORS, ids=lambda v: v["name"])
def test_frame_vector_reencodes_to_the_same_bytes(vector):
    wire = bytes.fromhex(vector["hex"])
    frame = FrameDecoder().feed(wire)[0]
    assert encode_frame(frame) == wire
    assert spec_pack(frame) == wire


@pytest.mark.parametrize("vector", FRAME_VECTORS, ids=lambda v: v["name"])
def test_frame_vector_byte_by_byte(vector):
    wire = bytes.fromhex(vector["hex"])
    decoder = FrameDecoder()
    out = []
    for i in range(len(wire)):
        out += decoder.feed(wire[i : i + 1])
        assert decoder.buffered < 188
    assert [msgspec.to_builtins(f) for f in out] == [vector["json"]]


@pytest.mark.parametrize("vector", [v for v in FRAME_VECTORS if v["type"] == "D"], ids=lambda v: v["name"])
def test_data_vector_revision_and_imu(vector):
    wire = bytes.fromhex(vector["hex"])
    decoder = FrameDecoder()
    assert decoder.revision is None
    (frame,) = decoder.feed(wire)
    if len(wire) == 116:
        assert decoder.revision == "2025-11"
        assert frame.imu is None and vector["json"]["imu"] is None
    else:
        assert len(wire) == 188
        assert decoder.revision == "2026-02"
        assert set(vector["json"]["imu"]) == {
            "accelerometer",
            "accelerometer_covariance",
            "gyroscope",
            "gyroscope_covariance",
            "magnetometer",
            "magnetometer_covariance",
        }


def test_serial_number_vector_is_24_upper_hex_of_the_words():
    (vector,) = [v for v in FRAME_VECTORS if v["type"] == "S"]
    j = vector["json"]
    # PROTOCOL.md: three u32 after 'S', little-endian.
    words = struct.unpack("<3I", bytes.fromhex(vector["hex"])[3:15])
    assert words == (j["serial_number1"], j["serial_number2"], j["serial_number3"])
    expected = "".join(f"{w:08X}" for w in words)
    assert len(expected) == 24
    frame = FrameDecoder().feed(bytes.fromhex(vector["hex"]))[0]
    assert frame.serial_number == expected == j["serial_number"]


def test_markers_inside_vector_really_has_markers_inside():
    (vector,) = [v for v in FRAME_VECTORS if v["name"] == "data_2025_11_markers_inside"]
    wire = bytes.fromhex(vector["hex"])
    inner = wire[3:-2]
    assert b"\xaa\x55" in inner or b"\xa5\x5a" in inner
    out = FrameDecoder().feed(b"\x00" * 7 + wire + wire)
    assert [msgspec.to_builtins(f) for f in out] == [vector["json"]] * 2


def test_all_frame_vectors_in_one_stream():
    stream = b""
    starts = {}
    for v in FRAME_VECTORS:
        starts[len(stream)] = len(v["hex"]) // 2
        stream += bytes.fromhex(v["hex"])
    assert unambiguous(stream, starts)  # so every reading but one is excluded
    expected = [v["json"] for v in FRAME_VECTORS]
    whole = FrameDecoder()
    assert [msgspec.to_builtins(f) for f in whole.feed(stream)] == expected
    assert whole.bytes_discarded == 0 and whole.buffered == 0
    assert whole.frames == {k: sum(v["type"] == k for v in FRAME_VECTORS) for k in "DSPG"}
    bytewise = FrameDecoder()
    out = []
    for i in range(len(stream)):
        out += bytewise.feed(stream[i : i + 1])
    assert [msgspec.to_builtins(f) for f in out] == expected


# --- commands ---------------------------------------------------------------------


def test_vectors_cover_every_contract_command():
    assert {v["name"] for v in COMMAND_VECTORS} == set(CONTRACT_COMMANDS) == set(COMMANDS)


@pytest.mark.parametrize("vector", COMMAND_VECTORS, ids=lambda v: v["name"] + str(v["args"])[:30])
def test_command_vector_encodes_to_the_hex(vector):
    wire = encode_command(vector["name"], vector["args"])
    assert wire.hex() == vector["hex"]
    # The typed constructor gives the same bytes.
    assert COMMANDS[vector["name"]](**vector["args"]).encode().hex() == vector["hex"]
    # And the header and code follow PROTOCOL.md.
    assert wire[:3] == b"\xaa\x55" + CONTRACT_COMMANDS[vector["name"]][0].encode()


@pytest.mark.parametrize("vector", COMMAND_VECTORS, ids=lambda v: v["name"] + str(v["args"])[:30])
def test_command_vector_round_trips_through_command_decoder(vector):
    wire = bytes.fromhex(vector["hex"])
    decoder = CommandDecoder()
    (cmd,) = decoder.feed(wire)
    assert type(cmd) is COMMANDS[vector["name"]]
    expected = {}
    for field, kind, count in CONTRACT_COMMANDS[vector["name"]][1]:
        value = vector["args"][field]
        expected[field] = [_f32(x) for x in value] if count else (_f32(value) if kind == "f" else value)
    assert msgspec.to_builtins(cmd) == expected
    assert decoder.bytes_discarded == 0


def test_all_command_vectors_in_one_stream_byte_by_byte():
    stream = b"".join(bytes.fromhex(v["hex"]) for v in COMMAND_VECTORS)
    decoder = CommandDecoder()
    out = []
    for i in range(len(stream)):
        out += decoder.feed(stream[i : i + 1])
    assert [c.name for c in out] == [v["name"] for v in COMMAND_VECTORS]
    assert b"".join(c.encode() for c in out) == stream


@pytest.mark.parametrize("vector", INVALID_VECTORS, ids=lambda v: v["name"] + ":" + v["why"])
def test_invalid_command_vector_is_refused(vector):
    field = offending_field(vector)
    with pytest.raises(ValueError) as info:
        encode_command(vector["name"], vector["args"])
    assert isinstance(info.value, CommandError)
    assert field in str(info.value)
    if vector["name"] in CONTRACT_COMMANDS:
        assert info.value.field == field
    else:
        assert info.value.field is None


@pytest.mark.parametrize(
    "vector", [v for v in INVALID_VECTORS if v["name"] in COMMANDS], ids=lambda v: v["name"] + ":" + v["why"]
)
def test_invalid_command_vector_refused_by_typed_constructor(vector):
    # Typed constructors do not validate on construction (msgspec Structs);
    # encode() must, before any byte exists. Skip vectors whose args cannot
    # even be passed as keywords (missing/unknown fields fail in the constructor).
    field = offending_field(vector)
    try:
        cmd = COMMANDS[vector["name"]](**vector["args"])
    except TypeError:
        names = [f for f, _, _ in CONTRACT_COMMANDS[vector["name"]][1]]
        assert field not in vector["args"] or field not in names
        return
    with pytest.raises(ValueError) as info:
        cmd.encode()
    assert field in str(info.value)
