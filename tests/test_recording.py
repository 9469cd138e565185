"""`record` and `replay` as real processes: an MCAP file written from a
live bridge and read back with the `mcap` library (every sample, every
schema, log time = rx_ns, the sequence numbers, liveliness), then
republished with its original timing (within 5 %) under another prefix."""

from __future__ import annotations

import asyncio
import json
import re
import statistics
import sys
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from harness import endpoint, free_port, open_session, query, unique_prefix, until
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from procs import Daemon, Router, reap, run, run_cli, spawn

from mcu_bridge.common.schemas import schemas
from mcu_bridge.common.status import BridgeStatus
from mcu_bridge.common.zenoh_async import Subscription
from mcu_bridge.protocol import McuData, McuPid, McuSerialNumber

pytestmark = pytest.mark.timeout(120)
CLI = (sys.executable, "-m", "mcu_bridge")
TYPES = {"data": McuData, "pid": McuPid, "serial_number": McuSerialNumber, "status": BridgeStatus}


async def _record(tmp_path, seconds: float = 3.0):
    """Record a bridge for `seconds`; returns (path, prefix, {seq: rx_ns} seen by a subscriber meanwhile)."""
    path = tmp_path / "run.mcap"
    async with Daemon("--simulate") as d:
        await d.connect()
        await d.wait_state("connected")
        c = ["--connect", endpoint(d.zport), "--prefix", d.prefix]
        seen: dict[int, int] = {}
        with Subscription(d.session, f"{d.prefix}/data") as sub:
            rec = await spawn(*CLI, "record", str(path), "--duration", str(seconds), *c)
            try:
                await rec.log.expect("recording", 15)
                for name in ("get_pid", "get_serial_number"):
                    code, _, err = await run_cli("call", name, *c)
                    assert code == 0, err
                while rec.returncode is None:
                    try:
                        s = await sub.next(0.2)
                    except asyncio.TimeoutError:
                        continue
                    att = json.loads(s.attachment.to_bytes())
                    seen[att["seq"]] = att["rx_ns"]
            finally:
                assert await reap(rec, 20) == 0
        err = await rec.log.closed()
        assert "messages on" in err
    return path, d.prefix, seen


JS = Path(__file__).resolve().parent / "js"


async def _read_with_mcap_core(path) -> dict:
    """tests/js/read_mcap.mjs on `path` (node, with @mcap/core from npm,
    installed into tests/js on first use; .ci/run installs node)."""
    if not (JS / "node_modules" / "@mcap" / "core").is_dir():
        npm = await asyncio.create_subprocess_exec("npm", "ci", "--no-audit", "--no-fund", cwd=JS)
        assert await asyncio.wait_for(npm.wait(), 300) == 0, "npm ci in tests/js failed"
    code, out, err = await run("node", str(JS / "read_mcap.mjs"), str(path), timeout=60)
    assert code == 0, err
    return json.loads(out)


def _read(path):
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = [(ch, m) for _, ch, m in reader.iter_messages(log_time_order=False)]
    return summary, messages


