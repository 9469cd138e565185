"""Hypothesis strategies and helpers for MCU frame streams (reusable by any test).

Everything here is written from PROTOCOL.md, not from the codec: `spec_pack`
is an independent packer of the wire layouts, and `well_formed_lengths_at` is
the spec's definition of a frame ("right type byte, right length, trailer in
place"), used as an oracle to keep stream properties sound.
"""

from __future__ import annotations

import functools
import math
import struct

from hypothesis import strategies as st

from mcu_bridge.protocol import (
    McuAxis,
    McuData,
    McuDof,
    McuImuData,
    McuMagCalibrationData,
    McuPid,
    McuPower,
    McuSerialNumber,
)

HEADER = b"\xaa\x55"
TRAILER = b"\xa5\x5a"

#: Frame lengths by type byte, from PROTOCOL.md (D has two revisions).
FRAME_LENGTHS: dict[int, tuple[int, ...]] = {
    ord("D"): (116, 188),
    ord("S"): (17,),
    ord("P"): (177,),
    ord("G"): (65,),
}

# --- the command table -----------------------------------------------------------

# The contract's command table (CONTRACT.md), written out independently of the
# code: name -> (wire code, [(field, kind, count)]); count 0 = scalar.
CONTRACT_COMMANDS = {
    "software_emergency_stop": ("E", [("enabled", "bool", 0)]),
    "inverse_kinematics": ("I", [("x", "f", 0), ("y", "f", 0), ("rotation", "f", 0)]),
    "motor": ("M", [("motor", "motor", 0), ("velocity", "f", 0)]),
    "set_pid_speed": ("L", [("pid_speed", "f", 3)]),
    "get_pid": ("P", []),
    "set_pid": ("Q", [("motor", "motor", 0), ("level", "level", 0), ("p", "f", 0), ("i", "f", 0), ("d", "f", 0)]),
    "save_pid": ("R", []),
    "set_motor_maximum_speed": ("V", [("speed", "f", 4)]),
    "get_serial_number": ("S", []),
    "reset_transform": ("T", []),
    "get_mag_calibration": ("X", []),
    "set_mag_calibration": (
        "W",
        [("hard_iron_max", "f", 3), ("hard_iron_min", "f", 3), ("soft_iron_matrix", "f", 9)],
    ),
}


# --- value strategies -------------------------------------------------------

def _bits_to_f32(bits: int) -> float:
    return struct.unpack("<f", struct.pack("<I", bits))[0]


#: Floats that survive a float32 round trip exactly (what the wire can carry):
#: hypothesis' own float32s (edge values, good shrinking) and floats from
#: uniformly random bit patterns (any byte, markers included, in payloads).
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False) | st.integers(0, 2**32 - 1).map(
    _bits_to_f32
).filter(math.isfinite)
u32 = st.integers(min_value=0, max_value=2**32 - 1)


def _finite_f32s(raw: bytes) -> list[float]:
    """The float32s whose bit patterns are `raw`; the 1 in 256 patterns that
    are NaN or infinite get their exponent's top bit cleared (finite again)."""
    n = len(raw) // 4
    words = [w & ~0x40000000 if w & 0x7F800000 == 0x7F800000 else w for w in struct.unpack(f"<{n}I", raw)]
    return list(struct.unpack(f"<{n}f", struct.pack(f"<{n}I", *words)))


@functools.cache
def _f32_list(n: int):
    """n float32s: three times in four from one block of random bytes (any
    byte, markers included, at about a tenth of the cost of n draws of
    `f32`), else n draws of `f32` (its edge values and shrinking)."""
    # Three distinct block strategies: one_of drops a repeated one (by identity).
    blocks = [st.binary(min_size=4 * n, max_size=4 * n).map(_finite_f32s) for _ in range(3)]
    return st.one_of(*blocks, st.lists(f32, min_size=n, max_size=n))


dofs = _f32_list(3).map(lambda v: McuDof(*v))
powers = _f32_list(2).map(lambda v: McuPower(*v))
axes = _f32_list(3).map(lambda v: McuAxis(*v))
imus = _f32_list(18).map(lambda v: McuImuData(*(McuAxis(*v[i : i + 3]) for i in range(0, 18, 3))))


