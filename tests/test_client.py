"""McuClient against a bridge on the simulator."""

from __future__ import annotations

import asyncio

import pytest
from harness import QueryableBridge, RunningBridge, endpoint, open_session, unique_prefix, until
from procs import Router

from mcu_bridge.client import McuClient, McuError
from mcu_bridge.protocol import InverseKinematics, McuData, McuPid, McuSerialNumber
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
async def rig():
    async with VirtualMcu(seed=31) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        yield mcu, rb


async def test_client_commands_gets_and_telemetry(rig):
    mcu, rb = rig
    async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as robot:
        await robot.wait_connected(5)
        sn = await robot.get_serial_number()
        assert isinstance(sn, McuSerialNumber) and len(sn.serial_number) == 24
        pid = await robot.get_pid()
        assert isinstance(pid, McuPid) and pid.pid_speed == [2.0, 5.0, 10.0]
        n_before = len(mcu.commands)
        await robot.inverse_kinematics(x=0.2, y=0, rotation=0)  # answered once written
        await until(lambda: any(isinstance(c, InverseKinematics) for _, c in mcu.commands[n_before:]))
        (cmd,) = [c for _, c in mcu.commands[n_before:] if isinstance(c, InverseKinematics)]
        assert cmd.x == pytest.approx(0.2)
        n = 0
        async for data in robot.data():
            assert isinstance(data, McuData)
            n += 1
            if n == 5:
                break
        await robot.stop()
        status = await robot.status()
        assert status.state == "connected" and status.prefix == rb.prefix


async def test_client_errors(rig):
    mcu, rb = rig
    async with McuClient(rb.prefix, connect=[endpoint(rb.zport)]) as robot:
        with pytest.raises(McuError) as e:
            await robot.motor(motor=4, velocity=1.0)  # refused locally, nothing sent
        assert e.value.code == "invalid_request" and "motor" in e.value.message
    async with McuClient(rb.prefix, connect=[endpoint(rb.zport)], validate=False) as robot:
        with pytest.raises(McuError) as e:
            await robot.call("motor", motor=4, velocity=1.0)  # refused by the bridge
        assert e.value.code == "invalid_request"
    async with McuClient(unique_prefix("nobody"), connect=[endpoint(rb.zport)], timeout=1) as robot:
        with pytest.raises(McuError) as e:
            await robot.get_pid()
        assert e.value.code == "no_reply"


async def test_client_takes_endpoints_from_a_zenoh_config_file(rig, tmp_path):
    mcu, rb = rig
    conf = tmp_path / "client.json5"
    conf.write_text(
        '{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
        % endpoint(rb.zport)
    )
    async with McuClient(rb.prefix, config_file=str(conf)) as robot:
        assert (await robot.get_serial_number()).serial_number


async def test_a_moving_command_sent_while_a_stop_is_on_its_way_still_gets_the_stop_on_exit():
    """stop_on_exit: a stop whose reply comes after a moving command was
    sent must not count as the last word (that command may have reached the
    bridge after it). A bridge of Zenoh queryables that answers stops late."""
    async with Router() as router:
        prefix = unique_prefix("race")
        session = await open_session(router.zport)
        late_stops = QueryableBridge(session, prefix, lambda name, args: 0.3 if name == "inverse_kinematics" and not any(args.values()) else 0)
        try:
            async with McuClient(prefix, connect=[endpoint(router.zport)], stop_on_exit=True) as client:
                stop = asyncio.create_task(client.stop())
                await until(lambda: len(late_stops.got) == 1, 5, "the stop reached the bridge")
                await client.motor(1, 1.0)  # sent while the stop's reply is on its way
                await stop
            got = late_stops.got
            assert [name for name, _ in got] == ["inverse_kinematics", "motor", "inverse_kinematics"], got
            assert got[-1][1] == {"x": 0.0, "y": 0.0, "rotation": 0.0}
        finally:
            late_stops.close()
            await asyncio.to_thread(session.close)
