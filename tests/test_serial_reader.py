"""The serial link reads on a thread of its own (serial_link._Reader), off
the event loop. These tests hold what that must not change: every byte read
once and in order, counters that are exact whatever the chunks, a port that
vanishes mid-read giving a reconnect and no second reader, a shutdown while
frames stream that ends the thread cleanly, and a bug in the read path that
ends the link instead of leaving one that looks alive and reads nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import random
import select
import threading
import types

import pytest
from harness import RunningBridge, query, raw_pty, until
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from mcu_bridge.daemon.serial_link import SerialLink
from mcu_bridge.protocol import (
    FrameDecoder,
    McuData,
    McuMagCalibrationData,
    McuPid,
    McuSerialNumber,
    encode_frame,
)
from mcu_bridge.protocol.messages import serial_number_string
from mcu_bridge.sim import VirtualMcu
from mcu_bridge.sim.random_frames import random_data

try:
    from . import streams as S
except ImportError:
    import streams as S

pytestmark = pytest.mark.timeout(120)


def readers() -> list[threading.Thread]:
    """The serial reader threads alive in this process."""
    return [t for t in threading.enumerate() if t.name == "serial-reader" and t.is_alive()]


def decoder_state(dec: FrameDecoder) -> tuple:
    return dict(dec.frames), dec.bytes_discarded, dec.resyncs, dec.revision, dec.buffered


class RecordingLink(SerialLink):
    """A SerialLink that keeps every chunk its reader handed over, the
    frames it delivered, and the thread each delivery ran on."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, on_frames=self._record, **kw)
        self.chunks: list[bytes] = []
        self.delivered: list = []
        self.threads: set[int] = set()
        self.rx: list[int] = []

    def _on_bytes(self, data: bytes) -> None:
        self.chunks.append(bytes(data))
        super()._on_bytes(data)

    def _record(self, frames: list, rx_ns: int) -> None:
        self.delivered += frames
        self.threads.add(threading.get_ident())
        self.rx.append(rx_ns)


@contextlib.asynccontextmanager
async def running(link: SerialLink):
    task = asyncio.create_task(link.run())
    try:
        await until(lambda: link.connected, 5, "the link open")
        yield task
    finally:
        await link.close()
        with contextlib.suppress(Exception):
            await asyncio.wait_for(task, 5)


async def _through_a_pty(chunks: list[bytes], pause_every: int) -> RecordingLink:
    master, slave, path = raw_pty()
    try:
        link = RecordingLink(path)
        async with running(link):
            for i, chunk in enumerate(chunks):
                if chunk:
                    os.write(master, chunk)  # (a few KiB at most: the pty takes it at once)
                if pause_every and i % pause_every == 0:
                    await asyncio.sleep(0.002)  # let the reader see some chunks apart
            total = sum(map(len, chunks))
            await until(lambda: link.bytes_in >= total, 5, f"{total} bytes read")
        return link
    finally:
        os.close(master)
        os.close(slave)


@given(S.streams(with_garbage=True, max_frames=6), st.data())
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
def test_counters_are_exact_over_a_stream_with_garbage(drawn, data):
    """Whatever chunks the reader thread got, its counters are those of a
    decoder fed the same chunks, each byte was read once and in order, and
    the frames delivered are the stream's, all from one thread that is not
    the event loop's."""
    stream, real, starts = drawn
    assume(S.unambiguous(stream, starts))
    chunks = data.draw(S.chunkings(stream))
    pause_every = data.draw(st.sampled_from([0, 1, 3]))

    async def scenario():
        link = await _through_a_pty(chunks, pause_every)
        return link, threading.get_ident()

    link, loop_thread = asyncio.run(scenario())
    assert b"".join(link.chunks) == stream
    assert link.bytes_in == len(stream)
    ref = FrameDecoder()
    expected = [f for c in link.chunks for f in ref.feed(c)]
    assert link.delivered == expected == real
    assert decoder_state(link.decoder) == decoder_state(ref)
    assert len(link.threads) == 1 and loop_thread not in link.threads
    assert link.rx == sorted(link.rx)


def _reply_frames(rng: random.Random) -> list:
    def floats(n):
        return [rng.uniform(-100, 100) for _ in range(n)]

    a, b, c = (rng.randrange(2**32) for _ in range(3))
    rows = lambda: [floats(4) for _ in range(3)]  # noqa: E731
    return [
        McuSerialNumber(serial_number_string(a, b, c), a, b, c),
        McuPid(floats(3), rows(), rows(), rows(), floats(4)),
        McuMagCalibrationData(floats(3), floats(3), floats(9)),
    ]