# The strategies below are built once per argument (functools.cache) and
# drawn from many times: a strategy built afresh for each draw is validated
# afresh too, which took up to half the CPU of a stream property. The same
# strategies, so the same distribution of examples.


@functools.cache
def data_frames(revision: str | None = None):
    """McuData of one revision ("2025-11": imu None, "2026-02": imu set) or either."""
    if revision == "2025-11":
        imu = st.none()
    elif revision == "2026-02":
        imu = imus
    else:
        imu = st.none() | imus
    return st.builds(
        McuData,
        u32,
        dofs,
        dofs,
        _f32_list(4),
        _f32_list(4),
        _f32_list(4),
        st.lists(u32, min_size=4, max_size=4),
        powers,
        powers,
        st.booleans(),
        st.booleans(),
        st.booleans(),
        imu,
    )


def serial_string(a: int, b: int, c: int) -> str:
    """PROTOCOL.md: three words as 8 upper-case hex digits each."""
    return "".join(format(w, "08X") for w in (a, b, c))


serial_frames = st.tuples(u32, u32, u32).map(lambda w: McuSerialNumber(serial_string(*w), *w))
_rows = st.lists(_f32_list(4), min_size=3, max_size=3)
pid_frames = st.builds(McuPid, _f32_list(3), _rows, _rows, _rows, _f32_list(4))
mag_frames = st.builds(McuMagCalibrationData, _f32_list(3), _f32_list(3), _f32_list(9))


@functools.cache
def frames(revision: str | None = None):
    """Any frame; McuData limited to one revision if given (the firmware never mixes)."""
    return st.one_of(data_frames(revision), serial_frames, pid_frames, mag_frames)


# --- independent packer -------------------------------------------------------


def spec_pack(frame) -> bytes:
    """The wire bytes of a frame, straight from the PROTOCOL.md tables."""
    if isinstance(frame, McuData):
        body = struct.pack("<I", frame.response_time)
        body += struct.pack("<3f", frame.transform.x, frame.transform.y, frame.transform.rotation)
        fk = frame.forward_kinematic
        body += struct.pack("<3f", fk.x, fk.y, fk.rotation)
        body += struct.pack("<4f", *frame.motors_target_velocity)
        body += struct.pack("<4f", *frame.motors_desired_velocity)
        body += struct.pack("<4f", *frame.motors_actual_velocity)
        body += struct.pack("<4I", *frame.motors_ccr)
        body += struct.pack("<2f", frame.battery1.voltage, frame.battery1.current)
        body += struct.pack("<2f", frame.battery2.voltage, frame.battery2.current)
        body += bytes(
            [
                int(frame.software_emergency_stop_enabled),
                int(frame.hardware_emergency_stop_enabled),
                int(frame.battery_low_emergency_stop_enabled),
            ]
        )
        assert len(body) == 111
        if frame.imu is not None:
            i = frame.imu
            for a in (
                i.accelerometer,
                i.accelerometer_covariance,
                i.gyroscope,
                i.gyroscope_covariance,
                i.magnetometer,
                i.magnetometer_covariance,
            ):
                body += struct.pack("<3f", a.x, a.y, a.z)
        kind = b"D"
    elif isinstance(frame, McuSerialNumber):
        body = struct.pack("<3I", frame.serial_number1, frame.serial_number2, frame.serial_number3)
        kind = b"S"
    elif isinstance(frame, McuPid):
        body = struct.pack("<3f", *frame.pid_speed)
        for gains in (frame.p, frame.i, frame.d):  # [level][motor], level-major
            for row in gains:
                body += struct.pack("<4f", *row)
        body += struct.pack("<4f", *frame.motors_maximum_speed)
        kind = b"P"
    elif isinstance(frame, McuMagCalibrationData):
        body = struct.pack("<15f", *frame.hard_iron_max, *frame.hard_iron_min, *frame.soft_iron_matrix)
        kind = b"G"
    else:
        raise TypeError(frame)
    return HEADER + kind + body + TRAILER


