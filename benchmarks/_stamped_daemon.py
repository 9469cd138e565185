"""The daemon with time stamps along the command path, for the query profile.

    MCU_BENCH_STAMPS=FILE python benchmarks/_stamped_daemon.py run ARGS...

Runs `mcu_bridge.cli.main` unchanged except that a few of the bridge's
functions are wrapped to note CLOCK_MONOTONIC ns (system-wide on Linux, so
comparable with the querier's stamps) when a command passes them:

  thread   the queryable callback starts, on a Zenoh thread
  loop     Bridge._on_query starts on the event loop (the hand-off is done)
  parsed   parse_request returned (JSON parsed and validated)
  task     the query's task starts (Bridge._serve)
  send     SerialLink.send is called (the router has checked the command)
  write    the serial transport's write() starts (the writer task has it)
  written  write() returned (the bytes are in the pty)
  reply    Bridge._reply starts (the write drained, the router returned)
  reply_thread  the reply starts on a reply thread (where replies go
           through a thread pool: bridge._send_reply)
  replied  query.reply returned

A stage whose function is not found (the code moved) is left out. The
stamps are written to FILE as JSON, [[stage, ns], ...] in order, when the
daemon exits. The wrappers cost a few µs each: the profile says where the
time goes, the plain daemon (query.py) says how long it takes.
"""

from __future__ import annotations

import atexit
import functools
import json
import os
import sys
import time
from pathlib import Path

# MCU_BENCH_ROOT: profile another checkout of the bridge (run.py --before).
sys.path.insert(0, os.environ.get("MCU_BENCH_ROOT") or str(Path(__file__).resolve().parent.parent))

STAMPS: list = []
_mono = time.monotonic_ns


def _note(stage: str) -> None:
    STAMPS.append((stage, _mono()))


def _wrap(owner, name: str, before: str | None = None, after: str | None = None) -> None:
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


def install() -> None:
    from mcu_bridge import bridge, serial_link

    B = bridge.Bridge
    orig_cb = B._zenoh_callback

    def _zenoh_callback(self, handler, *args):
        cb = orig_cb(self, handler, *args)
        if getattr(handler, "__name__", "") != "_on_query" or not args or args[0] is None:
            return cb

        def stamped(obj):
            _note("thread")
            cb(obj)

        return stamped

    B._zenoh_callback = _zenoh_callback
    _wrap(B, "_on_query", before="loop")
    _wrap(bridge, "parse_request", after="parsed")
    _wrap(B, "_serve", before="task")
    _wrap(serial_link.SerialLink, "send", before="send")
    _wrap(serial_link._SerialTransport, "write", before="write", after="written")
    if hasattr(bridge, "_send_reply"):  # replies sent from a thread pool
        _wrap(B, "_reply", before="reply")
        _wrap(bridge, "_send_reply", before="reply_thread", after="replied")
    else:
        _wrap(B, "_reply", before="reply", after="replied")


def main() -> int:
    out = os.environ.get("MCU_BENCH_STAMPS")
    if out:
        atexit.register(lambda: Path(out).write_text(json.dumps(STAMPS)))
    install()
    from mcu_bridge.cli import main as cli_main

    return cli_main(sys.argv[1:])


if __name__ == "__main__":
    sys.exit(main())
