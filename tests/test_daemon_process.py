"""The real `mcu-bridge` process: signals, configuration errors, the CLI
clients, --simulate, and a fleet topology through a Zenoh router."""

from __future__ import annotations

import asyncio
import json
import signal
import sys

import pytest
import zenoh
from harness import endpoint, free_port, query, unique_prefix, until, written_so_far
from procs import Daemon, Router, reap, run_cli, spawn

from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.protocol import InverseKinematics
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(90)


STOP = InverseKinematics(x=0.0, y=0.0, rotation=0.0)
#: The watchdog of test_controller_killed_mid_drive_is_stopped_by_the_watchdog,
#: and the bounds of its stop at the MCU (see test_bridge's watchdog tests).
WATCHDOG = 1.0


def is_stop(c) -> bool:
    return isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
async def test_signal_stops_robot_withdraws_tokens_and_exits_0(tmp_path, sig):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=5) as mcu, Daemon("--motion-timeout", "0", port=link) as d:
        await d.connect()
        await d.wait_state("connected")
        assert mcu.commands[0][1] == STOP  # the first word on the first connect
        # The bridge's own serial-number request done, any retry of it
        # arrived (a marker behind it): what follows is this test's alone.
        await d.wait_serial_number()
        moved = await written_so_far(mcu) + 1
        ok, _ = await query(d.session, f"{d.prefix}/cmd/inverse_kinematics", {"x": 0.25, "y": 0, "rotation": 0})
        assert ok
        with Subscription(d.session, f"{d.prefix}/*", liveliness=True) as tokens:
            alive = set()
            while len(alive) < 2:
                s = await tokens.next(3)
                alive.add(str(s.key_expr))
            assert alive == {f"{d.prefix}/alive", f"{d.prefix}/connected"}
            assert await d.stop(sig) == 0, d.log.tail()
            gone = set()
            while len(gone) < 2:
                s = await tokens.next(5)
                assert s.kind == zenoh.SampleKind.DELETE
                gone.add(str(s.key_expr))
        end = await written_so_far(mcu)  # all the daemon wrote before it exited has arrived
        # The motion, then the stop: the last word before exit.
        assert [c for _, c in mcu.commands[moved:end]] == [InverseKinematics(x=0.25, y=0, rotation=0), STOP]


async def test_bad_config_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('motion_timeout = "soon"\n')
    code, out, err = await run_cli("run", "--config", str(bad))
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "motion_timeout" in err
    bad.write_text("no_such_option = 1\n")
    code, out, err = await run_cli("run", "--config", str(bad))
    assert code == 2 and "no_such_option" in err
    code, out, err = await run_cli("run", "--config", str(tmp_path / "missing.toml"))
    assert code == 2 and "missing.toml" in err


