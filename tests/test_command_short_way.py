"""The short ways of the command path decide exactly as the long ways.

`parse_request` decodes a payload straight into the command's Struct and
`Command.encode` skips the validator for a command that is already valid as
it is (`valid_as_is`); both fall back to the validator for anything else.
These tests hold that a request is accepted or refused, with the same
message and the same values, whichever way it went, and that the usual
request does go the short way.
"""

from __future__ import annotations

import json
import math
import struct

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mcu_bridge.common import requests
from mcu_bridge.common.requests import RequestError, parse_request, request_arguments
from mcu_bridge.protocol import (
    COMMANDS,
    CommandError,
    InverseKinematics,
    Motor,
    SetMagCalibration,
    SetPid,
    SetPidSpeed,
    parse_command,
    valid_as_is,
    validate_command,
)

SETTINGS = settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FLOAT32_MAX = struct.unpack("<f", b"\xff\xff\x7f\x7f")[0]
#: An integer above FLOAT32_MAX whose nearest double is FLOAT32_MAX itself.
INT_JUST_ABOVE = int(FLOAT32_MAX) + 2**73  # (a double there is 2**75 apart)


def long_way(name: str, payload: bytes | None, params) -> object:
    """The validator's way: JSON -> dict -> parse_command (what parse_request did before it had a short way)."""
    try:
        return parse_command(name, request_arguments(payload, params))
    except CommandError as e:
        raise RequestError("invalid_request", str(e)) from None


def outcome(fn, *args):
    try:
        cmd = fn(*args)
    except RequestError as e:
        return ("refused", e.code, e.message)
    # The values and their exact types (1 and 1.0 are equal, but not the same value on the wire's way).
    return ("accepted", type(cmd), [(type(v), v) for v in msgspec.structs.astuple(cmd)])


numbers = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.floats(width=32, allow_nan=False, allow_infinity=False),
    st.integers(min_value=-(2**130), max_value=2**130),
    st.sampled_from([FLOAT32_MAX, -FLOAT32_MAX, math.nextafter(FLOAT32_MAX, math.inf), INT_JUST_ABOVE,
                     -INT_JUST_ABOVE, int(FLOAT32_MAX), 0, -0.0, 3, 4, -1, 2, 1e39, 1e308]),
)
scalars = st.one_of(numbers, st.booleans(), st.none(), st.text(max_size=5))
values = st.one_of(scalars, st.lists(numbers, max_size=10), st.lists(scalars, max_size=4), st.dictionaries(st.text(max_size=3), scalars, max_size=2))


#: The right kind of value for each annotation of the commands' fields.
RIGHT_KIND = {
    "Float32": numbers,
    "Float3": st.lists(numbers, min_size=3, max_size=3),
    "Float4": st.lists(numbers, min_size=4, max_size=4),
    "Float9": st.lists(numbers, min_size=9, max_size=9),
    "MotorIndex": st.integers(-1, 4),
    "PidLevel": st.integers(-1, 3),
    "bool": st.booleans(),
}


@st.composite
def requests_for(draw):
    """A command name and an argument object near what the command wants:
    its own fields, each with a value of its kind or of any other, and a
    field missing or one too many now and then."""
    name = draw(st.sampled_from(sorted(COMMANDS)))
    cls = COMMANDS[name]
    args = {f: draw(RIGHT_KIND[cls.__annotations__[f]] if draw(st.integers(0, 3)) else values) for f in cls.__struct_fields__}
    if args and draw(st.integers(0, 9)) == 0:
        del args[draw(st.sampled_from(sorted(args)))]
    if draw(st.integers(0, 9)) == 0:
        args[draw(st.text(max_size=4))] = draw(scalars)
    return name, args


@SETTINGS
@given(requests_for())
def test_a_payload_is_decided_alike_whichever_way_it_goes(req):
    name, args = req
    payload = json.dumps(args).encode()
    assert outcome(parse_request, name, payload, None) == outcome(long_way, name, payload, None)


