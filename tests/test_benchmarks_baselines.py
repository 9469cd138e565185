"""The benchmark's baselines and pty writers do what RESULTS.md says they do:
the relay publishes the bridge's payload byte for byte, and the dropping
writer drops whole frames (never half of one) when the pty is full."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import msgspec

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "benchmarks"))

import _bare  # noqa: E402
import _pty  # noqa: E402

from mcu_bridge.protocol import FrameDecoder  # noqa: E402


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