async def test_status_counters_are_exact_after_a_stream_with_garbage(monkeypatch):
    """The status document, read on the loop, gives the reader thread's
    counts exactly: frames by type, bytes discarded, resyncs, frames
    published; and every McuData the decoder found was published once, in
    order. The reference is a decoder fed the very chunks the reader read."""
    rng = random.Random(51)
    stream = bytearray()
    for seq in range(600):
        roll = rng.random()
        if roll < 0.25:
            stream += rng.randbytes(rng.randrange(1, 300))
        elif roll < 0.3:
            stream += encode_frame(random_data(rng, 10**8 + seq))[: rng.randrange(3, 115)]  # cut short
        if roll > 0.97:
            stream += encode_frame(rng.choice(_reply_frames(rng)))
        stream += encode_frame(random_data(rng, seq))
    stream = bytes(stream)
    chunks: list[bytes] = []
    real_on_bytes = SerialLink._on_bytes

    def recording(self, data):
        chunks.append(bytes(data))
        real_on_bytes(self, data)

    monkeypatch.setattr(SerialLink, "_on_bytes", recording)
    master, slave, path = raw_pty()
    try:
        # "block": every sample reaches this in-process subscriber however
        # fast the stream goes (the point here is counting, not congestion).
        async with RunningBridge(path, motion_timeout=0, data_congestion="block") as rb:
            await until(lambda: rb.bridge.link is not None and rb.bridge.link.connected, 5, "the link open")
            with rb.subscribe("data", maxlen=len(stream)) as sub:
                # A put made before the subscription reached the bridge is
                # not delivered: marker frames until one arrives, first.
                marker = 10**9
                while True:
                    os.write(master, encode_frame(random_data(rng, marker)))
                    try:
                        if json.loads((await sub.next(0.5)).payload.to_bytes())["response_time"] == marker:
                            break
                    except asyncio.TimeoutError:
                        pass
                await until(lambda: sum(rb.bridge.link.decoder.frames.values()) == rb.bridge.publisher.frames_published,
                            5, "the markers published")
                sub._items.clear()
                chunks.clear()
                before = dict(rb.bridge.link.decoder.frames), rb.bridge.publisher.frames_published
                writer = threading.Thread(target=_write_all, args=(master, stream, rng.randrange(2**32)), daemon=True)
                writer.start()
                await until(lambda: b"".join(chunks).endswith(stream), 15, "the whole stream read")
                writer.join(5)
                ref = FrameDecoder()
                frames = [f for c in chunks for f in ref.feed(c)]
                data_frames = [f for f in frames if type(f) is McuData]
                got = []
                while len(got) < len(data_frames):
                    got.append(json.loads((await sub.next(5)).payload.to_bytes())["response_time"])
            assert got == [f.response_time for f in data_frames]
            await until(lambda: rb.bridge.publisher.frames_published - before[1] == len(frames), 5, "every frame published")
            ok, status = await query(rb.session, f"{rb.prefix}/status")
            assert ok
            assert b"".join(chunks) == stream
            assert {k: v - before[0][k] for k, v in status["frames"].items()} == dict(ref.frames)
            assert (status["bytes_discarded"], status["resyncs"]) == (ref.bytes_discarded, ref.resyncs)
            assert status["frames_published"] - before[1] == len(frames) == sum(ref.frames.values())
            assert status["publishes_dropped"] == 0
            assert ref.frames["D"] >= 600 and ref.bytes_discarded > 0
            assert {k: v for k, v in ref.frames.items() if k != "D"} != {"S": 0, "P": 0, "G": 0}
    finally:
        os.close(master)
        os.close(slave)


def _write_all(fd: int, data: bytes, seed: int) -> None:
    """Write `data` to a pty master in chunks of random sizes (blocking
    writes: the pty takes what the reader has read)."""
    rng = random.Random(seed)
    os.set_blocking(fd, True)
    view = memoryview(data)
    i = 0
    while i < len(view):
        i += os.write(fd, view[i : i + rng.randrange(1, 2048)])


async def test_the_port_yanked_mid_read_ends_its_reader_and_the_link_reconnects(tmp_path, caplog):
    """The device vanishes while frames stream at 1 kHz, three times: each
    time the reader thread ends (EIO / end of file), the link says why and
    reconnects when the port is back, with exactly one reader."""
    caplog.set_level(logging.WARNING, logger="mcu_bridge.daemon.serial_link")

    def downs() -> list[str]:
        return [r.getMessage() for r in caplog.records if r.getMessage().startswith("serial link down")]

    port = tmp_path / "lgdxrobot2"
    before = len(readers())
    async with VirtualMcu(link=port, seed=52, rate_hz=1000) as mcu, RunningBridge(port, motion_timeout=0) as rb:
        await rb.wait_connected()
        link = rb.bridge.link
        assert len(readers()) == before + 1
        with rb.subscribe("data") as sub:
            for cycle in range(1, 4):
                await sub.next(5)  # frames are streaming
                mcu.unplug()
                await until(lambda: not link.connected, 5, "the link down")
                said = downs()
                assert len(said) == cycle and ("read failed" in said[-1] or "end of file" in said[-1]), said
                await until(lambda: len(readers()) == before, 5, "the reader thread gone")
                await mcu.replug()
                await until(lambda: link.connected and link.telemetry_since_connect, 10, "the link back with telemetry")
                assert link.reconnects == cycle
                assert len(readers()) == before + 1
                sub._items.clear()
                await sub.next(5)  # and published again
    await until(lambda: len(readers()) == before, 5, "no reader thread after the shutdown")