async def test_record_writes_every_key_with_its_schema_and_replay_keeps_the_timing(tmp_path):
    path, prefix, seen = await _record(tmp_path)
    summary, messages = _read(path)
    topics = {ch.topic: ch for ch in summary.channels.values()}
    own = {t for t in topics if t.startswith(f"{prefix}/bridges/")}  # the bridge's <p>/bridges/<zid> token
    assert len(own) == 1 and topics[own.pop()].metadata["kind"] == "liveliness"
    assert {t for t in topics if "/bridges/" not in t} == {
        f"{prefix}/{k}" for k in ("data", "pid", "serial_number", "status", "alive", "connected")
    }
    docs = schemas()
    for ch in topics.values():
        key = ch.metadata["key"]
        assert ch.message_encoding == "json" and ch.metadata["prefix"] == prefix
        schema = summary.schemas[ch.schema_id]
        assert schema.encoding == "jsonschema"
        name = {"data": "message.data", "pid": "message.pid", "serial_number": "message.serial_number", "status": "status"}.get(key)
        if name is not None:
            assert json.loads(schema.data) == docs[name]
        else:
            assert json.loads(schema.data)["title"] == "LivelinessEvent"

    by_key: dict[str, list] = {}
    for ch, m in messages:
        by_key.setdefault(ch.metadata["key"], []).append(m)
        key = ch.metadata["key"]
        if key in TYPES:
            msgspec.json.decode(m.data, type=TYPES[key])  # every payload is the schema's type
    assert [json.loads(m.data) for m in by_key["alive"]] == [{"event": "put"}]
    assert [json.loads(m.data) for m in by_key["connected"]] == [{"event": "put"}]
    assert [json.loads(m.data) for k, ms in by_key.items() if k.startswith("bridges/") for m in ms] == [{"event": "put"}]
    assert len(by_key["status"]) >= 2
    data = sorted(by_key["data"], key=lambda m: m.sequence)
    seqs = [m.sequence for m in data]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no sample lost
    # 3 s of telemetry: every sample of it (above); how many the simulator
    # makes in 3 s is the loaded machine's business, but the replay below
    # needs a hundred or so.
    assert len(seqs) > 150
    # Log time is the attachment's rx_ns, sample for sample.
    log_time = {m.sequence: m.log_time for m in data}
    common = set(log_time) & set(seen)
    assert len(common) > 100 and all(log_time[s] == seen[s] for s in common)
    assert summary.statistics.message_count == len(messages)
    # A reader that does not seek (as tools that pipe files do) sees the same records.
    with open(path, "rb") as f:
        streamed = [r for r in StreamReader(f, validate_crcs=True).records if type(r).__name__ == "Message"]
    assert len(streamed) == len(messages)

    # The TypeScript library Foxglove reads MCAP with sees the same file.
    js = await _read_with_mcap_core(path)
    assert js["library"].startswith("mcu-bridge ") and js["ordered"]
    assert set(js["channels"]) == set(topics)
    for topic, ch in topics.items():
        got = js["channels"][topic]
        assert got["messageEncoding"] == "json" and got["schemaEncoding"] == "jsonschema"
        assert got["schemaName"] == summary.schemas[ch.schema_id].name
        assert got["schema"] == json.loads(summary.schemas[ch.schema_id].data)
        assert got["metadata"] == dict(ch.metadata)
        assert sorted(got["sequences"]) == sorted(m.sequence for c, m in messages if c.topic == topic)

    code, _, err = await run_cli("record", str(path), "--duration", "1")
    assert code == 2 and "exists" in err

    # --- replay, under another prefix -------------------------------------------
    for speed in (1.0, 2.0):
        new = unique_prefix("replay")
        port = free_port()
        rp = await spawn(*CLI, "replay", str(path), "--prefix", new, "--listen", endpoint(port), "--speed", str(speed))
        try:
            session = None
            while session is None:
                try:
                    session = await open_session(port)
                except Exception:
                    assert rp.returncode is None, rp.log.text()
                    await asyncio.sleep(0.05)
            # Receive times are taken in Zenoh's callback, not when the test gets round to it.
            got: list[tuple[int, int]] = []  # (seq, receive time)
            tokens: set[str] = set()

            def on_data(sample) -> None:
                got.append((json.loads(sample.attachment.to_bytes())["seq"], time.monotonic_ns()))

            def on_token(sample) -> None:
                if sample.kind == zenoh.SampleKind.PUT:
                    tokens.add(str(sample.key_expr))

            subs = [
                session.declare_subscriber(f"{new}/data", on_data),
                session.liveliness().declare_subscriber(f"{new}/**", on_token, history=True),
            ]
            for _ in range(50):  # the replay's queryables reach a new session after a moment
                try:
                    ok, status = await query(session, f"{new}/status", timeout=1)
                    break
                except AssertionError:
                    await asyncio.sleep(0.05)
            refused, reply = await query(session, f"{new}/cmd/get_pid")
            assert not refused and reply["error"] == "not_connected" and "replay" in reply["message"]
            await until(lambda: rp.returncode is not None, timeout=30, what="the replay's end")
            for sub in subs:
                sub.undeclare()
            await asyncio.to_thread(session.close)
        finally:
            assert await reap(rp, 20) == 0
        assert ok and status["prefix"] == new and status["state"] == "connected"
        assert status["replay"] == path.name  # no live robot behind it
        assert {f"{new}/alive", f"{new}/connected"} <= tokens
        assert len(got) > 100 and all(s in log_time for s, _ in got)
        assert [s for s, _ in got] == sorted(s for s, _ in got)
        # The pace: receive time over recorded time between each sample and
        # the one half the replay later; their median is the replay's pace,
        # which a stretch of late receipts (this process starved for a moment
        # on a loaded machine) does not move, as it would move a fit or the
        # first and last sample. It must be the recording's / speed, within 5 %.
        h = len(got) // 2
        pace = statistics.median(
            (got[i + h][1] - got[i][1]) / (log_time[got[i + h][0]] - log_time[got[i][0]]) for i in range(len(got) - h)
        )
        span = (got[-1][1] - got[0][1]) / 1e9
        print(f"replay --speed {speed:g}: {pace * speed:.4f} s per recorded second / speed, over {span:.2f} s")
        assert abs(pace * speed - 1) <= 0.05, (speed, pace)