def frame_length(frame) -> int:
    if isinstance(frame, McuData):
        return 116 if frame.imu is None else 188
    return {McuSerialNumber: 17, McuPid: 177, McuMagCalibrationData: 65}[type(frame)]


# --- the spec's definition of a frame, as an oracle ----------------------------


def well_formed_lengths_at(stream: bytes, h: int) -> list[int]:
    """Lengths L for which stream[h:h+L] is a well-formed frame per the spec."""
    if stream[h : h + 2] != HEADER or h + 2 >= len(stream):
        return []
    return [
        length
        for length in FRAME_LENGTHS.get(stream[h + 2], ())
        if h + length <= len(stream) and stream[h + length - 2 : h + length] == TRAILER
    ]


def unambiguous(stream: bytes, starts: dict[int, int]) -> bool:
    """True if the only well-formed frames anywhere in `stream` are the real ones.

    `starts` maps the offset of each real frame to its length. The contract
    promises every complete, well-formed frame is decoded even with garbage
    around it; but garbage can, by bad luck, *be* a frame together with what
    follows it (e.g. a stray `AA 55 'D'` whose offset 114 lands on a real
    frame's trailer), and a frame payload can contain another complete frame.
    Those streams are ambiguous by the spec's own definition, no decoder can
    know which reading the sender meant, so properties about "all real frames
    come out" only hold for streams where (a) no position other than a real
    frame's start begins a well-formed frame, and (b) at a real frame's start
    only its own length is well-formed (the 116/188 tie). Checking the whole
    stream is enough for every chunking too: a decoder that sees only a
    prefix can only find well-formed frames that are well-formed in the whole
    stream, since a frame is judged by bytes it already has.
    """
    for h in range(len(stream) - 2):
        lengths = well_formed_lengths_at(stream, h)
        if h in starts:
            if lengths != [starts[h]]:
                return False
        elif lengths:
            return False
    return True


# --- garbage and streams ---------------------------------------------------------

#: Bytes that look like the start of something: stray headers, trailers, types.
_LOOKALIKES = [
    b"\xaa",
    b"\xaa\x55",
    b"\xaa\x55D",
    b"\xaa\x55S",
    b"\xaa\x55P",
    b"\xaa\x55G",
    b"\xaa\x55Z",
    b"\xa5\x5a",
    b"\xaa\xaa\x55",
]

#: Garbage: random bytes, often with a stray header/trailer in them, sometimes
#: right at the end (i.e. directly before the next real frame).
garbage = st.tuples(
    st.binary(max_size=24),
    st.sampled_from([b""] + _LOOKALIKES),
    st.binary(max_size=8),
).map(b"".join)


@functools.cache
@st.composite
def streams(draw, revision: str | None = None, min_frames: int = 1, max_frames: int = 8,
            with_garbage: bool = True, truncated: bool = False):
    """(stream, frames, starts): real frames with optional garbage (and
    truncated frames, which are garbage too) before, between and after them.
    `starts` maps each real frame's offset to its length, for `unambiguous`."""
    if revision is None:
        revision = draw(st.sampled_from(["2025-11", "2026-02"]))
    real = draw(st.lists(frames(revision), min_size=min_frames, max_size=max_frames))
    out = bytearray()
    starts: dict[int, int] = {}

    def junk():
        if with_garbage:
            out.extend(draw(garbage))
        if truncated and draw(st.booleans()):
            # A frame cut short: header, type and part of the body, never whole.
            cut = draw(frames(revision))
            wire = spec_pack(cut)
            out.extend(wire[: draw(st.integers(1, len(wire) - 1))])

    for frame in real:
        junk()
        starts[len(out)] = frame_length(frame)
        out.extend(spec_pack(frame))
    junk()
    return bytes(out), real, starts


@st.composite
def chunkings(draw, data: bytes):
    """`data` split at points chosen by hypothesis (empty chunks allowed)."""
    cuts = sorted(draw(st.lists(st.integers(0, len(data)), max_size=20)))
    bounds = [0, *cuts, len(data)]
    return [data[a:b] for a, b in zip(bounds, bounds[1:])]
