"""The client commands and `run`'s rough edges, as real processes: call
(JSON object, repeats, the stop at the end, the watchdog when it is killed),
watch (timeout, liveliness, pipes, attachments), the config sources, and
errors in plain words."""

from __future__ import annotations

import asyncio
import json
import signal
import sys
import time

import pytest
from harness import RunningBridge, endpoint, free_port, query, unique_prefix, until
from procs import Daemon, reap, run, run_cli, spawn

from mcu_bridge.protocol import InverseKinematics
from mcu_bridge.sim import VirtualMcu
from mcu_bridge.sim.flash import FlashSettings, save_flash

pytestmark = pytest.mark.timeout(90)
CLI = (sys.executable, "-m", "mcu_bridge")


def is_stop(c) -> bool:
    return isinstance(c, InverseKinematics) and (c.x, c.y, c.rotation) == (0, 0, 0)


def conn(rb) -> list[str]:
    return ["--connect", endpoint(rb.zport), "--prefix", rb.prefix]


def clean(err: str) -> bool:
    return "Traceback" not in err and ".rs:" not in err and "/root/.cargo" not in err



def wheels_still(mcu) -> bool:
    return all(v == 0 for v in mcu.model.motors_target_velocity)


# --- call -------------------------------------------------------------------------


async def test_call_json_object_and_rate_count_end_with_a_stop():
    async with VirtualMcu(seed=61) as mcu, RunningBridge(mcu.path, motion_timeout=0) as rb:
        await rb.wait_connected()
        code, out, err = await run_cli("call", "motor", '{"motor": 2, "velocity": 1.5}', *conn(rb))
        assert code == 0 and json.loads(out) == {"ok": True}, err
        await until(lambda: mcu.model.motors_target_velocity[2] == 1.5)
        n = len(mcu.commands)
        code, out, err = await run_cli(
            "call", "inverse_kinematics", "x=0.25", "y=0", "rotation=0", "--rate", "20", "--count", "5", *conn(rb)
        )
        assert code == 0, err
        assert [json.loads(line) for line in out.splitlines()] == [{"ok": True}] * 5
        assert "sent inverse_kinematics 5 times" in err and "then a stop" in err
        await until(lambda: any(is_stop(c) for _, c in mcu.commands[n:]))
        iks = [c for _, c in mcu.commands[n:] if isinstance(c, InverseKinematics)]
        assert [c.x for c in iks] == [0.25] * 5 + [0.0]  # the stop came from the CLI: the watchdog is off
        await until(lambda: wheels_still(mcu))


def _strict_json(text: str):
    """json.loads that refuses NaN and infinity, as jq and every other parser do."""
    def refuse(token: str):
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)


async def test_call_prints_a_get_whose_floats_are_nan_as_json(tmp_path):
    """2026-02 firmware reading a flash that 2025-11 wrote answers
    get_mag_calibration with NaN (PROTOCOL.md): `call` prints JSON, with
    null for each NaN, as the bridge publishes it, so `| jq` works."""
    flash = tmp_path / "flash.json"
    save_flash(flash, FlashSettings(pid_speed=[1.0, 2.0, 3.0], p=[[1.0] * 4] * 3, i=[[0.0] * 4] * 3,
                                    d=[[0.0] * 4] * 3, motors_maximum_speed=[5.0] * 4, mag_calibration=None))
    async with VirtualMcu(revision="2026-02", flash=flash, boot_delay=0, seed=60) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        code, out, err = await run_cli("call", "get_mag_calibration", *conn(rb))
        assert code == 0, err
        got = _strict_json(out)
        assert got["hard_iron_max"] == [None] * 3 and got["soft_iron_matrix"] == [None] * 9, got
        code, out, err = await run_cli("call", "get_mag_calibration", "--rate", "10", "--count", "2", *conn(rb))
        assert code == 0, err
        assert [_strict_json(line)["hard_iron_min"] for line in out.splitlines()] == [[None] * 3] * 2


