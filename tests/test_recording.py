"""`record` and `replay` as real processes: an MCAP file written from a
live bridge and read back with the `mcap` library (every sample, every
schema, log time = rx_ns, the sequence numbers, liveliness), then
republished with its original timing (within 5 %) under another prefix."""

from __future__ import annotations

import asyncio
import json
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
from procs import Daemon, reap, run, run_cli, spawn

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