async def test_a_shutdown_while_frames_stream_ends_the_reader_without_an_error(caplog):
    """Frames pour in as fast as the pty takes them while the bridge shuts
    down: the reader thread ends, nothing raises (RunningBridge fails on an
    exception or a shutdown over 5 s), and nothing is logged as an error,
    on the loop or in the thread."""
    caplog.set_level(logging.WARNING)
    loop = asyncio.get_running_loop()
    loop_errors: list[dict] = []
    loop.set_exception_handler(lambda _loop, context: loop_errors.append(context))
    before = len(readers())
    master, slave, path = raw_pty()
    stop = threading.Event()
    frames = b"".join(encode_frame(random_data(random.Random(53), i)) for i in range(64))

    def flood():
        while not stop.is_set():
            try:
                os.write(master, frames)
            except BlockingIOError:
                stop.wait(0.0005)
            except OSError:
                return

    writer = threading.Thread(target=flood, daemon=True)
    try:
        async with RunningBridge(path, motion_timeout=0) as rb:
            await until(lambda: rb.bridge.link is not None and rb.bridge.link.connected, 5, "the link open")
            writer.start()
            await until(lambda: rb.bridge.link.decoder.frames["D"] > 2000, 10, "frames streaming")
            assert len(readers()) == before + 1
        await until(lambda: len(readers()) == before, 5, "the reader thread gone")
        assert rb.bridge.link._transport is None and not rb.bridge.link.connected
    finally:
        stop.set()
        writer.join(5) if writer.is_alive() else None
        loop.set_exception_handler(None)
        os.close(master)
        os.close(slave)
    assert loop_errors == []
    bad = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert bad == [], [r.getMessage() for r in bad]


async def test_a_bug_in_the_read_path_ends_the_link_with_it():
    """An exception from the frame consumer on the reader thread must not
    leave a link that looks up and reads nothing: run() raises it (as it
    raises a writer task's), and the thread is gone."""
    master, slave, path = raw_pty()
    before = len(readers())

    class Boom(Exception):
        pass

    def on_frames(frames, rx_ns):
        raise Boom("a consumer bug")

    try:
        link = SerialLink(path, on_frames=on_frames)
        task = asyncio.create_task(link.run())
        await until(lambda: link.connected, 5, "the link open")
        os.write(master, encode_frame(random_data(random.Random(54), 1)))
        with pytest.raises(Boom):
            await asyncio.wait_for(task, 5)
        assert not link.connected
        await until(lambda: len(readers()) == before, 5, "the reader thread gone")
    finally:
        os.close(master)
        os.close(slave)


# --- a stall is the reader's to tell -------------------------------------------


async def test_frames_streaming_wake_the_status_loop_for_nothing_but_its_interval():
    """The stall deadline is no wake-up on the loop any more: while frames
    stream, the status loop (10 s interval here) does not wake at all over
    a window of 150 frames (it woke every 0.5 s to look for a stall)."""
    async with VirtualMcu(seed=57, rate_hz=100) as mcu, RunningBridge(mcu.path, status_interval=10.0) as rb:
        await rb.wait_connected()
        link = rb.bridge.link
        await until(lambda: link.telemetry_since_connect, 10, "telemetry")
        wakes = []
        real = rb.bridge.reporter.poll_links

        def counting() -> None:
            wakes.append(link.decoder.frames["D"])
            real()

        rb.bridge.reporter.poll_links = counting
        start = link.decoder.frames["D"]
        await until(lambda: link.decoder.frames["D"] >= start + 150, 15, "150 more frames")
        assert wakes == [], wakes
        assert not rb.bridge.reporter.stalled