async def test_call_rate_duration_of_a_get_sends_no_stop():
    async with VirtualMcu(seed=62) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        n = len(mcu.commands)
        code, out, err = await run_cli("call", "get_serial_number", "--rate", "5", "--duration", "1", *conn(rb))
        assert code == 0, err
        replies = [json.loads(line) for line in out.splitlines()]
        # 5 at most (a late reply makes the schedule skip, not burst: see
        # test_tools_units), however slow the machine.
        assert 1 <= len(replies) <= 5 and all(len(r["serial_number"]) == 24 for r in replies)
        assert not any(isinstance(c, InverseKinematics) for _, c in mcu.commands[n:])


async def test_call_rate_killed_mid_drive_is_stopped_by_the_watchdog():
    async with VirtualMcu(seed=63) as mcu, RunningBridge(mcu.path, motion_timeout=0.4) as rb:
        await rb.wait_connected()
        proc = await spawn(*CLI, "call", "inverse_kinematics", "x=0.3", "y=0", "rotation=0", "--rate", "10", *conn(rb))
        try:
            for _ in range(3):
                assert json.loads(await asyncio.wait_for(proc.stdout.readline(), 15)) == {"ok": True}
            assert not wheels_still(mcu)
            proc.kill()  # SIGKILL: no chance to send its own stop
        finally:
            assert await reap(proc) == -signal.SIGKILL
        await mcu.wait_for_command(is_stop, timeout=5)  # the CLI is dead: this stop is the watchdog's
        await until(lambda: wheels_still(mcu))
        assert rb.bridge.router.watchdog_stops >= 1


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
async def test_call_rate_ended_by_a_signal_sends_a_stop(sig):
    async with VirtualMcu(seed=64) as mcu, RunningBridge(mcu.path, motion_timeout=5) as rb:
        await rb.wait_connected()
        proc = await spawn(*CLI, "call", "inverse_kinematics", "x=0.3", "y=0", "rotation=0", "--rate", "10", *conn(rb))
        try:
            for _ in range(3):
                await asyncio.wait_for(proc.stdout.readline(), 15)
            assert not wheels_still(mcu)
            proc.send_signal(sig)
        finally:
            assert await reap(proc) == 0
        err = await proc.log.closed()
        assert clean(err) and "then a stop" in err
        await until(lambda: wheels_still(mcu))
        assert rb.bridge.router.watchdog_stops == 0  # the CLI stopped it, not the watchdog


async def test_call_help_lists_commands_and_fields_and_watch_help_lists_keys():
    code, out, _ = await run_cli("call", "--help")
    assert code == 0 and "set_pid motor=0..3 level=0..2 p=number i=number d=number" in out
    assert "software_emergency_stop enabled=true|false" in out and "--rate HZ" in out
    code, out, _ = await run_cli("watch", "--help")
    assert code == 0 and all(k in out for k in ("data", "status", "alive", "connected", "mag_calibration"))


# --- watch --------------------------------------------------------------------------


async def test_watch_count_gives_up_after_the_timeout():
    async with VirtualMcu(seed=65) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        c = ["--connect", endpoint(rb.zport)]
        code, out, err = await run_cli("watch", "data", "--count", "1", "--prefix", "nobody", *c)
        assert code == 1 and out == "" and "nothing under nobody/data for 5 s" in err
        code, out, err = await run_cli("watch", "data", "--prefix", "nobody", "--timeout", "0.5", *c)
        assert code == 1 and "for 0.5 s" in err


async def test_watch_count_names_a_bridge_that_has_no_mcu(tmp_path):
    # The bridge is there but its port is not: the line says so and quotes
    # the bridge's own error, rather than asking whether a bridge runs.
    async with RunningBridge(str(tmp_path / "ttyACM-absent")) as rb:
        c = ["--connect", endpoint(rb.zport), "--prefix", rb.prefix]
        await until(lambda: rb.bridge.status().last_error is not None, what="the bridge's first failed open")
        code, out, err = await run_cli("watch", "data", "--count", "1", "--timeout", "0.5", *c)
        assert code == 1 and out == "", err
        assert f"the bridge {rb.prefix!r} is running but has no MCU" in err, err
        assert rb.bridge.status().last_error in err and "is a bridge running" not in err


