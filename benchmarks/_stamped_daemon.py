"""The daemon with time stamps along the command path, for the query profile.

    MCU_BENCH_STAMPS=FILE python benchmarks/_stamped_daemon.py run ARGS...

Runs `mcu_bridge.cli.main.main` unchanged except that a few of the bridge's
functions are wrapped to note CLOCK_MONOTONIC ns (system-wide on Linux, so
comparable with the querier's stamps) when a command passes them:

  thread   the queryable callback starts, on a Zenoh thread
           (CommandServer._on_command_query; in older daemons the callback
           that zenoh_glue.on_loop made for a command's queryable)
  loop     CommandServer._on_command (_on_query, or Bridge._on_query in
           older daemons) starts on the event loop (the hand-off is done)
  parse    parse_request is called (on the Zenoh thread, or in older
           daemons on the loop)
  parsed   parse_request returned (JSON parsed and validated)
  task     the router gets the command: the query's task starts
           (Bridge._serve, older daemons) or CommandRouter.start is called
  send     SerialLink.submit (or .send) is called (the router has checked it)
  write    the serial transport's write() starts (submit() or the writer task has it)
  written  write() returned (the bytes are in the pty)
  reply    CommandServer._reply (or Bridge._reply) starts (the write drained,
           the router returned)
  reply_thread  the reply starts on a reply thread (where replies go
           through a thread pool: command_server._send_reply, or bridge._send_reply)
  replied  query.reply returned

A stage whose function is not found (the code moved) is left out. The
stamps are written to FILE as JSON, [[stage, ns], ...] in order, when the
daemon exits.

    MCU_BENCH_FRAME_STAMPS=FILE python benchmarks/_stamped_daemon.py run ARGS...

stamps each frame's way through the thread that reads the serial port
instead, in that thread's CPU time (time.thread_time_ns: what each stage
costs, not how long it waited). In a daemon with a serial reader thread
(serial_link._Reader): its reads (os.read, in and out: while frames
stream they block) and its poll() in and out, FrameDecoder.feed in and
out, FramePublisher.on_frames in and out, and the put (FramePublisher._put)
in and out. In older daemons, which read on the event loop: the
selector's select() in and out, the transport's read callback in and out,
FrameDecoder.feed, FramePublisher.on_frames (Bridge._on_frames in older
still) and the put (FramePublisher._put, or Bridge._put). `frame_profile`
turns them into per-stage medians. The wrappers cost a few µs each: the
profile says where the time goes, the plain daemon (resources.py) says
what it costs.
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import sys
import threading
import time
from pathlib import Path

# MCU_BENCH_ROOT: profile another checkout of the bridge (run.py --before).
sys.path.insert(0, os.environ.get("MCU_BENCH_ROOT") or str(Path(__file__).resolve().parent.parent))

STAMPS: list = []
_mono = time.monotonic_ns


def _note(stage: str) -> None:
    STAMPS.append((stage, _mono()))


FRAME_STAMPS: list = []
_cpu = time.thread_time_ns


def _note_cpu(stage: str) -> None:
    FRAME_STAMPS.append((stage, _cpu()))


def _wrap(owner, name: str, before: str | None = None, after: str | None = None, note=None) -> None:
    _note = note or globals()["_note"]
    fn = getattr(owner, name, None)
    if fn is None:
        return
    if getattr(fn, "__code__", None) is not None and fn.__code__.co_flags & 0x80:  # a coroutine function

        @functools.wraps(fn)
        async def awrapper(*a, **kw):
            if before:
                _note(before)
            return await fn(*a, **kw)

        setattr(owner, name, awrapper)
        return

    @functools.wraps(fn)
    def wrapper(*a, **kw):
        if before:
            _note(before)
        try:
            return fn(*a, **kw)
        finally:
            if after:
                _note(after)

    setattr(owner, name, wrapper)


def _daemon_module(name: str):
    """mcu_bridge.daemon.<name>, or None in a checkout without it."""
    import importlib

    try:
        return importlib.import_module(f"mcu_bridge.daemon.{name}")
    except ImportError:
        return None


def _stamp_thread(make_callback):
    """Wrap a queryable-callback factory so a command query notes `thread`."""

    def wrapped(*a):
        cb = make_callback(*a)
        handler, args = a[1], a[2:]  # (loop or bridge, handler, *args)
        if getattr(handler, "__name__", "") != "_on_query" or not args or args[0] is None:
            return cb

        def stamped(obj):
            _note("thread")
            cb(obj)

        return stamped

    return wrapped


def install() -> None:
    from mcu_bridge.daemon import bridge, router, serial_link

    # Where the query path lives: the command server, or (older daemons)
    # the Bridge itself.
    server = _daemon_module("command_server")
    owner, where = (server.CommandServer, server) if server is not None else (bridge.Bridge, bridge)
    if server is not None and hasattr(owner, "_on_command_query"):
        # One `cmd/**` queryable whose callback (on the Zenoh thread) sorts
        # the query and hands it to the loop's _on_command.
        _wrap(owner, "_on_command_query", before="thread")
        _wrap(owner, "_on_command", before="loop")
    elif server is not None:  # its queryable callbacks come from zenoh_glue.on_loop(loop, handler, *args)
        server.on_loop = _stamp_thread(server.on_loop)
    else:  # Bridge._zenoh_callback(self, handler, *args)
        bridge.Bridge._zenoh_callback = _stamp_thread(bridge.Bridge._zenoh_callback)
    _wrap(owner, "_on_query", before="loop")
    _wrap(where, "parse_request", before="parse", after="parsed")
    _wrap(owner, "_serve", before="task")  # daemons that start a task per query
    _wrap(router.CommandRouter, "start", before="task")  # daemons that start the command in _on_query
    _wrap(serial_link.SerialLink, "submit", before="send")
    _wrap(serial_link.SerialLink, "send", before="send")  # (first stamp wins where send calls submit)
    _wrap(serial_link._SerialTransport, "write", before="write", after="written")
    if hasattr(where, "_send_reply"):  # replies sent from a thread pool
        _wrap(owner, "_reply", before="reply")
        _wrap(where, "_send_reply", before="reply_thread", after="replied")
    else:
        _wrap(owner, "_reply", before="reply", after="replied")


class _StampedPoll:
    """select.poll() whose poll() notes poll_in and poll_out (the reader
    thread makes its poller from the `select` its module sees)."""

    def __init__(self) -> None:
        import select

        self._poller = select.poll()

    def register(self, *a) -> None:
        self._poller.register(*a)

    def poll(self, *a):
        _note_cpu("poll_in")
        try:
            return self._poller.poll(*a)
        finally:
            _note_cpu("poll_out")


def install_frames() -> None:
    import select
    import selectors
    import types

    from mcu_bridge.daemon import bridge, serial_link
    from mcu_bridge.protocol import decoder

    n = _note_cpu
    if hasattr(serial_link, "_Reader"):  # the read path on a thread of its own
        serial_link.select = types.SimpleNamespace(**{**vars(select), "poll": _StampedPoll})
        real_read = os.read

        def read(fd, size):
            if threading.current_thread().name != "serial-reader":
                return real_read(fd, size)
            n("tread_in")
            try:
                return real_read(fd, size)
            finally:
                n("tread_out")

        serial_link.os = types.SimpleNamespace(**{**vars(os), "read": read})
    else:  # the read path on the event loop
        _wrap(selectors.EpollSelector, "select", before="select_in", after="select_out", note=n)
        _wrap(serial_link._SerialTransport, "_read_ready", before="read_in", after="read_out", note=n)
    _wrap(decoder.FrameDecoder, "feed", before="feed_in", after="feed_out", note=n)
    publisher = _daemon_module("publisher")
    if publisher is not None:  # the frame publisher, bound by the Bridge at its start
        _wrap(publisher.FramePublisher, "on_frames", before="frames_in", after="frames_out", note=n)
        _wrap(publisher.FramePublisher, "_put", before="put_in", after="put_out", note=n)
        declare = publisher.FramePublisher.declare

        def stamped_declare(self, *a, **kw):
            declare(self, *a, **kw)
            put = getattr(self, "_data_put", None)  # McuData's put, called directly where it never blocks
            if put is not None:

                def data_put(*pa, **pkw):
                    n("put_in")
                    try:
                        return put(*pa, **pkw)
                    finally:
                        n("put_out")

                self._data_put = data_put

        publisher.FramePublisher.declare = stamped_declare
    else:  # older daemons: the Bridge itself
        _wrap(bridge.Bridge, "_on_frames", before="frames_in", after="frames_out", note=n)
        _wrap(bridge.Bridge, "_put", before="put_in", after="put_out", note=n)


#: The total's label, the same for both read paths, so a before/after table pairs them.
TOTAL = "total per frame on the thread that reads the port"

# (label, from, to): one frame's way through the event-loop thread (older daemons).
LOOP_SPANS = [
    ("select(): epoll_wait and the wake-up", "select_in", "select_out"),
    ("asyncio: events -> the transport's read callback", "select_out", "read_in"),
    ("os.read and the hand-over to the decoder", "read_in", "feed_in"),
    ("FrameDecoder.feed", "feed_in", "feed_out"),
    ("decoder -> on_frames", "feed_out", "frames_in"),
    ("JSON encode, sequence, attachment", "frames_in", "put_in"),
    ("Zenoh put", "put_in", "put_out"),
    ("after the put, back out of the read callback", "put_out", "read_out"),
    ("asyncio: back to the next select()", "read_out", "select_in"),
]
# ... through the serial reader thread while frames stream (one blocking read per chunk) ...
READ_SPANS = [
    ("os.read: waiting for the port, and the wake-up", "tread_in", "tread_out"),
    ("the hand-over to the decoder", "tread_out", "feed_in"),
    ("FrameDecoder.feed", "feed_in", "feed_out"),
    ("decoder -> on_frames", "feed_out", "frames_in"),
    ("JSON encode, sequence, attachment", "frames_in", "put_in"),
    ("Zenoh put", "put_in", "put_out"),
    ("after the put, back to the next read", "put_out", "tread_in"),
]
# ... and through a reader thread that polled before each read (the first of them).
THREAD_SPANS = [
    ("poll(): waiting for the port, and the wake-up", "poll_in", "poll_out"),
    ("os.read and the hand-over to the decoder", "poll_out", "feed_in"),
    ("FrameDecoder.feed", "feed_in", "feed_out"),
    ("decoder -> on_frames", "feed_out", "frames_in"),
    ("JSON encode, sequence, attachment", "frames_in", "put_in"),
    ("Zenoh put", "put_in", "put_out"),
    ("after the put, back to the next poll()", "put_out", "poll_in"),
]


def frame_profile(stamps: list, skip: int = 50) -> list[dict]:
    """Per-stage CPU medians (us) over the frames that went the whole way
    (one wait, one read, exactly one put, back to the next wait), after the
    first `skip`. The read path is the reader thread's where the stamps
    have its reads or its poll(), else the event loop's."""
    import collections
    import statistics

    counts = collections.Counter(stage for stage, _ in stamps)
    if counts["tread_in"] and counts["poll_in"] < counts["tread_in"] / 2:  # blocking reads on the reader thread
        wait_in, wait_out, whole, spans = "tread_in", "tread_out", "frames_out", READ_SPANS
    elif counts["poll_in"]:  # a poll() before each read on the reader thread
        wait_in, wait_out, whole, spans = "poll_in", "poll_out", "frames_out", THREAD_SPANS
    else:  # the event loop's read callback
        wait_in, wait_out, whole, spans = "select_in", "select_out", "read_out", LOOP_SPANS
    frames = []
    cur: dict = {}
    prev_wait: tuple | None = None
    for stage, ns in stamps:
        if stage == wait_in:
            if cur.get(whole) is not None and cur.get("puts") == 1:
                cur[wait_in] = ns
                frames.append(cur)
            cur = {}
            prev_wait = (stage, ns)
            continue
        if stage == wait_out and prev_wait is not None:
            cur = {"wait_in0": prev_wait[1], wait_out: ns, "puts": 0}
            continue
        if stage == "put_in":
            cur["puts"] = cur.get("puts", 0) + 1
        cur.setdefault(stage, ns)
    frames = frames[skip:]
    rows = []
    for label, a, b in spans:
        a = "wait_in0" if a == wait_in else a
        v = [f[b] - f[a] for f in frames if a in f and b in f]
        rows.append({"span": label, "n": len(v), "p50_us": round(statistics.median(v) / 1e3, 1) if v else None})
    totals = [f[wait_in] - f["wait_in0"] for f in frames]
    rows.append({"span": TOTAL, "n": len(totals),
                 "p50_us": round(statistics.median(totals) / 1e3, 1) if totals else None})
    return rows


def main() -> int:
    out = os.environ.get("MCU_BENCH_STAMPS")
    if out:
        atexit.register(lambda: Path(out).write_text(json.dumps(STAMPS)))
    frames_out = os.environ.get("MCU_BENCH_FRAME_STAMPS")
    if frames_out:
        atexit.register(lambda: Path(frames_out).write_text(json.dumps(FRAME_STAMPS[-50000:])))
        install_frames()
    install()
    from mcu_bridge.cli.main import main as cli_main

    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
