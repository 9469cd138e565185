"""`mcu-bridge foxglove` against real bridges: `run --simulate` processes,
the foxglove server as a process of its own, and an independent client of
the Foxglove WebSocket protocol (foxglove_ws.py) that reads what it
serves. What the client gets is compared with what a Zenoh session of the
test gets from the same bridge, and with `mcu-bridge schema`."""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import sys
import time

import pytest
from foxglove_ws import FoxgloveClient, ServiceCallFailed, decode_frame_transform
from harness import QueryableBridge, endpoint, free_port, open_session, query, unique_prefix, until
from procs import Daemon, Router, reap, run_cli, spawn

from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.protocol import COMMANDS

pytestmark = pytest.mark.timeout(120)

#: Key below the prefix -> the name of its schema (as `mcu-bridge schema` names the file).
KEYS = {
    "data": "message.data",
    "status": "status",
    "pid": "message.pid",
    "serial_number": "message.serial_number",
    "mag_calibration": "message.mag_calibration",
}
REPLIES = {"get_pid": "message.pid", "get_serial_number": "message.serial_number", "get_mag_calibration": "message.mag_calibration"}


class FoxgloveServer:
    """`python -m mcu_bridge foxglove` as a child process, with a client of it."""

    def __init__(self, zport: int, prefix: str, *extra: str) -> None:
        self.port = free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self.args = [
            sys.executable, "-m", "mcu_bridge", "foxglove",
            "--listen", f"127.0.0.1:{self.port}",
            "--prefix", prefix,
            "--connect", endpoint(zport),
            *extra,
        ]  # fmt: skip
        self.proc = None
        self.client: FoxgloveClient | None = None

    async def __aenter__(self) -> FoxgloveServer:
        self.proc = await spawn(*self.args)
        deadline = time.monotonic() + 20
        while self.client is None:
            try:
                self.client = await FoxgloveClient.connect(self.url, timeout=1.0)
            except (OSError, AssertionError, asyncio.TimeoutError):
                if self.proc.returncode is not None or time.monotonic() > deadline:
                    err = (await self.proc.log.closed()) if self.proc.returncode is not None else ""
                    raise AssertionError(f"foxglove server not serving: {err[-2000:]}") from None
        return self

    async def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str]:
        self.proc.send_signal(sig)
        code = await reap(self.proc, 15)
        err = await self.proc.log.closed()
        _clean_log(err)
        return code, err

    async def __aexit__(self, *exc) -> None:
        if self.client is not None:
            await self.client.close()
        if self.proc is not None and self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)
        if self.proc is not None:
            await reap(self.proc)
            if exc[0] is None:
                _clean_log(await self.proc.log.closed())


def _clean_log(err: str) -> None:
    # A callback the SDK cannot find, or an exception, is a bug even when the
    # data still flows.
    assert "Callback failed" not in err and "Traceback" not in err, err[-3000:]


async def _schema_files(tmp_path) -> dict[str, dict]:
    code, _out, err = await run_cli("schema", "--out", str(tmp_path))
    assert code == 0, err
    return {p.stem: json.loads(p.read_text()) for p in tmp_path.glob("*.json")}


def _attachment(sample) -> dict:
    return json.loads(sample.attachment.to_bytes())


class ZenohFrames:
    """The test's own Zenoh subscriber of one key: (seq, rx_ns, payload) of
    every sample it got, in order."""

    def __init__(self, session, key: str) -> None:
        self._sub = Subscription(session, key, maxlen=5000)
        self.seen: list[tuple[int, int, bytes]] = []

    def __enter__(self) -> ZenohFrames:
        return self

    def __exit__(self, *exc) -> None:
        self._sub.__exit__(*exc)

    async def next(self, timeout: float = 5.0) -> tuple[int, int, bytes]:
        sample = await self._sub.next(timeout)
        att = _attachment(sample)
        self.seen.append((att["seq"], att["rx_ns"], sample.payload.to_bytes()))
        return self.seen[-1]

    async def until(self, last, timeout: float = 5.0) -> list[tuple[int, int, bytes]]:
        """Every frame, up to the one the Foxglove message `last` is (same
        payload, rx_ns its log time)."""
        deadline = time.monotonic() + timeout
        while not self.seen or self.seen[-1][1:] != (last.log_time, last.payload):
            try:
                await self.next(max(deadline - time.monotonic(), 0.01))
            except asyncio.TimeoutError:
                raise AssertionError(f"no Zenoh frame has log time {last.log_time} and payload {last.payload[:120]!r}") from None
        return self.seen