async def test_watch_lines_carry_seq_and_rx_ns():
    async with VirtualMcu(seed=66) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        code, out, err = await run_cli("watch", "data", "--count", "5", *conn(rb))
        assert code == 0, err
        lines = [json.loads(x) for x in out.splitlines()]
        seqs = [x["seq"] for x in lines]
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
        now = time.time_ns()
        assert all(now - 60e9 < x["rx_ns"] <= now for x in lines)
        assert all("transform" in x["value"] for x in lines)


async def test_watch_prints_liveliness_put_and_delete():
    async with Daemon("--simulate") as d:
        await d.connect()
        await d.wait_state("connected")
        c = ["--connect", endpoint(d.zport), "--prefix", d.prefix]
        alive = await spawn(*CLI, "watch", "alive", "--count", "2", *c)
        connected = await spawn(*CLI, "watch", "connected", "--count", "2", *c)
        try:
            first = json.loads(await asyncio.wait_for(alive.stdout.readline(), 15))
            assert first == {"key": f"{d.prefix}/alive", "event": "put"}
            first = json.loads(await asyncio.wait_for(connected.stdout.readline(), 15))
            assert first == {"key": f"{d.prefix}/connected", "event": "put"}
            d.signal(signal.SIGTERM)
            second = json.loads(await asyncio.wait_for(alive.stdout.readline(), 15))
            assert second == {"key": f"{d.prefix}/alive", "event": "delete"}
            second = json.loads(await asyncio.wait_for(connected.stdout.readline(), 15))
            assert second == {"key": f"{d.prefix}/connected", "event": "delete"}
        finally:
            assert await reap(alive) == 0 and await reap(connected) == 0


async def test_watch_into_head_exits_0_quietly():
    async with VirtualMcu(seed=67) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        args = " ".join([*CLI, "watch", "data", *conn(rb)])
        code, out, err = await run("bash", "-c", f"{args} | head -n 2; echo rc=${{PIPESTATUS[0]}}", timeout=60)
        lines = out.splitlines()
        assert code == 0 and len(lines) == 3 and all(json.loads(x)["key"] == f"{rb.prefix}/data" for x in lines[:2])
        assert lines[2] == "rc=0"
        assert err == ""


# --- status and the config sources ----------------------------------------------------


async def test_client_commands_take_env_and_config_file(tmp_path):
    async with VirtualMcu(seed=68) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        env = {"MCU_BRIDGE_PREFIX": rb.prefix, "MCU_BRIDGE_CONNECT": endpoint(rb.zport)}
        code, out, err = await run_cli("status", env=env)
        assert code == 0, err
        assert out.count("\n") == 1  # piped: one compact line
        assert json.loads(out)["prefix"] == rb.prefix
        # The robot's own config file: its prefix, and its listen endpoint to reach it.
        toml = tmp_path / "robot.toml"
        toml.write_text(f'prefix = "{rb.prefix}"\n[zenoh]\nlisten = ["tcp/0.0.0.0:{rb.zport}"]\n')
        code, out, err = await run_cli("call", "get_serial_number", "--config", str(toml))
        assert code == 0 and len(json.loads(out)["serial_number"]) == 24, err
        code, out, err = await run_cli("watch", "data", "--count", "1", env={"MCU_BRIDGE_CONFIG": str(toml)})
        assert code == 0 and json.loads(out)["key"] == f"{rb.prefix}/data", err


