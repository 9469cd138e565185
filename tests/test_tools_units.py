"""The pure parts of the client tools: argument parsing, the repeat
schedule, endpoint checks and Zenoh error wording, the live view's screens,
fleet rows, teleop keys, and the replay clock."""

from __future__ import annotations

import argparse
import json

import msgspec
import pytest

from mcu_bridge.cli.call import (
    ArgumentError,
    Schedule,
    command_reference,
    parse_arguments,
)
from mcu_bridge.cli.recording import (
    LivelinessEvent,
    Pacer,
    retarget,
    schema_for,
    split_key,
)
from mcu_bridge.cli.teleop import HOLD, KeyDecoder, Teleop
from mcu_bridge.cli.teleop import render as teleop_render
from mcu_bridge.cli.watch import KEYS, fit, live_screen, render_status, silent_reason
from mcu_bridge.client.discovery import fleet_row, format_rows, prefix_of
from mcu_bridge.client.settings import client_settings
from mcu_bridge.common.config import ConfigError
from mcu_bridge.common.zenoh_errors import EndpointError, check_endpoint, plain_error
from mcu_bridge.daemon.ports import (
    describe_open_error,
    no_mcu_message,
    not_a_serial_device,
)
from mcu_bridge.protocol import COMMANDS, McuData, McuDof, McuPower


def _data(**kw) -> McuData:
    values = dict(
        response_time=10,
        transform=McuDof(1.25, -0.5, 0.75),
        forward_kinematic=McuDof(0.2, 0.0, 0.1),
        motors_target_velocity=[1.0, 2.0, 3.0, 4.0],
        motors_desired_velocity=[1.0, 2.0, 3.0, 4.0],
        motors_actual_velocity=[0.9, 1.9, 2.9, 3.9],
        motors_ccr=[100, 200, 300, 400],
        battery1=McuPower(12.5, 1.5),
        battery2=McuPower(11.5, 3.0),
        software_emergency_stop_enabled=False,
        hardware_emergency_stop_enabled=True,
        battery_low_emergency_stop_enabled=False,
    )
    values.update(kw)
    return McuData(**values)


# --- call arguments ---------------------------------------------------------------


def test_arguments_as_one_json_object_or_pairs():
    assert parse_arguments(['{"x": 0.2, "y": 0, "rotation": -1}']) == {"x": 0.2, "y": 0, "rotation": -1}
    assert parse_arguments(["x=0.2", "y=0", "rotation=-1"]) == {"x": 0.2, "y": 0, "rotation": -1}
    assert parse_arguments([]) == {}


@pytest.mark.parametrize(
    "items, words",
    [
        (["motor=1", "motor=2"], "given twice"),
        (['{"motor": 1, "motor": 2}'], "given twice"),
        (["x=1e400"], "infinity"),
        (['{"x": 1e400}'], "infinity"),
        (['{"x": NaN}'], "NaN"),
        (["x=[1, 1e999]"], "infinity"),
        (['{"x": 1'], "not a JSON object"),
        (['{"x": 1}', "y=2"], "either one JSON object"),
        (["novalue"], "FIELD=VALUE"),
    ],
)
def test_bad_arguments_say_what_is_wrong(items, words):
    with pytest.raises(ArgumentError, match=words):
        parse_arguments(items)


def test_command_reference_lists_every_command_and_field():
    text = command_reference()
    for name, cls in COMMANDS.items():
        assert f"  {name}" in text
        for field in cls.__struct_fields__:
            assert f"{field}=" in text
    assert "motor=0..3" in text and "enabled=true|false" in text


def test_schedule_counts_and_durations():
    s = Schedule(10.0, count=3)
    s.begin(100.0)
    sends = []
    now = 100.0
    while (wait := s.due(now)) is not None:
        now += wait
        sends.append(round(now - 100.0, 6))
        s.mark_sent(now)
    assert sends == [0.0, 0.1, 0.2]
    s = Schedule(4.0, duration=1.0)
    s.begin(0.0)
    n, now = 0, 0.0
    while (wait := s.due(now)) is not None:
        now += wait
        s.mark_sent(now)
        n += 1
    assert n == 4  # at 0, 0.25, 0.5, 0.75: the 1.0 s mark is the end


def test_schedule_skips_missed_sends_instead_of_bursting():
    s = Schedule(10.0)
    s.begin(0.0)
    s.mark_sent(0.0)
    s.mark_sent(0.55)  # the second send was 0.45 s late
    assert s.due(0.55) == pytest.approx(0.05)


# --- config sources and errors --------------------------------------------------


def _ns(**kw):
    base = dict(config=None, prefix=None, connect=None, mode=None, zenoh_config=None, timeout=5.0)
    base.update(kw)
    return argparse.Namespace(**base)