def _seqs_of(messages, frames) -> list[int]:
    """The seq of the Zenoh frame each Foxglove message is, in order: equal
    payload and log time = rx_ns (frames read in one chunk share an rx_ns)."""
    out: list[int] = []
    for m in messages:
        seq = next(
            (s for s, rx, payload in frames if rx == m.log_time and payload == m.payload and (not out or s > out[-1])), None
        )
        assert seq is not None, f"no Zenoh frame has log time {m.log_time} and payload {m.payload[:120]!r}"
        out.append(seq)
    return out


def _yaw(rotation) -> float:
    x, y, z, w = rotation
    assert x == 0 and y == 0, rotation
    return 2 * math.atan2(z, w)


async def test_every_key_is_a_channel_with_the_bridges_payload_schema_and_rx_ns(tmp_path):
    files = await _schema_files(tmp_path)
    # 2026-02: the firmware that has the magnetometer calibration (and an IMU in McuData).
    async with Daemon("--simulate", "--simulate-revision", "2026-02") as d:
        await d.connect()
        await d.wait_state("connected")
        p = d.prefix
        async with FoxgloveServer(d.zport, p) as fx:
            c = fx.client
            assert c.ws.subprotocol == "foxglove.sdk.v1"
            # A get's reply frame is published under its key: that key's channel opens
            # with it (asked again while the server's Zenoh subscriptions may not be live yet).
            for name, schema in REPLIES.items():
                key = schema.removeprefix("message.")
                deadline = time.monotonic() + 15
                while c.channel_by_topic(f"{p}/{key}") is None:
                    assert time.monotonic() < deadline, f"no channel {p}/{key}"
                    ok, body = await query(d.session, f"{p}/cmd/{name}")
                    assert ok, body
                    with contextlib.suppress(AssertionError):
                        await c.channel(f"{p}/{key}", timeout=1.0)
            for key, schema in KEYS.items():
                ch = await c.channel(f"{p}/{key}")
                assert (ch.encoding, ch.schema_encoding, ch.schema_name) == ("json", "jsonschema", schema), ch
                assert json.loads(ch.schema) == files[schema], key
            tf = await c.channel(f"{p}/tf")
            assert (tf.encoding, tf.schema_encoding, tf.schema_name) == ("protobuf", "protobuf", "foxglove.FrameTransform")
            assert sorted(ch.topic for ch in c.channels.values()) == sorted([f"{p}/{k}" for k in KEYS] + [f"{p}/tf"])

            # Telemetry: each message is a frame of the bridge, byte for byte, logged at its rx_ns, none left out.
            with ZenohFrames(d.session, f"{p}/data") as zf:
                await zf.next()  # from here on the bridge sends the test every frame too
                sub = await c.subscribe(await c.channel(f"{p}/data"))
                messages = [await sub.next() for _ in range(60)]
                frames = await zf.until(messages[-1])
            seqs = _seqs_of(messages, frames)
            assert seqs == list(range(seqs[0], seqs[0] + len(messages))), seqs
            by_seq = {s: payload for s, _, payload in frames}
            for m, s in zip(messages, seqs, strict=True):
                assert json.loads(m.payload) == json.loads(by_seq[s])
            await c.unsubscribe(sub)

            # The status and a get's reply, the same way.
            with ZenohFrames(d.session, f"{p}/status") as zf:
                await zf.next()
                sub = await c.subscribe(await c.channel(f"{p}/status"))
                m = await sub.next(5)
                await zf.until(m)
                assert json.loads(m.payload)["state"] == "connected"

            async def a_pid_frame(more):
                """get_pid until `more()` has one (no reply says when a subscription is live)."""
                deadline = time.monotonic() + 10
                while True:
                    assert time.monotonic() < deadline, "no pid frame"
                    await query(d.session, f"{p}/cmd/get_pid")
                    with contextlib.suppress(asyncio.TimeoutError):
                        return await more()

            with ZenohFrames(d.session, f"{p}/pid") as zf:
                await a_pid_frame(lambda: zf.next(1))
                sub = await c.subscribe(await c.channel(f"{p}/pid"))
                m = await a_pid_frame(lambda: sub.next(1))
                await zf.until(m)
            _, gains = await query(d.session, f"{p}/cmd/get_pid")
            assert json.loads(m.payload) == gains

            # The odometry: driven forward while turning, the transform moves as the frames say.
            tsub = await c.subscribe(tf)
            start = decode_frame_transform((await tsub.next()).payload)
            assert (start["parent_frame_id"], start["child_frame_id"]) == ("odom", "base_link")

            async def drive() -> None:
                while True:  # faster than the bridge's watchdog (0.5 s)
                    await query(d.session, f"{p}/cmd/inverse_kinematics", {"x": 0.3, "y": 0.0, "rotation": 0.5})
                    await asyncio.sleep(0.1)

            with Subscription(d.session, f"{p}/data", maxlen=5000) as zsub:
                driving = asyncio.create_task(drive())
                try:
                    deadline = time.monotonic() + 20
                    while True:
                        m = await tsub.next(5)
                        moved = decode_frame_transform(m.payload)
                        if moved["translation"][0] > start["translation"][0] + 0.05 and abs(_yaw(moved["rotation"])) > 0.05:
                            break
                        assert time.monotonic() < deadline, moved
                finally:
                    driving.cancel()
                await query(d.session, f"{p}/cmd/inverse_kinematics", {"x": 0.0, "y": 0.0, "rotation": 0.0})
                # The frame it came from: the same receive time, the same pose.
                poses = []
                while True:
                    sample = await zsub.next(5)
                    rx_ns = _attachment(sample)["rx_ns"]
                    if rx_ns > m.log_time:
                        break
                    if rx_ns == m.log_time:  # frames read in one chunk share it
                        t = json.loads(sample.payload.to_bytes())["transform"]
                        poses.append((t["x"], t["y"], t["rotation"]))
            assert moved["timestamp_ns"] == m.log_time
            x, y, _ = moved["translation"]
            assert any((x, y) == (px, py) and _yaw(moved["rotation"]) == pytest.approx(pr, abs=1e-9) for px, py, pr in poses), (
                moved,
                poses,
            )

            code, err = await fx.stop(signal.SIGTERM)
            assert code == 0, err
            assert "Traceback" not in err, err