async def test_errors_in_plain_words():
    port = free_port()
    code, out, err = await run_cli("call", "get_pid", "--connect", endpoint(port), "--prefix", unique_prefix())
    assert code == 1 and f"no bridge reachable at tcp/127.0.0.1:{port}" in err and clean(err)
    assert json.loads(out)["error"] == "unreachable"
    code, _, err = await run_cli("status", "--connect", "tcp/127.0.0.1:notaport")
    assert code == 2 and "'notaport'" in err and clean(err)
    code, _, err = await run_cli("call", "nope", "--connect", endpoint(port))
    assert code == 2 and "unknown command 'nope'" in err
    code, _, err = await run_cli("call", "motor", "motor=1", "velocity=1e400")
    assert code == 2 and "velocity=1e400" in err and "infinity" in err
    for bad in ("-1", "0", "soon"):
        code, _, err = await run_cli("call", "get_pid", "--timeout", bad)
        assert code == 2 and f"'{bad}'" in err and clean(err)
    code, _, err = await run_cli("run", "--connect", "tcp/127.0.0.1:notaport", "--simulate")
    assert code == 2 and "'notaport'" in err and clean(err)


async def test_messages_say_what_happened():
    async with VirtualMcu(seed=69) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        code, out, err = await run_cli("call", "inverse_kinematics", "x=fast", "y=0", "rotation=0", *conn(rb))
        assert code == 1 and '"fast"' in json.loads(out)["message"]
        # Nothing serves the prefix: Zenoh says so at once; no talk of a timeout.
        code, out, err = await run_cli("status", "--connect", endpoint(rb.zport), "--prefix", unique_prefix())
        assert code == 1 and "no bridge serves" in err and "within" not in err
        # A second bridge on the same port.
        code, _, err = await run_cli("run", "--simulate", "--listen", endpoint(rb.zport), "--prefix", unique_prefix())
        assert code == 1 and f"port {rb.zport} already in use" in err and "another bridge" in err and clean(err)


async def test_run_config_and_schema_errors(tmp_path):
    code, _, err = await run_cli("run", env={"MCU_BRIDGE_MODE": "bogus"})
    assert code == 2 and "choices: peer, client, router" in err
    code, _, err = await run_cli("run", "--port", "/etc/passwd", "--listen", endpoint(free_port()))
    assert code == 2 and "/etc/passwd is a regular file, not a serial device" in err
    f = tmp_path / "file"
    f.write_text("")
    code, _, err = await run_cli("schema", "--out", str(f))
    assert code == 2 and "is a file" in err and clean(err)
    code, _, err = await run_cli("schema", "--out", str(f / "sub"))
    assert code == 1 and "cannot write" in err and clean(err)


def _loaded(pid: int, name: str) -> bool:
    try:
        with open(f"/proc/{pid}/maps") as f:
            return name in f.read()
    except OSError:
        return False


async def test_ctrl_c_in_the_first_moments_of_run_is_quiet():
    """Ctrl-C while `run` imports its modules, or starts the bridge. (The
    first few milliseconds are the Python interpreter's own start-up, before
    any of the program runs; the signal is sent once the program's imports
    are under way: its first native module, msgspec's, is mapped.)"""
    for marker, delay in [("msgspec", 0.0), ("msgspec", 0.03), ("msgspec", 0.08), ("zenoh", 0.0), ("zenoh", 0.05), ("zenoh", 0.15), ("zenoh", 0.3)]:
        proc = await spawn(*CLI, "run", "--simulate", "--listen", endpoint(free_port()), "--prefix", unique_prefix())
        await until(lambda: _loaded(proc.pid, marker) or proc.returncode is not None, timeout=15)
        await asyncio.sleep(delay)
        proc.send_signal(signal.SIGINT)
        code = await reap(proc, 15)
        err = await proc.log.closed()
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, (delay, err)
        assert code in (0, 130, -signal.SIGINT), (delay, code, err)