def test_client_settings_follow_the_bridge_sources(tmp_path):
    toml = tmp_path / "robot.toml"
    toml.write_text('prefix = "robot7"\n[zenoh]\nlisten = ["tcp/0.0.0.0:7555"]\n')
    s = client_settings(_ns(config=str(toml)), env={})
    assert (s.prefix, s.connect) == ("robot7", ["tcp/127.0.0.1:7555"])
    s = client_settings(_ns(), env={"MCU_BRIDGE_CONFIG": str(toml), "MCU_BRIDGE_PREFIX": "robot8"})
    assert (s.prefix, s.connect) == ("robot8", ["tcp/127.0.0.1:7555"])
    s = client_settings(_ns(prefix="robot9"), env={"MCU_BRIDGE_CONNECT": "tcp/10.0.0.5:7447", "MCU_BRIDGE_PREFIX": "x"})
    assert (s.prefix, s.connect) == ("robot9", ["tcp/10.0.0.5:7447"])
    toml.write_text('prefix = "r"\n[zenoh]\nmode = "client"\nconnect = ["tcp/router.local:7447"]\n')
    assert client_settings(_ns(config=str(toml)), env={}).connect == ["tcp/router.local:7447"]
    assert client_settings(_ns(), env={}).connect is None  # the default endpoint
    assert client_settings(_ns(prefix="*"), env={}).prefix == "*"
    with pytest.raises(ConfigError, match="port must be a number"):
        client_settings(_ns(connect=["tcp/127.0.0.1:notaport"]), env={})


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:7447", "tls/robot.local:7448", "udp/[::1]:7447", "unixsock-stream//tmp/z.sock"])
def test_good_endpoints(ep):
    assert check_endpoint(ep) == ep


@pytest.mark.parametrize("ep", ["tcp/127.0.0.1:notaport", "tcp/127.0.0.1", "127.0.0.1:7447", "tcp/:7447", "tcp/h:0", "foo/h:1"])
def test_bad_endpoints_name_the_value(ep):
    with pytest.raises(EndpointError) as e:
        check_endpoint(ep)
    assert repr(ep) in str(e.value) or "protocol" in str(e.value)


RUST = "/root/.cargo/git/checkouts/zenoh-9c599d5ef3e0480e/cc83980"


@pytest.mark.parametrize(
    "text, code, words",
    [
        (f"Unable to connect to any of [Single(tcp/127.0.0.1:1)]!  at {RUST}/zenoh/src/net/runtime/orchestrator.rs:447.", 1, "no bridge reachable at tcp/127.0.0.1:1"),
        (
            f"Can not create a new TCP listener bound to tcp/127.0.0.1:7447: [127.0.0.1:7447: Address already in use (os error 98) at {RUST}/io/zenoh-link-commons/src/tcp.rs:61.] at {RUST}/io/x.rs:338.",
            1,
            "port 7447 already in use (tcp/127.0.0.1:7447): is another bridge running? (for a second bridge: --listen another port and --prefix another name)",
        ),
        (
            f'invalid zenoh option: Json5Err(Message {{ msg: "Endpoints must be of the form <protocol>/<address>[?<metadata>][#<config>]: foo at {RUST}/commons/endpoint.rs:615.", location: None }}) at {RUST}/config.rs:86.',
            2,
            "endpoint must look like tcp/HOST:PORT, got 'foo'",
        ),
    ],
)
def test_zenoh_errors_in_plain_words(text, code, words):
    got_code, line = plain_error(RuntimeError(text))
    assert got_code == code and words in line
    assert ".rs" not in line and "\n" not in line


# --- ports ------------------------------------------------------------------------