async def test_env_and_flags_precedence_in_the_real_process(tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('prefix = "from-file"\nmotion_timeout = 2.5\n')
    prefix = unique_prefix("env")
    zport = free_port()
    env = {"MCU_BRIDGE_CONFIG": str(cfg), "MCU_BRIDGE_PREFIX": prefix, "MCU_BRIDGE_MOTION_TIMEOUT": "1.5"}
    async with Daemon("--motion-timeout", "0.75", port=str(tmp_path / "none"), prefix=prefix, zport=zport, env=env) as d:
        assert "--prefix" not in d.args  # the prefix comes from the environment, over the file
        status = await d.connect()
        assert status["prefix"] == prefix
        assert status["motion_timeout"] == 0.75


async def test_cli_call_watch_status_against_simulate():
    zport = free_port()
    prefix = unique_prefix("cli")
    async with Daemon("--simulate", prefix=prefix, zport=zport) as d:
        await d.connect()
        await d.wait_state("connected")
        conn = ["--connect", endpoint(zport), "--prefix", prefix]
        code, out, err = await run_cli("call", "inverse_kinematics", "x=0.1", "y=0", "rotation=0", *conn)
        assert code == 0 and json.loads(out) == {"ok": True}, err
        code, out, err = await run_cli("call", "set_pid_speed", "pid_speed=[2,5,10]", *conn)
        assert code == 0 and json.loads(out) == {"ok": True}, err
        code, out, err = await run_cli("call", "get_serial_number", *conn)
        assert code == 0 and len(json.loads(out)["serial_number"]) == 24
        code, out, err = await run_cli("call", "motor", "motor=9", "velocity=1", *conn)
        assert code == 1 and json.loads(out)["error"] == "invalid_request"
        code, out, err = await run_cli("watch", "data", "--count", "3", *conn)
        lines = [json.loads(x) for x in out.splitlines()]
        assert code == 0 and len(lines) == 3
        assert all(x["key"] == f"{prefix}/data" and "transform" in x["value"] for x in lines)
        code, out, err = await run_cli("status", *conn)
        assert code == 0 and json.loads(out)["state"] == "connected"


async def test_cli_call_without_a_bridge_fails_cleanly():
    code, out, err = await run_cli(
        "call", "get_pid", "--connect", endpoint(free_port()), "--prefix", unique_prefix(), "--timeout", "1"
    )
    assert code == 1
    assert "Traceback" not in err


async def test_fleet_topology_through_a_router(tmp_path):
    """Bridge and client both in client mode, meeting at a router process."""
    link = tmp_path / "tty"
    async with Router() as router, VirtualMcu(link=link, seed=6) as mcu:
        prefix = unique_prefix("fleet")
        async with Daemon("--mode", "client", "--connect", endpoint(router.zport), port=link, prefix=prefix) as d:
            await d.connect(router.zport)
            await d.wait_state("connected")
            with Subscription(d.session, f"{prefix}/data") as sub:
                data = json.loads((await sub.next(5)).payload.to_bytes())
            assert "motors_actual_velocity" in data
            n = len(mcu.commands)
            ok, reply = await query(d.session, f"{prefix}/cmd/motor", {"motor": 2, "velocity": 1.5})
            assert ok and reply == {"ok": True}
            await until(lambda: any(c.name == "motor" for _, c in mcu.commands[n:]), 5, "the motor command at the MCU")
            motors = [c for _, c in mcu.commands[n:] if c.name == "motor"]
            assert motors and motors[0].motor == 2 and motors[0].velocity == 1.5
            ok, pid = await query(d.session, f"{prefix}/cmd/get_pid")
            assert ok and pid["pid_speed"] == [2.0, 5.0, 10.0]


async def test_controller_killed_mid_drive_is_stopped_by_the_watchdog(tmp_path):
    """A controller process dies with SIGKILL while driving: the bridge stops the robot."""
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=7) as mcu, Daemon("--motion-timeout", str(WATCHDOG), port=link) as d:
        await d.connect()
        await d.wait_state("connected")
        script = (
            "import asyncio, sys\n"
            "from mcu_bridge.client import McuClient\n"
            "async def main():\n"
            f"    async with McuClient({d.prefix!r}, connect=[{endpoint(d.zport)!r}]) as c:\n"
            "        while True:\n"
            "            await c.inverse_kinematics(x=0.25, y=0, rotation=0)\n"
            "            print('drive', flush=True)\n"
            "            await asyncio.sleep(0.1)\n"
            "asyncio.run(main())\n"
        )
        n = len(mcu.commands)
        ctl = await spawn(sys.executable, "-c", script)
        try:
            for _ in range(5):
                assert (await asyncio.wait_for(ctl.stdout.readline(), 15)).strip() == b"drive"
            ctl.kill()
        finally:
            assert await reap(ctl) == -signal.SIGKILL
        await mcu.wait_for_command(is_stop, timeout=5)  # raises TimeoutError if no stop comes
        got = mcu.commands[n:]
        *drive, (t_stop, stop) = got
        assert len(drive) >= 5 and all(c.x == 0.25 for _, c in drive), got  # driving, then the watchdog's stop
        # At the MCU: motion_timeout after the last command of the dead controller.
        assert 0.9 * WATCHDOG <= t_stop - drive[-1][0] <= 1.35 * WATCHDOG, t_stop - drive[-1][0]
        ok, status = await query(d.session, f"{d.prefix}/status")
        assert status["watchdog_stops"] == 1