async def test_run_without_a_robot_hints_once():
    async with Daemon() as d:  # --port auto, and no LGDXRobot2 on this machine
        status = await d.connect()
        deadline = asyncio.get_running_loop().time() + 10
        while "try --simulate" not in (status.get("last_error") or ""):
            assert asyncio.get_running_loop().time() < deadline, status
            await asyncio.sleep(0.2)
            _, status = await query(d.session, f"{d.prefix}/status")
        await asyncio.sleep(2.5)  # several retries at the 2 s backoff
        assert await d.stop() == 0
        err = await d.log.closed()
        assert err.count("no LGDXRobot2 found") == 1 and "try --simulate or --port PATH" in err


async def test_a_port_held_by_another_process_names_it(tmp_path):
    link = tmp_path / "tty"
    async with VirtualMcu(link=link, seed=70):
        locker = await spawn(
            sys.executable,
            "-c",
            "import fcntl, os, sys\n"
            f"fd = os.open({str(link)!r}, os.O_RDWR | os.O_NOCTTY)\n"
            "fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
            "print('locked', flush=True)\n"
            "sys.stdin.read()\n",
            stdin=asyncio.subprocess.PIPE,
        )
        try:
            assert (await asyncio.wait_for(locker.stdout.readline(), 15)).strip() == b"locked"
            async with Daemon(port=link) as d:
                await d.connect()
                deadline = asyncio.get_running_loop().time() + 10
                while True:
                    _, status = await query(d.session, f"{d.prefix}/status")
                    if "held by" in (status.get("last_error") or ""):
                        break
                    assert asyncio.get_running_loop().time() < deadline, status
                    await asyncio.sleep(0.1)
                assert f"PID {locker.pid} (python" in status["last_error"]
                assert status["state"] == "disconnected"
        finally:
            locker.stdin.close()
            assert await reap(locker) == 0


async def test_mcu_client_raises_mcu_error_not_zerror():
    from mcu_bridge.client import McuClient, McuError

    port = free_port()
    with pytest.raises(McuError) as e:
        async with McuClient(unique_prefix(), connect=[endpoint(port)]):
            pass
    assert e.value.code == "unreachable" and f"tcp/127.0.0.1:{port}" in e.value.message and ".rs" not in e.value.message
    async with VirtualMcu(seed=71) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        async with McuClient(unique_prefix(), connect=[endpoint(rb.zport)], timeout=3) as robot:
            with pytest.raises(McuError) as e:
                await robot.get_pid()
        assert e.value.code == "no_reply" and "no bridge serves" in e.value.message


def test_a_ctrl_c_that_comes_wrapped_still_ends_quietly(monkeypatch):
    """A Ctrl-C during a class's creation reaches the entry point wrapped
    (Python 3.11: "Error calling __set_name__", a RuntimeError): exit 130,
    no traceback. Any other error still propagates."""
    import mcu_bridge.cli.main as cli
    from mcu_bridge._entry import main

    def interrupted_import():
        class Descriptor:
            def __set_name__(self, owner, name):
                raise KeyboardInterrupt

        class Model:  # noqa: F841 -- what importing sim/firmware.py does
            field = Descriptor()

    monkeypatch.setattr(cli, "main", interrupted_import)
    assert main() == 130

    def broken():
        raise RuntimeError("a real bug")

    monkeypatch.setattr(cli, "main", broken)
    with pytest.raises(RuntimeError, match="a real bug"):
        main()


def test_what_counts_as_an_interrupted_error():
    from mcu_bridge._entry import _interrupted

    def chained(cause: bool, suppress: bool = False) -> BaseException:
        try:
            try:
                raise KeyboardInterrupt
            except KeyboardInterrupt as ki:
                if cause:
                    raise RuntimeError("wrapped") from ki
                if suppress:
                    raise RuntimeError("a real bug") from None
                raise RuntimeError("while handling")
        except RuntimeError as e:
            return e

    assert _interrupted(KeyboardInterrupt())
    assert _interrupted(chained(cause=True))
    assert _interrupted(chained(cause=False))  # raised while the Ctrl-C unwound
    assert not _interrupted(chained(cause=False, suppress=True))
    assert not _interrupted(RuntimeError("plain"))