def test_port_checks(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    assert "regular file" in not_a_serial_device(str(f))
    assert "directory" in not_a_serial_device(str(tmp_path))
    assert "not a tty" in not_a_serial_device("/dev/null")
    assert not_a_serial_device(str(tmp_path / "missing")) is None  # waited for, like an unplug
    assert "--simulate" in no_mcu_message() and "--port PATH" in no_mcu_message()
    assert "dialout" in describe_open_error("/dev/ttyACM0", PermissionError(13, "Permission denied"))
    # pyserial's own exception, as the link gets it: the errno's text once.
    import serial

    with pytest.raises(serial.SerialException) as missing:
        serial.Serial(str(tmp_path / "ttyACM-absent"))
    absent = str(tmp_path / "ttyACM-absent")
    assert describe_open_error(absent, missing.value) == f"{absent}: No such file or directory"


# --- live view ----------------------------------------------------------------------


def test_fit_cuts_lines_and_rows():
    screen = "\n".join("x" * 100 for _ in range(30))
    out = fit(screen, 40, 10).split("\n")
    assert len(out) == 10 and all(len(line) <= 40 for line in out)


def test_live_screen_states():
    assert "bridge gone" in live_screen("p", "data", _data(), {"state": "connected"}, 100, gone="no status for 2.0 s")
    waiting = live_screen("p", "data", None, {"state": "disconnected", "port": "/dev/x", "last_error": "No such file"}, 0)
    assert "waiting for data" in waiting and "last error: No such file" in waiting
    assert "no data for 3.0 s" in live_screen("p", "data", _data(), {"state": "connected"}, 0, data_age=3.0)
    assert "pose" in live_screen("p", "data", _data(), None, 100, data_age=0.01)
    status = live_screen("p", "status", None, {"state": "connected", "frames": {"D": 5}}, 0)
    assert status.splitlines()[-2:] == ["state   connected", 'frames  {"D": 5}']
    assert "pose" not in status
    assert render_status({"a": 1, "bb": None}).splitlines() == ["a   1", "bb  null"]


def test_watch_keys_cover_the_bridge_keys():
    assert {"data", "status", "alive", "connected", "pid", "serial_number", "mag_calibration"} <= set(KEYS)


# --- fleet --------------------------------------------------------------------------


def test_fleet_rows():
    data = msgspec.to_builtins(_data())
    row = fleet_row("r1", {"state": "connected", "firmware_revision": "2025-11", "serial_number": "AB", "data_rate_hz": 99.9}, data)
    assert row == {
        "prefix": "r1",
        "state": "connected",
        "firmware_revision": "2025-11",
        "serial_number": "AB",
        "data_rate_hz": 99.9,
        "battery1_v": 12.5,
        "battery2_v": 11.5,
        "emergency_stops": ["hardware"],
        "last_error": None,
    }
    lines = format_rows([row, fleet_row("r2", {"state": "disconnected"}, None)])
    assert lines[0].split()[:2] == ["PREFIX", "STATE"]
    assert lines[1].split() == ["r1", "connected", "2025-11", "AB", "99.9Hz", "12.50V", "11.50V", "hardware"]
    assert lines[2].split() == ["r2", "disconnected", "-", "-", "-", "-", "-", "-"]
    assert prefix_of("a/b/alive", "alive") == "a/b"
    # A replayed status keeps its recorded state; the row says it is a replay.
    assert fleet_row("r3", {"state": "connected", "replay": "run.mcap"}, None)["state"] == "replay"


# --- teleop -------------------------------------------------------------------------


def test_key_decoder():
    d = KeyDecoder()
    assert d.feed(b"w\x1b[A\x1b[Dq+- \x03") == ["w", "up", "left", "q", "+", "-", "space", "ctrl-c"]
    assert d.feed(b"\x1b") == []  # maybe an arrow
    assert d.feed(b"[B") == ["down"]
    assert d.feed(b"\x1b") == [] and d.flush() == ["esc"]
    assert d.feed(b"\x1bW") == ["esc", "w"]


def test_teleop_holds_keys_then_stops():
    t = Teleop(linear=0.2, angular=0.5)
    t.press("w", 0.0)
    t.press("a", 0.05)
    t.press("e", 0.1)
    assert t.command(0.2) == (0.2, 0.2, -0.5)
    t.press("w", 0.5)  # auto-repeat keeps x going
    assert t.command(0.5 + HOLD - 0.01) == (0.2, 0.0, 0.0)
    assert t.command(0.5 + HOLD + 0.01) == (0.0, 0.0, 0.0)
    t.press("down", 2.0)
    t.press("+", 2.0)
    assert t.command(2.1)[0] == pytest.approx(-0.25)
    t.press("space", 2.2)
    assert t.command(2.2) == (0.0, 0.0, 0.0)
    t.press("esc", 3.0)
    assert t.quit


def test_teleop_screen():
    screen = teleop_render(Teleop(), (0.2, 0.0, 0.0), _data(), {"state": "connected"}, "")
    assert "pose" in screen and "1.250" in screen and "12.50 V" in screen and "hardware" in screen


# --- recording ----------------------------------------------------------------------


def test_keys_schemas_and_prefix_moves():
    assert split_key("mcub/t1/data") == ("mcub/t1", "data")
    assert split_key("r/mag_calibration") == ("r", "mag_calibration")
    assert split_key("a/b/bridges/0123abcd") == ("a/b", "bridges/0123abcd")
    assert schema_for("data") == "message.data" and schema_for("alive") == "liveliness" and schema_for("x") is None
    assert retarget("old/p/data", "old/p", "new") == "new/data"
    assert retarget("old/p/data", "old/p", None) == "old/p/data"
    p = Pacer(1_000_000_000, start=50.0, speed=2.0)
    assert p.deadline(3_000_000_000) == pytest.approx(51.0)
    assert json.loads(msgspec.json.encode(LivelinessEvent("put"))) == {"event": "put"}


def test_watch_says_why_nothing_came():
    # A bridge that answers but cannot open its port is named with its error,
    # not taken for a missing bridge.
    why = silent_reason("mcu", "disconnected", "cannot open /dev/ttyACM0: Permission denied (add yourself to dialout)")
    assert "running but has no MCU" in why and "Permission denied" in why and "is a bridge running" not in why
    assert "no MCU" not in silent_reason("mcu", "connected", None)