async def test_replay_refuses_what_is_not_a_recording(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    code, _, err = await run_cli("replay", str(bad), "--listen", endpoint(free_port()))
    assert code == 2 and "not a readable MCAP file" in err and "Traceback" not in err
    code, _, err = await run_cli("replay", str(tmp_path / "missing.mcap"))
    assert code == 2 and "no such file" in err


# --- where replay finds Zenoh and its prefix: the sources of `run` ---------------------------


def _recording(path, prefix: str, samples: int = 300, step_ms: int = 10, *also: str):
    """A recording of `<prefix>/data` alone (`samples`, `step_ms` apart; and
    of `<p>/data` for each prefix in `also`, a fleet's), written with
    record's own writer: the replay, not the recorder, is tested."""
    from mcu_bridge.cli.recording import Item, McapSink

    t0 = time.time_ns()
    with open(path, "wb") as f:
        sink = McapSink(f)
        for i in range(1, samples + 1):
            t = t0 + i * step_ms * 1_000_000
            for p in (prefix, *also):
                sink.write(Item(f"{p}/data", "sample", b'{"i": %d}' % i, t, t, i))
        sink.finish({"prefix": prefix})
    return path


async def _replayed(session, *argv: str, env=None) -> dict[str, list[int]]:
    """Run `replay ARGV` to its end while `session` (already up) hears every
    key: {key: [seq, ...]} as received."""
    got: dict[str, list[int]] = {}

    def on_sample(sample) -> None:
        got.setdefault(str(sample.key_expr), []).append(json.loads(sample.attachment.to_bytes())["seq"])

    sub = session.declare_subscriber("**", on_sample)
    try:
        code, _, err = await run_cli("replay", *argv, env=env)
    finally:
        sub.undeclare()
    assert code == 0, err
    assert re.search(r"published \d+ samples", err), err
    _replayed.err = err
    return got


async def test_replay_takes_zenoh_and_the_prefix_from_config_env_and_flags(tmp_path):
    recorded = unique_prefix("rec")
    path = _recording(tmp_path / "small.mcap", recorded)
    async with Router() as router:
        session = await open_session(router.zport)
        try:
            # Only the config file says where Zenoh is (client of this router), and
            # nothing names a prefix: the recorded one stays (not `mcu`).
            toml = tmp_path / "replay.toml"
            toml.write_text(f'[zenoh]\nmode = "client"\nconnect = ["{endpoint(router.zport)}"]\n')
            got = await _replayed(session, str(path), "--speed", "3", "--config", str(toml))
            assert set(got) == {f"{recorded}/data"}, set(got)
            assert got[f"{recorded}/data"][-1] == 300 and len(got[f"{recorded}/data"]) > 250

            # The file by MCU_BRIDGE_CONFIG, with a prefix of its own; MCU_BRIDGE_PREFIX wins over it.
            from_env = unique_prefix("env")
            toml.write_text(f'prefix = "{unique_prefix("file")}"\n' + toml.read_text())
            env = {"MCU_BRIDGE_CONFIG": str(toml), "MCU_BRIDGE_PREFIX": from_env}
            got = await _replayed(session, str(path), "--speed", "3", env=env)
            assert set(got) == {f"{from_env}/data"} and len(got[f"{from_env}/data"]) > 250, set(got)

            # And the flag over both; MCU_BRIDGE_CONNECT over the file's endpoint (a dead port).
            flag = unique_prefix("flag")
            toml.write_text(f'prefix = "{unique_prefix("file")}"\n[zenoh]\nmode = "client"\nconnect = ["{endpoint(free_port())}"]\n')
            env["MCU_BRIDGE_CONNECT"] = endpoint(router.zport)
            got = await _replayed(session, str(path), "--speed", "3", "--prefix", flag, env=env)
            assert set(got) == {f"{flag}/data"} and len(got[f"{flag}/data"]) > 250, set(got)

            # A fleet's recording: the environment's prefix (the robot's setting)
            # does not merge its robots, and replay says so; --prefix does.
            r1, r2 = unique_prefix("robot1"), unique_prefix("robot2")
            fleet = _recording(tmp_path / "fleet.mcap", r1, 100, 10, r2)
            env = {"MCU_BRIDGE_PREFIX": from_env, "MCU_BRIDGE_CONNECT": endpoint(router.zport), "MCU_BRIDGE_MODE": "client"}
            got = await _replayed(session, str(fleet), "--speed", "3", env=env)
            assert set(got) == {f"{r1}/data", f"{r2}/data"}, set(got)
            assert "keeping the recorded prefixes" in _replayed.err and "would merge the 2 robots" in _replayed.err
            got = await _replayed(session, str(fleet), "--speed", "3", "--prefix", flag, env=env)
            assert set(got) == {f"{flag}/data"} and len(got[f"{flag}/data"]) > 150, set(got)  # both robots' samples
            # A pattern from an environment set up for watching a fleet: kept out, said.
            env["MCU_BRIDGE_PREFIX"] = "fleet/*"
            got = await _replayed(session, str(path), "--speed", "3", env=env)
            assert set(got) == {f"{recorded}/data"}, set(got)
            assert "'fleet/*' is a pattern to read" in _replayed.err
        finally:
            await asyncio.to_thread(session.close)


async def test_replay_listens_where_its_config_file_says(tmp_path):
    recorded = unique_prefix("rec")
    path = _recording(tmp_path / "small.mcap", recorded)
    port = free_port()
    mine = unique_prefix("file")
    toml = tmp_path / "robot.toml"
    toml.write_text(f'prefix = "{mine}"\n[zenoh]\nlisten = ["{endpoint(port)}"]\n')
    rp = await spawn(*CLI, "replay", str(path), "--speed", "0.5", "--config", str(toml))  # (6 s to subscribe in)
    try:
        got: list[int] = []
        session = None
        while session is None:  # it listens once its session is open
            try:
                session = await open_session(port)
            except Exception:
                assert rp.returncode is None, rp.log.text()
                await asyncio.sleep(0.05)
        sub = session.declare_subscriber(f"{mine}/data", lambda s: got.append(json.loads(s.attachment.to_bytes())["seq"]))
        assert await reap(rp, 30) == 0, rp.log.text()
        sub.undeclare()
        await asyncio.to_thread(session.close)
    finally:
        await reap(rp, 1)
    assert got and got[-1] == 300 and got == sorted(got), got[-5:]


async def test_replay_config_errors_are_one_line(tmp_path):
    path = _recording(tmp_path / "small.mcap", unique_prefix("rec"), samples=1)
    # A --listen of its own where the case allows one: a build that skipped the
    # check would not take the default port of this machine's bridge.
    free = ["--listen", endpoint(free_port())]
    missing = tmp_path / "missing.toml"
    code, _, err = await run_cli("replay", str(path), "--config", str(missing), *free)
    assert code == 2 and err == f"mcu-bridge: cannot read config file {missing}: No such file or directory\n", err
    bad = tmp_path / "bad.toml"
    bad.write_text("[zenoh\n")
    code, _, err = await run_cli("replay", str(path), *free, env={"MCU_BRIDGE_CONFIG": str(bad)})
    assert code == 2 and err.startswith(f"mcu-bridge: {bad}: not valid TOML") and err.count("\n") == 1, err
    code, _, err = await run_cli("replay", str(path), env={"MCU_BRIDGE_LISTEN": "tcp/127.0.0.1:notaport"})
    assert code == 2 and "'notaport'" in err and err.count("\n") == 1, err
    code, _, err = await run_cli("replay", str(path), *free, "--prefix", "fleet/*")
    assert code == 2 and "'fleet/*'" in err and err.count("\n") == 1, err
