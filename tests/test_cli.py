"""The CLI's own surface: version, module entry, the live view, field parsing."""

from __future__ import annotations

import subprocess
import sys

import pytest
from harness import RunningBridge, endpoint
from procs import reap, spawn

from mcu_bridge import __version__
from mcu_bridge.cli.call import parse_arguments as _parse_fields
from mcu_bridge.cli.main import main
from mcu_bridge.cli.watch import render
from mcu_bridge.protocol import McuData, McuDof, McuPower
from mcu_bridge.sim import VirtualMcu


def test_version_from_console_script_and_module():
    out = subprocess.run([sys.executable, "-m", "mcu_bridge", "--version"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and out.stdout.strip() == f"mcu-bridge {__version__}"


def test_fields_are_json_where_they_parse():
    assert _parse_fields(["x=0.5", "enabled=true", "pid_speed=[2,5,10]", "name=fast"]) == {
        "x": 0.5,
        "enabled": True,
        "pid_speed": [2, 5, 10],
        "name": "fast",
    }
    with pytest.raises(ValueError):
        _parse_fields(["novalue"])
    for raw in ("NaN", "Infinity", "-Infinity", "[1, NaN]"):
        with pytest.raises(ValueError, match="NaN and infinity"):
            _parse_fields([f"x={raw}"])


def test_call_usage_error_exit_2(capsys):
    assert main(["call", "motor", "motor"]) == 2
    assert "FIELD=VALUE" in capsys.readouterr().err


def test_render_shows_the_robot_state():
    d = McuData(
        10,
        McuDof(1.25, -0.5, 0.75),
        McuDof(0.2, 0.0, 0.1),
        [1.0, 2.0, 3.0, 4.0],
        [1.0, 2.0, 3.0, 4.0],
        [0.9, 1.9, 2.9, 3.9],
        [100, 200, 300, 9599],
        McuPower(12.5, 1.5),
        McuPower(11.5, 3.0),
        False,
        True,
        True,
    )
    screen = render(d, {"state": "connected", "serial_number": "ABC", "watchdog_stops": 2}, 99.5)
    assert "1.250" in screen and "-0.500" in screen and "9599" in screen
    assert "HARDWARE" in screen and "BATTERY LOW" in screen and "SOFTWARE" not in screen
    assert "99.5 Hz" in screen and "ABC" in screen


@pytest.mark.timeout(60)
async def test_watch_live_view_draws_screens():
    async with VirtualMcu(seed=51) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        proc = await spawn(
            sys.executable, "-m", "mcu_bridge", "watch", "data", "--live", "--connect", endpoint(rb.zport), "--prefix", rb.prefix
        )
        try:
            import asyncio

            buf = b""
            while buf.count(b"\x1b[2J") < 3 or b"pose" not in buf:
                buf += await asyncio.wait_for(proc.stdout.read(4096), 10)
        finally:
            proc.send_signal(2)
            assert await reap(proc, 10) == 0
        assert b"wheel" in buf and b"battery2" in buf