async def test_commands_are_services_that_reach_the_mcu(tmp_path):
    files = await _schema_files(tmp_path)
    # No watchdog: a stop the robot gets is the foxglove server's own.
    async with Daemon("--simulate", "--motion-timeout", "0") as d:
        await d.connect()
        await d.wait_state("connected")
        p = d.prefix
        async with FoxgloveServer(d.zport, p) as fx:
            c = fx.client
            assert "services" in c.server_info["capabilities"]
            for name in COMMANDS:
                s = await c.service(f"{p}/cmd/{name}")
                assert s.type == f"command.{name}"
                req, resp = s.request, s.response
                assert (req["encoding"], req["schemaEncoding"], req["schemaName"]) == ("json", "jsonschema", f"command.{name}")
                assert json.loads(req["schema"]) == files[f"command.{name}"]
                reply = REPLIES.get(name, "reply.ok")
                assert (resp["encoding"], resp["schemaEncoding"], resp["schemaName"]) == ("json", "jsonschema", reply)
                assert json.loads(resp["schema"]) == files[reply]
            assert len(c.services) == len(COMMANDS)

            sub = await c.subscribe(await c.channel(f"{p}/data"))

            async def frame_where(pred, what: str) -> dict:
                deadline = time.monotonic() + 20  # a loaded machine's margin; frames come at 100 Hz
                while not pred(doc := json.loads((await sub.next(15)).payload)):
                    assert time.monotonic() < deadline, f"no frame with {what}: {doc}"
                return doc

            # The e-stop: engaged through the service, the MCU's next frames say so.
            await frame_where(lambda f: not f["software_emergency_stop_enabled"], "the e-stop released")
            reply = await c.call(f"{p}/cmd/software_emergency_stop", {"enabled": True})
            assert json.loads(reply) == {"ok": True}
            await frame_where(lambda f: f["software_emergency_stop_enabled"], "the e-stop engaged")
            assert json.loads(await c.call(f"{p}/cmd/software_emergency_stop", {"enabled": False})) == {"ok": True}
            await frame_where(lambda f: not f["software_emergency_stop_enabled"], "the e-stop released")

            # get_pid: the MCU's gains, as the bridge answers them; set_pid reaches the MCU.
            ok, direct = await query(d.session, f"{p}/cmd/get_pid")
            assert ok and json.loads(await c.call(f"{p}/cmd/get_pid", {})) == direct
            reply = await c.call(f"{p}/cmd/set_pid", {"motor": 1, "level": 2, "p": 2.5, "i": 0.25, "d": 0.125})
            assert json.loads(reply) == {"ok": True}
            ok, after = await query(d.session, f"{p}/cmd/get_pid")
            assert (after["p"][2][1], after["i"][2][1], after["d"][2][1]) == (2.5, 0.25, 0.125), after
            assert json.loads(await c.call(f"{p}/cmd/get_pid", {})) == after
            _, serial = await query(d.session, f"{p}/cmd/get_serial_number")
            assert json.loads(await c.call(f"{p}/cmd/get_serial_number", b"")) == serial

            # What the bridge refuses fails the call with the bridge's own error.
            for name, payload in (("motor", {"motor": 9, "velocity": 1.0}), ("set_pid", {"motor": 0}), ("motor", b"[1, 2]"), ("get_pid", b"{nope")):
                raw = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
                ok, err = await query(d.session, f"{p}/cmd/{name}", raw)
                assert not ok and err["error"] == "invalid_request", err
                with pytest.raises(ServiceCallFailed) as failed:
                    await c.call(f"{p}/cmd/{name}", raw)
                assert f"{err['error']}: {err['message']}" in failed.value.message, (failed.value.message, err)

            # Driven from Foxglove, stopped when the server ends (the bridge has no watchdog here).
            assert json.loads(await c.call(f"{p}/cmd/inverse_kinematics", {"x": 0.3, "y": 0.0, "rotation": 0.0})) == {"ok": True}
            await frame_where(lambda f: any(f["motors_target_velocity"]), "the wheels driven")
            with Subscription(d.session, f"{p}/data", maxlen=100) as zsub:
                code, err = await fx.stop(signal.SIGTERM)
                assert code == 0, err
                assert "Traceback" not in err, err
                deadline = time.monotonic() + 5
                while any(json.loads((await zsub.next(2)).payload.to_bytes())["motors_target_velocity"]):
                    assert time.monotonic() < deadline, "the robot was not stopped when the foxglove server ended"


