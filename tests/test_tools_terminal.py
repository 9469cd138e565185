"""The terminal tools in a real terminal (tmux): the live view (bridge gone,
no MCU, status view, small terminals), pretty JSON on a TTY, and teleop
(keys drive the simulator, release and exit stop it, SIGKILL is caught by
the bridge's watchdog, the terminal is restored)."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import sys

import pytest
from harness import RunningBridge, endpoint, free_port, until
from procs import Daemon
from tmux import Tmux

from mcu_bridge.cli.teleop import HOLD
from mcu_bridge.protocol import InverseKinematics
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(90)
CLI = [sys.executable, "-m", "mcu_bridge"]


def is_stop(c) -> bool:
    return isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0)


def wheels_still(mcu) -> bool:
    return all(v == 0 for v in mcu.model.motors_target_velocity)



# --- live view ----------------------------------------------------------------------


async def test_live_view_says_when_the_bridge_is_gone():
    async with Daemon("--simulate") as d:
        await d.connect()
        await d.wait_state("connected")
        with Tmux([*CLI, "watch", "data", "--connect", endpoint(d.zport), "--prefix", d.prefix]) as t:
            await t.wait_for(lambda s: "pose" in s and "battery1" in s)
            d.signal(signal.SIGTERM)
            screen = await t.wait_for(lambda s: "bridge gone" in s, timeout=10)
            assert "pose" not in screen  # no stale numbers


async def test_live_view_without_an_mcu_shows_the_last_error(tmp_path):
    missing = tmp_path / "no-such-tty"
    async with Daemon(port=missing) as d:
        await d.connect()
        with Tmux([*CLI, "watch", "--live", "data", "--connect", endpoint(d.zport), "--prefix", d.prefix], width=250) as t:
            screen = await t.wait_for(lambda s: "last error" in s)
            assert "waiting for data" in screen and "disconnected" in screen and "No such file" in screen, screen.splitlines()[:5]


async def test_status_live_view_and_small_terminals():
    async with VirtualMcu(seed=81) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        c = ["--connect", endpoint(rb.zport), "--prefix", rb.prefix]
        with Tmux([*CLI, "watch", "status", "--live", "--count", "2", *c]) as t:
            screen = await t.wait_for(lambda s: "data_rate_hz" in s)
            assert "pose" not in screen
            await until(t.dead, timeout=15)  # --count 2: two status documents, then it ends
        # A count on a terminal: that many JSON lines, as piped (the README's first step).
        shell = ["sh", "-c", '"$@"; echo "exit=$?"; sleep 60', "sh"]
        with Tmux([*shell, *CLI, "watch", "data", "--count", "3", *c], width=4000) as t:
            screen = await t.wait_for(lambda s: "exit=" in s, timeout=20)
            lines = [line for line in screen.splitlines() if line.startswith("{")]
            assert "exit=0" in screen and len(lines) == 3, screen
            assert all(json.loads(line)["key"].endswith("/data") for line in lines), lines[0][:200]
        with Tmux([*CLI, "watch", "data", *c], width=30, height=8) as t:
            screen = await t.wait_for(lambda s: "pose" in s)
            lines = screen.rstrip("\n").split("\n")
            assert len(lines) <= 8 and lines[0].startswith("mcu-bridge watch")  # the top did not scroll away
            assert all(len(line) <= 30 for line in lines)


async def test_a_call_nobody_answers_says_so_once_on_a_terminal():
    # stdout and stderr are the same terminal: the error shows once, as a
    # plain line (piped, stdout still gets the JSON document; test_tools_cli).
    nobody = endpoint(free_port())
    # The shell prints the exit code after the call and keeps the pane (tmux
    # may drop the last output of a pane whose process has just ended).
    shell = ["sh", "-c", '"$@"; echo "exit=$?"; sleep 60', "sh"]
    with Tmux([*shell, *CLI, "call", "get_pid", "--connect", nobody, "--timeout", "1"], width=200) as t:
        screen = await t.wait_for(lambda s: "exit=" in s, timeout=20)
    assert "exit=1" in screen and screen.count("mcu-bridge: ") == 1 and '"error"' not in screen, screen
    assert "no bridge reachable" in screen


async def test_status_and_call_pretty_print_on_a_terminal(tmp_path):
    async with VirtualMcu(seed=82) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        c = ["--connect", endpoint(rb.zport), "--prefix", rb.prefix]
        with Tmux([*CLI, "call", "get_pid", *c]) as t:
            screen = await t.wait_for(lambda s: '"motors_maximum_speed"' in s)
            assert '\n  "motors_maximum_speed": [\n' in screen and "\n}\n" in screen  # indented
        with Tmux([*CLI, "status", *c]) as t:
            screen = await t.wait_for(lambda s: '"version"' in s)
            assert f'\n  "prefix": "{rb.prefix}",\n' in screen and "\n}\n" in screen


# --- teleop -------------------------------------------------------------------------


def teleop_shell(rb, stty_file) -> list[str]:
    # `exec`-free on purpose: after teleop the shell records the terminal's modes.
    cmd = " ".join([*CLI, "teleop", "--connect", endpoint(rb.zport), "--prefix", rb.prefix])
    return ["bash", "-c", f"{cmd}; echo exit=$?; stty -a > {stty_file}; sleep 60"]


def restored(stty_file) -> bool:
    modes = set(stty_file.read_text().split()) if stty_file.exists() else set()
    return {"icanon", "echo", "isig", "iexten", "ixon", "icrnl"} <= modes


async def hold(t: Tmux, key: str, seconds: float) -> None:
    """A held key as a terminal sends it: the key again and again."""
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        t.keys(key)
        await asyncio.sleep(0.05)


async def test_teleop_drives_while_a_key_is_held_and_stops_on_release_and_exit(tmp_path):
    stty = tmp_path / "stty"
    # A long watchdog: every stop seen here is teleop's own.
    async with VirtualMcu(seed=83) as mcu, RunningBridge(mcu.path, motion_timeout=5) as rb:
        await rb.wait_connected()
        with Tmux(teleop_shell(rb, stty)) as t:
            await t.wait_for(lambda s: "pose" in s and "battery" in s)
            n = len(mcu.commands)
            await hold(t, "w", 1.2)
            drives = [c for _, c in mcu.commands[n:] if isinstance(c, InverseKinematics) and c.x > 0]
            assert len(drives) >= 5 and all((c.y, c.rotation) == (0, 0) for c in drives)
            assert not wheels_still(mcu)
            screen = t.screen()
            assert re.search(r"command\s+x\s+0\.20\s+y\s+0\.00\s+rot\s+0\.00", screen), screen
            # Released: a stop from teleop itself, within the hold time.
            await mcu.wait_for_command(is_stop, timeout=HOLD + 3)
            await until(lambda: wheels_still(mcu))
            # Arrows and speed: left is +y.
            t.keys("+")
            n = len(mcu.commands)
            await hold(t, "Left", 0.6)
            lefts = [c for _, c in mcu.commands[n:] if isinstance(c, InverseKinematics) and c.y > 0]
            assert lefts and abs(lefts[-1].y - 0.25) < 1e-6
            n = len(mcu.commands)
            t.keys("Escape")
            screen = await t.wait_for(lambda s: "exit=0" in s)
            assert "stopped the robot" in screen
            assert any(is_stop(c) for _, c in mcu.commands[n:])
            await until(lambda: restored(stty), timeout=15)
            assert rb.bridge.router.watchdog_stops == 0


async def test_teleop_killed_while_driving_is_stopped_by_the_watchdog(tmp_path):
    async with VirtualMcu(seed=84) as mcu, RunningBridge(mcu.path, motion_timeout=0.4) as rb:
        await rb.wait_connected()
        cmd = " ".join([*CLI, "teleop", "--connect", endpoint(rb.zport), "--prefix", rb.prefix])
        with Tmux(["bash", "-c", f"exec {cmd}"]) as t:
            await t.wait_for(lambda s: "pose" in s)
            pid = t.pane_pid()
            driving = asyncio.create_task(hold(t, "q", 5))
            try:
                await until(lambda: not wheels_still(mcu))
                os.kill(pid, signal.SIGKILL)
            finally:
                driving.cancel()
            await mcu.wait_for_command(is_stop, timeout=5)  # teleop is dead: this stop is the watchdog's
            await until(lambda: wheels_still(mcu))
            assert rb.bridge.router.watchdog_stops >= 1


async def test_teleop_sigterm_and_ctrl_c_restore_the_terminal_and_stop(tmp_path):
    async with VirtualMcu(seed=85) as mcu, RunningBridge(mcu.path, motion_timeout=5) as rb:
        await rb.wait_connected()
        for how in ("C-c", "SIGTERM"):
            stty = tmp_path / f"stty-{how}"
            with Tmux(teleop_shell(rb, stty)) as t:
                await t.wait_for(lambda s: "pose" in s)
                driving = asyncio.create_task(hold(t, "s", 3))
                try:
                    await until(lambda: not wheels_still(mcu))
                    if how == "C-c":
                        t.keys("C-c")
                    else:
                        shell = t.pane_pid()
                        child = [int(p) for p in open(f"/proc/{shell}/task/{shell}/children").read().split()]
                        assert len(child) == 1
                        os.kill(child[0], signal.SIGTERM)
                    await until(lambda: restored(stty), timeout=15)
                finally:
                    driving.cancel()
                await until(lambda: wheels_still(mcu))
        assert rb.bridge.router.watchdog_stops == 0


async def test_teleop_needs_a_terminal():
    proc = await asyncio.create_subprocess_exec(
        *CLI, "teleop", stdin=asyncio.subprocess.DEVNULL, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    assert proc.returncode == 2 and b"needs a terminal" in err


def test_ci_installs_tmux_when_missing():
    from pathlib import Path

    ci = (Path(__file__).resolve().parent.parent / ".ci" / "run").read_text()
    assert "command -v tmux" in ci and "apt-get install -y tmux" in ci
    assert "apt-get install -y nodejs npm" in ci and "npm ci" in ci  # test_recording reads MCAP in node too
