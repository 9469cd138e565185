"""SendThreads: replies off the loop, counted until sent, a stuck one
holding only its own thread."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
import time

import pytest

from mcu_bridge.daemon.send_threads import SendThreads

pytestmark = pytest.mark.timeout(30)


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not pred():
        assert time.monotonic() < deadline
        time.sleep(0.005)


def test_replies_run_on_its_threads_and_pending_counts_until_sent():
    s = SendThreads()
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
    s = SendThreads()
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
    s = SendThreads(threads=1)
    s.submit(lambda: 1 / 0)
    got = []
    s.submit(got.append, "after the failure")
    _wait(lambda: got == ["after the failure"])
    s.close()
    s.submit(got.append, "inline")
    assert got[-1] == "inline"  # sent in the caller, at once
    assert s.join(5) and s.pending == 0


def _run_script(code: str, timeout: float = 20.0) -> subprocess.CompletedProcess:
    """A Python of its own, so what holds its exit shows as a hang."""
    try:
        return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as e:
        raise AssertionError(f"the process did not exit within {timeout} s: {e.stdout!r} {e.stderr!r}") from None


def test_in_own_thread_returns_raises_and_a_call_that_never_returns_holds_no_exit():
    # asyncio.to_thread's call that never returns holds asyncio.run's end (Python 3.11: for ever).
    p = _run_script("""
        import asyncio, threading
        from mcu_bridge.daemon.send_threads import in_own_thread

        async def main():
            assert await in_own_thread(lambda a, b: a + b, 1, 2, name="t") == 3
            try:
                await in_own_thread(lambda: 1 / 0, name="t")
            except ZeroDivisionError:
                print("raised")
            try:
                await asyncio.wait_for(in_own_thread(threading.Event().wait, name="stuck"), 0.2)
            except asyncio.TimeoutError:
                print("gave up")

        asyncio.run(main())
        print("end")
    """)
    assert p.returncode == 0 and p.stdout.split() == ["raised", "gave", "up", "end"], p.stderr


def test_a_put_stuck_for_good_holds_neither_the_drain_nor_the_exit():
    # A "block" put whose subscriber never reads again: the shutdown's drain
    # gives up after its timeout, and the process still exits.
    p = _run_script("""
        import asyncio, random, threading, time
        from mcu_bridge.daemon.publisher import FramePublisher
        from mcu_bridge.sim.random_frames import random_data

        under_way = threading.Event()

        class Publisher:
            def put(self, payload, attachment=None):
                under_way.set()
                threading.Event().wait()  # blocked for good
            def undeclare(self):
                pass

        class Session:
            def declare_publisher(self, key, **kw):
                return Publisher()

        pub = FramePublisher(status=None)
        pub.declare(Session(), "t", data_congestion="block", reply_congestion="block")
        for seq in range(3):
            pub.on_frames([random_data(random.Random(seq), seq)], 0)
        assert under_way.wait(5)
        t0 = time.monotonic()
        asyncio.run(pub.drain(0.3))
        print("drained", time.monotonic() - t0 < 2.0)
        print("dropped", pub.publishes_dropped, "published", pub.frames_published)  # 2 queued behind the stuck one
        pub.on_frames([random_data(random.Random(9), 9)], 0)  # after the drain: dropped, not stuck here
        print("dropped", pub.publishes_dropped)
    """)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["drained", "True", "dropped", "2", "published", "1", "dropped", "3"], p.stdout


def test_the_drain_drops_a_slow_subscribers_backlog_instead_of_sending_it():
    s = SendThreads(threads=1, name="zenoh-put")
    sent, gate, under_way = [], threading.Event(), threading.Event()
    s.submit(lambda: (under_way.set(), gate.wait(5)))  # the put under way
    assert under_way.wait(5)
    for i in range(1000):
        s.submit(sent.append, i)  # a backlog for a subscriber taking 10 ms a put would take 10 s
    assert s.pending == 1001
    assert s.close(discard=True) == 1000
    assert not s.try_submit(sent.append, "late") and s.pending == 1
    gate.set()
    assert s.join(5) and sent == [] and s.pending == 0


def test_nothing_is_queued_behind_the_end_when_the_close_races_a_submitting_thread():
    # The publisher submits from the serial reader and closes from the loop.
    for round_ in range(200):
        s = SendThreads(threads=1, name="race")
        ran, accepted = [], []
        go = threading.Event()

        def submitter():
            go.wait(5)
            while s.try_submit(ran.append, len(accepted)):
                accepted.append(True)

        t = threading.Thread(target=submitter)
        t.start()
        go.set()
        if round_ % 2:
            time.sleep(0)
        s.close()
        t.join(5)
        assert s.join(5), f"round {round_}: a thread never ended"
        assert len(ran) == len(accepted) and s.pending == 0, f"round {round_}: {len(accepted) - len(ran)} lost"