async def test_teleop_drives_and_a_client_that_goes_away_stops_the_robot():
    # No watchdog: a stop the robot gets is the foxglove server's own.
    async with Daemon("--simulate", "--motion-timeout", "0") as d:
        await d.connect()
        await d.wait_state("connected")
        p = d.prefix
        async with FoxgloveServer(d.zport, p) as fx:
            assert "clientPublish" in fx.client.server_info["capabilities"]
            with Subscription(d.session, f"{p}/data", maxlen=1000) as zsub:

                async def wheels(pred, what: str, timeout: float = 5.0, each=None) -> list[float]:
                    """The wheel targets of the first frame where `pred` holds (`each()` between frames)."""
                    deadline = time.monotonic() + timeout
                    while True:
                        if each is not None:
                            await each()
                        with contextlib.suppress(asyncio.TimeoutError):
                            targets = json.loads((await zsub.next(0.2)).payload.to_bytes())["motors_target_velocity"]
                            if pred(targets):
                                return targets
                        assert time.monotonic() < deadline, f"{what}: not within {timeout} s"

                # What the wheels do for x 0.3, y 0.1, rotation 0.5, asked directly.
                velocity = {"x": 0.3, "y": 0.1, "rotation": 0.5}
                ok, _ = await query(d.session, f"{p}/cmd/inverse_kinematics", velocity)
                assert ok
                expected = await wheels(any, "driven directly")
                await query(d.session, f"{p}/cmd/inverse_kinematics", {"x": 0.0, "y": 0.0, "rotation": 0.0})
                await wheels(lambda t: not any(t), "stopped directly")

                twist = {"linear": {"x": 0.3, "y": 0.1, "z": 0.0}, "angular": {"x": 0.0, "y": 0.0, "z": 0.5}}
                for ending in ("unadvertises its channel", "disconnects without a word"):
                    async with await FoxgloveClient.connect(fx.url) as teleop:
                        channel = await teleop.advertise(f"{p}/cmd_vel", schema_name="geometry_msgs/Twist")
                        # As the Teleop panel does: publish at its rate while a button is held.
                        got = await wheels(any, "driven by teleop", each=lambda: teleop.publish(channel, twist))
                        assert got == pytest.approx(expected), (got, expected)
                        if ending == "disconnects without a word":
                            teleop.abort()
                        else:
                            await teleop.unadvertise(channel)
                        await wheels(lambda t: not any(t), f"stopped when the teleop client {ending}")

            code, err = await fx.stop(signal.SIGTERM)
            assert code == 0, err
            assert "Traceback" not in err, err