@SETTINGS
@given(st.sampled_from(sorted(COMMANDS)), st.binary(max_size=80) | st.sampled_from(
    [b'{"x":1,"x":2,"y":0,"rotation":0}', b' {"x":1.5,"y":-0.0,"rotation":1e-45} ', b'{"x":1,"y":2}',
     b'\xef\xbb\xbf{"x":1,"y":0,"rotation":0}', b'{"motor":1.0,"velocity":1}', b'{"motor":true,"velocity":1}',
     b'{"enabled":1}', b'{"enabled":true}', b'{"x":NaN,"y":0,"rotation":0}', b'{"x":1e999,"y":0,"rotation":0}']))
def test_any_bytes_are_decided_alike_whichever_way_they_go(name, payload):
    assert outcome(parse_request, name, payload, None) == outcome(long_way, name, payload, None)


def test_an_integer_that_rounds_down_to_the_float32_bound_is_refused_both_ways():
    payload = b'{"x": %d, "y": 0, "rotation": 0}' % INT_JUST_ABOVE
    assert float(INT_JUST_ABOVE) == FLOAT32_MAX  # the double it decodes to is the bound itself
    got = outcome(parse_request, "inverse_kinematics", payload, None)
    assert got[0] == "refused" and "float32" in got[2]
    assert got == outcome(long_way, "inverse_kinematics", payload, None)


def test_the_usual_request_goes_the_short_way_and_a_mistake_the_long_way(monkeypatch):
    """Not a test of speed: with the long way made to fail, the usual
    requests still parse, so they never took it; a mistake does take it."""

    def no_long_way(*a):
        raise AssertionError("the long way was taken")

    monkeypatch.setattr(requests, "request_arguments", no_long_way)
    assert parse_request("inverse_kinematics", b'{"x":0.5,"y":0,"rotation":-1.25}', None) == InverseKinematics(0.5, 0.0, -1.25)
    assert parse_request("motor", b'{"motor":3,"velocity":2.0}', None) == Motor(3, 2.0)
    assert parse_request("set_pid", b'{"motor":0,"level":2,"p":1,"i":0.5,"d":0}', None) == SetPid(0, 2, 1.0, 0.5, 0.0)
    with pytest.raises(AssertionError, match="long way"):
        parse_request("motor", b'{"motor":4,"velocity":2.0}', None)  # refused: worded by the validator


typed = st.one_of(
    st.builds(InverseKinematics, numbers, numbers, numbers),
    st.builds(Motor, st.integers(-2, 6), numbers),
    st.builds(SetPid, st.integers(-1, 4), st.integers(-1, 3), numbers, numbers, numbers),
    st.builds(SetPidSpeed, st.lists(numbers, min_size=2, max_size=4) | st.tuples(numbers, numbers, numbers)),
    st.builds(SetMagCalibration, st.lists(numbers, min_size=3, max_size=3), st.lists(numbers, min_size=3, max_size=3),
              st.lists(numbers, min_size=8, max_size=10)),
    st.sampled_from([COMMANDS[n]() for n in COMMANDS if not COMMANDS[n].__struct_fields__]),
)


@SETTINGS
@given(typed)
def test_valid_as_is_only_for_what_the_validator_returns_unchanged(cmd):
    try:
        normalized = validate_command(cmd)
    except CommandError:
        assert not valid_as_is(cmd)
        return
    if valid_as_is(cmd):
        assert [(type(v), v) for v in msgspec.structs.astuple(normalized)] == [
            (type(v), v) for v in msgspec.structs.astuple(cmd)
        ]


@SETTINGS
@given(typed)
def test_encode_is_the_validator_then_the_layout(cmd):
    """The bytes (or the refusal) of `encode` are those of the validated
    command packed field by field, whichever way encode went."""
    try:
        normalized = validate_command(cmd)
    except CommandError as e:
        with pytest.raises(CommandError) as got:
            cmd.encode()
        assert str(got.value) == str(e)
        return
    flat = []
    for v in msgspec.structs.astuple(normalized):
        flat.extend(v if isinstance(v, list) else [v])
    assert cmd.encode() == b"\xaa\x55" + type(cmd).code + type(cmd).layout.pack(*flat)
