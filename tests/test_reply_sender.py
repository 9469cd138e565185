"""ReplySender: replies off the loop, counted until sent, a stuck one
holding only its own thread."""

from __future__ import annotations

import threading
import time

import pytest

from mcu_bridge.daemon.reply_sender import ReplySender

pytestmark = pytest.mark.timeout(30)


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_replies_run_on_its_threads_and_pending_counts_until_sent():
    s = ReplySender()
    assert s.pending == 0 and not any(t.is_alive() for t in s._threads)  # no threads before the first reply
    seen, gate = [], threading.Event()

    def send(i):
        gate.wait(5)
        seen.append((i, threading.current_thread().name))

    for i in range(10):
        s.submit(send, i)
    assert s.pending == 10
    gate.set()
    _wait(lambda: s.pending == 0)
    assert sorted(i for i, _ in seen) == list(range(10))
    assert {name for _, name in seen} <= {"zenoh-reply-0", "zenoh-reply-1"}
    s.close()
    assert s.join(5)


def test_one_stuck_reply_does_not_hold_the_others():
    s = ReplySender()
    stuck, done = threading.Event(), []
    s.submit(lambda: stuck.wait(10))  # a querier whose link is congested
    for i in range(5):
        s.submit(done.append, i)
    _wait(lambda: len(done) == 5)
    assert s.pending == 1
    s.close()
    assert not s.join(0.2)  # still stuck: join says so instead of hanging
    stuck.set()
    assert s.join(5)


def test_after_close_replies_go_inline_and_a_failing_reply_keeps_the_thread():
    s = ReplySender(threads=1)
    s.submit(lambda: 1 / 0)
    got = []
    s.submit(got.append, "after the failure")
    _wait(lambda: got == ["after the failure"])
    s.close()
    s.submit(got.append, "inline")
    assert got[-1] == "inline"  # sent in the caller, at once
    assert s.join(5) and s.pending == 0
