"""The benchmark's baselines and pty writers do what RESULTS.md says they do:
the relay publishes the bridge's payload byte for byte, and the dropping
writer drops whole frames (never half of one) when the pty is full."""

from __future__ import annotations

import contextlib
import os
import random
import select
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest
import zenoh
from harness import client_config, free_port, unique_prefix

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import _bare  # noqa: E402
import _pty  # noqa: E402

from mcu_bridge.protocol import FrameDecoder, InverseKinematics  # noqa: E402


def test_relay_payload_is_the_bridge_payload():
    dec = FrameDecoder()
    frames = _pty.template_frames()
    for seq, raw in enumerate(frames):
        raw = bytearray(raw)
        _pty.SEQ.pack_into(raw, 3, seq * 7919)
        (frame,) = dec.feed(bytes(raw))
        assert _bare.relay_payload(bytes(raw), 0) == msgspec.json.encode(frame)


def test_relay_payload_refuses_what_is_not_a_frame():
    raw = _pty.template_frames()[0]
    assert _bare.relay_payload(b"\x00" + raw, 0) is None  # not at a header
    assert _bare.relay_payload(raw[:-1] + b"\x00", 0) is None  # no trailer
    assert _bare.relay_payload(raw[:2] + b"S" + raw[3:], 0) is None  # another type


def test_dropping_writer_drops_whole_frames_when_the_reader_is_slow():
    with _pty.Pty() as pty:
        got = bytearray()
        done = threading.Event()

        def slow_reader():
            fd = os.open(pty.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
            try:
                while not done.is_set():
                    try:
                        got.extend(os.read(fd, 4096))
                    except BlockingIOError:
                        pass
                    time.sleep(0.01)  # far slower than the writer: the pty fills up
                end = time.monotonic() + 5
                while time.monotonic() < end:  # then take the rest
                    try:
                        data = os.read(fd, 65536)
                    except BlockingIOError:
                        if not done.wait(0.05):
                            continue
                        data = b""
                    if not data:
                        break
                    got.extend(data)
            finally:
                os.close(fd)

        reader = threading.Thread(target=slow_reader)
        reader.start()
        try:
            count = 3000
            sent = pty.write_paced(0, count, rate=30000.0, drop=True)
        finally:
            done.set()
            reader.join(10)
        assert pty.frames_dropped > 0, "the pty never filled up: the test did not test dropping"
        assert len(sent) + pty.frames_dropped == count
        assert pty.bytes_written == _pty.FRAME_LEN * len(sent)  # whole frames only
        frames = FrameDecoder().feed(bytes(got))
        assert [f.response_time for f in frames] == sorted(sent)  # every written frame arrives whole, in order


def test_blocking_writer_never_drops():
    with _pty.Pty() as pty:
        got = bytearray()
        stop = threading.Event()

        def reader():
            fd = os.open(pty.path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
            try:
                while not stop.is_set() or len(got) < 500 * _pty.FRAME_LEN:
                    try:
                        got.extend(os.read(fd, 65536))
                    except BlockingIOError:
                        time.sleep(0.005)
                    if stop.is_set() and len(got) >= 500 * _pty.FRAME_LEN:
                        break
            finally:
                os.close(fd)

        th = threading.Thread(target=reader)
        th.start()
        try:
            sent = pty.write_paced(0, 500, rate=50000.0)
        finally:
            stop.set()
            th.join(10)
        assert len(sent) == 500 and pty.frames_dropped == 0
        assert [f.response_time for f in FrameDecoder().feed(bytes(got))] == list(range(500))



def _read_master(pty: _pty.Pty, want: int, wait: float) -> bytes:
    """What the relay wrote to the pty: until `want` bytes came, or `wait`
    seconds passed."""
    got = b""
    deadline = time.monotonic() + wait
    while len(got) < want and (left := deadline - time.monotonic()) > 0:
        select.select([pty.master], [], [], left)
        with contextlib.suppress(BlockingIOError):
            got += os.read(pty.master, 4096)
    return got


@pytest.mark.parametrize("loop", [False, True], ids=["command-relay", "loop-relay"])
def test_command_relays_write_the_bridges_bytes_and_reply(loop):
    """The command relay and the loop relay (`--loop`) are fair baselines
    only if they do the bridge's work: each valid get is one write of the
    bridge's 15 bytes, then an ok reply; an invalid one (or none at all) is
    refused and writes nothing; both end with exit code 0 on SIGTERM. (Which
    thread writes and which replies is the loop relay's code, read in
    _bare.py: nothing outside the process can see it.)"""
    port, key = free_port(), f"{unique_prefix('relay')}/cmd/inverse_kinematics"
    with _pty.Pty() as pty:
        args = [sys.executable, _bare.__file__, "queryable", "--listen", str(port), "--key", key, "--pty", pty.path]
        proc = subprocess.Popen(args + (["--loop"] if loop else []), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout.readline().strip() == "ready", proc.stderr.read() if proc.poll() is not None else ""
            session = zenoh.open(client_config(port))
            try:
                rng = random.Random()
                for i in range(60):
                    cmd = InverseKinematics(*(struct.unpack("<f", struct.pack("<f", rng.uniform(-2, 2)))[0] for _ in range(3)))
                    replies = list(session.get(key, payload=msgspec.json.encode(cmd), timeout=5))
                    assert len(replies) == 1 and replies[0].ok is not None, replies
                    assert msgspec.json.decode(replies[0].ok.payload.to_bytes())["ok"] is True
                    want = cmd.encode()
                    # The bridge's bytes; anything more would show in the next read, or in the last.
                    assert _read_master(pty, len(want), 5.0) == want, i
                for bad in (b'{"x": 1.0}', b"not json", b'{"x": 1e39, "y": 0, "rotation": 0}',
                            b'{"x": "1", "y": 0, "rotation": 0}'):
                    replies = list(session.get(key, payload=bad, timeout=5))
                    assert len(replies) == 1 and replies[0].err is not None, (bad, replies)
                replies = list(session.get(key, timeout=5))  # no payload at all
                assert len(replies) == 1 and replies[0].err is not None, replies
                assert _read_master(pty, 1, 0.2) == b""  # nothing written for a refused request
            finally:
                session.close()
        finally:
            proc.terminate()
            rc = proc.wait(10)
        assert rc == 0, proc.stderr.read()