async def test_a_stall_is_told_while_only_garbage_comes():
    """Bytes that hold no frame are no telemetry: the reader tells the stall
    all the same, about STALL_AFTER after the last frame, and the next
    frame ends it."""
    from mcu_bridge.daemon.status_reporter import STALL_AFTER

    master, slave, path = raw_pty()
    rng = random.Random(58)
    try:
        async with RunningBridge(path, motion_timeout=0, status_interval=10.0) as rb:
            await until(lambda: rb.bridge.link is not None and rb.bridge.link.connected, 5, "the link open")
            link = rb.bridge.link
            with rb.subscribe("status") as sub:
                for seq in range(5):
                    os.write(master, encode_frame(random_data(rng, seq)))
                await until(lambda: link.decoder.frames["D"] == 5, 5, "5 frames")
                garbage = bytes(rng.randrange(0, 0xAA) for _ in range(64))  # no header byte in it
                deadline = asyncio.get_running_loop().time() + 5
                while True:
                    assert asyncio.get_running_loop().time() < deadline, "no stall told within 5 s of garbage"
                    os.write(master, garbage)
                    try:
                        st = json.loads((await sub.next(0.05)).payload.to_bytes())
                    except asyncio.TimeoutError:
                        continue
                    if st["stalled"]:
                        break
                assert STALL_AFTER <= st["last_frame_age_s"] < STALL_AFTER + 1.0, st["last_frame_age_s"]
                assert st["bytes_discarded"] > 0 and st["frames"]["D"] == 5
                os.write(master, encode_frame(random_data(rng, 5)))
                while st["stalled"]:
                    st = json.loads((await sub.next(5)).payload.to_bytes())
                assert st["frames"]["D"] == 6
    finally:
        os.close(master)
        os.close(slave)


async def test_while_frames_stream_the_reader_blocks_in_read_not_in_poll(monkeypatch):
    """One system call per chunk, as the shortest relay makes: while bytes
    keep coming the reader blocks in read() (VTIME bounds it) and polls
    only once it has gone a VTIME without any."""
    from mcu_bridge.daemon import serial_link

    polls = []

    class CountingPoll:
        def __init__(self) -> None:
            self._p = select.poll()

        def register(self, *a) -> None:
            self._p.register(*a)

        def poll(self, *a):
            polls.append(a)
            return self._p.poll(*a)

    monkeypatch.setattr(serial_link, "select", types.SimpleNamespace(**{**vars(select), "poll": CountingPoll}))
    master, slave, path = raw_pty()
    rng = random.Random(59)
    frames = [encode_frame(random_data(rng, i)) for i in range(300)]
    stop = threading.Event()

    def paced():
        for f in frames:  # about 1 kHz, one frame per write
            if stop.wait(0.001):
                return
            os.write(master, f)

    try:
        link = RecordingLink(path)
        async with running(link):
            writer = threading.Thread(target=paced, daemon=True)
            writer.start()
            await until(lambda: len(link.delivered) == len(frames), 15, "every frame read")
            writer.join(5)
        assert len(link.chunks) >= 100  # (the writer's pace, whatever the machine's load merges)
        # The first poll waits for the first bytes; a loaded machine's pause
        # over a VTIME between two writes costs one more.
        assert len(polls) <= 1 + len(link.chunks) // 10, (len(polls), len(link.chunks))
    finally:
        stop.set()
        os.close(master)
        os.close(slave)


async def test_a_reader_thread_that_hangs_still_shows_as_a_stall():
    """The reader tells a stall, but a reader that hangs (a consumer call
    that never returns) tells nothing: the status still says stalled, on
    its next publication, from the time of the last frame."""
    from mcu_bridge.daemon.status_reporter import STALL_AFTER

    master, slave, path = raw_pty()
    rng = random.Random(59)
    release = threading.Event()
    try:
        async with RunningBridge(path, motion_timeout=0, status_interval=0.5) as rb:
            await until(lambda: rb.bridge.link is not None and rb.bridge.link.connected, 5, "the link open")
            link = rb.bridge.link
            for seq in range(3):
                os.write(master, encode_frame(random_data(rng, seq)))
            await until(lambda: link.decoder.frames["D"] == 3, 5, "3 frames")
            publish = link.on_frames

            def hang(frames, rx_ns):  # on the reader thread: it stops there
                release.wait(30)
                publish(frames, rx_ns)

            link.on_frames = hang
            with rb.subscribe("status") as sub:
                os.write(master, encode_frame(random_data(rng, 3)))
                await until(lambda: link.decoder.frames["D"] == 4, 5, "the frame that hangs the reader")
                for seq in range(4, 8):  # read by nobody now
                    os.write(master, encode_frame(random_data(rng, seq)))
                deadline = asyncio.get_running_loop().time() + 10
                while True:
                    st = json.loads((await sub.next(5)).payload.to_bytes())
                    if st["stalled"]:
                        break
                    assert asyncio.get_running_loop().time() < deadline, "a hung reader never showed as a stall"
                assert st["last_frame_age_s"] >= STALL_AFTER and st["state"] == "connected", st
            release.set()
    finally:
        release.set()
        os.close(master)
        os.close(slave)