async def test_a_pattern_serves_every_robot_of_a_fleet():
    group = unique_prefix("fox")
    async with Router() as router:
        via = ["--mode", "client", "--connect", endpoint(router.zport)]
        async with Daemon("--simulate", *via, prefix=f"{group}/r1") as r1, Daemon(
            "--simulate", "--read-only", *via, prefix=f"{group}/r2"
        ) as r2:
            for d in (r1, r2):
                await d.connect(router.zport)
                await d.wait_state("connected")
            async with FoxgloveServer(router.zport, f"{group}/*") as fx:
                c = fx.client
                for d in (r1, r2):
                    for key in ("data", "status", "tf"):
                        await c.channel(f"{d.prefix}/{key}")
                    for name in COMMANDS:
                        await c.service(f"{d.prefix}/cmd/{name}")
                assert all(ch.topic.startswith(f"{group}/") for ch in c.channels.values())
                assert len(c.services) == 2 * len(COMMANDS)

                # Each robot's frames on its own channels, in its own frames of reference.
                for d in (r1, r2):
                    with ZenohFrames(r1.session, f"{d.prefix}/data") as zf:
                        await zf.next()
                        sub = await c.subscribe(await c.channel(f"{d.prefix}/data"))
                        m = await sub.next()
                        _seqs_of([m], await zf.until(m))
                        await c.unsubscribe(sub)
                    tsub = await c.subscribe(await c.channel(f"{d.prefix}/tf"))
                    t = decode_frame_transform((await tsub.next()).payload)
                    assert (t["parent_frame_id"], t["child_frame_id"]) == (f"{d.prefix}/odom", f"{d.prefix}/base_link")
                    await c.unsubscribe(tsub)

                # A call goes to its robot only; the read-only one refuses motion with its own error.
                _, serial = await query(r1.session, f"{r1.prefix}/cmd/get_serial_number")
                assert json.loads(await c.call(f"{r1.prefix}/cmd/get_serial_number", {})) == serial
                ok, err = await query(r2.session, f"{r2.prefix}/cmd/inverse_kinematics", {"x": 0.1, "y": 0.0, "rotation": 0.0})
                assert not ok and err["error"] == "read_only", err
                with pytest.raises(ServiceCallFailed) as failed:
                    await c.call(f"{r2.prefix}/cmd/inverse_kinematics", {"x": 0.1, "y": 0.0, "rotation": 0.0})
                assert f"read_only: {err['message']}" in failed.value.message

                code, err = await fx.stop(signal.SIGINT)  # Ctrl-C
                assert code == 0, err
                assert "Traceback" not in err, err



async def test_teleop_drops_a_velocity_that_waited_behind_a_slow_reply_but_never_a_stop():
    """One command per robot in flight, the newest waiting: when the one in
    flight takes longer than STALE_AFTER (a slow bridge), the velocity that
    waited is dropped, not sent after its source may have gone; a stop that
    waited is sent all the same. A real McuClient; a stand-in bridge of
    Zenoh queryables whose first reply is slow."""
    from mcu_bridge.client import McuClient
    from mcu_bridge.foxglove.teleop import STALE_AFTER, STOP, Teleop

    async with Router() as router:
        prefix = unique_prefix("teleop")
        session = await open_session(router.zport)
        slow = QueryableBridge(session, prefix, lambda name, args: 2.0 if args.get("x") in (0.3, 0.5) else 0)
        teleop = Teleop(asyncio.get_running_loop())
        try:
            async with McuClient(prefix, connect=[endpoint(router.zport)]) as client:
                teleop.attach(lambda robot: client if robot == prefix else None)
                for n, then in enumerate(((0.4, 0.0, 0.0), STOP), 1):
                    teleop._send(prefix, (0.3 if then != STOP else 0.5, 0.0, 0.0))
                    await until(lambda n=n: len(slow.got) == n, 5, "the slow one reached the bridge")
                    teleop._send(prefix, then)  # waits behind it, longer than STALE_AFTER
                    await asyncio.wait_for(teleop._senders[prefix], 5)
                xs = [round(args["x"], 3) for name, args in slow.got]
                assert xs == [0.3, 0.5, 0.0], xs  # 0.4 was dropped; the stop was not
                assert STALE_AFTER < 2.0
        finally:
            await teleop.close()
            slow.close()
            await asyncio.to_thread(session.close)
