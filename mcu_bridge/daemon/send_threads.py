"""SendThreads: Zenoh sends that may block, on threads of their own.

A query's reply blocks while its querier's link is congested (Zenoh takes a
reply's congestion control from its query, and a get blocks by default),
and so does a put of a key whose congestion control is "block": the event
loop and the serial reader never make either, so a slow querier or
subscriber cannot stall the serial side or the watchdog. Two threads for
replies, so one stuck querier does not hold everyone else's replies.

Lighter than a ThreadPoolExecutor on the command path (no Future per send,
no call back into the loop when one has left), and never in the way of the
process's exit: the threads are daemon threads, where the interpreter joins
an executor's workers at exit, so one send stuck for good held the daemon
after its shutdown. `in_own_thread` is the same for one call awaited on
the loop. The count of sends not yet done is read as `pending`: the
submitting thread counts what it submitted, each thread counts what it
sent in its own slot, so no counter is written by two threads.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable

log = logging.getLogger(__name__)


class SendThreads:
    def __init__(self, threads: int = 2, name: str = "zenoh-reply") -> None:
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        # submit() and close() may run on two threads (the publisher submits
        # from the serial reader, the loop closes): the lock makes "not
        # closed yet, so queue it" one step, so nothing is queued behind
        # the threads' end, and the first submit cannot race the close.
        self._lock = threading.Lock()
        self._submitted = 0  # written under the lock
        self._discarded = 0  # written under the lock (close)
        self._sent = [0] * threads  # slot i written by thread i only
        self._closed = False
        # Started with the first send: a bridge that never serves has none.
        self._threads = [
            threading.Thread(target=self._run, args=(i,), name=f"{name}-{i}", daemon=True) for i in range(threads)
        ]
        self._started = False

    @property
    def closed(self) -> bool:
        """close() was called."""
        return self._closed

    @property
    def pending(self) -> int:
        """Sends submitted and not done yet (stuck behind congested peers, or queued)."""
        return self._submitted - self._discarded - sum(self._sent)

    def submit(self, send: Callable, *args) -> None:
        """Run `send(*args)` on a thread of these; after close(), right
        here (the bridge is closing and answers what is left as it goes)."""
        if not self._queue_it(send, args):
            send(*args)

    def try_submit(self, send: Callable, *args) -> bool:
        """`submit`, but after close() nothing runs: False."""
        return self._queue_it(send, args)

    def _queue_it(self, send: Callable, args: tuple) -> bool:
        with self._lock:
            if self._closed:
                return False
            if not self._started:
                self._started = True
                for t in self._threads:
                    t.start()
            self._submitted += 1
            self._queue.put((send, args))
        return True

    def _run(self, slot: int) -> None:
        get, sent = self._queue.get, self._sent
        while True:
            item = get()
            if item is None:
                return
            send, args = item
            try:
                send(*args)
            except Exception:  # a send that fails must not end the thread
                log.exception("send failed")
            finally:
                sent[slot] += 1

    def close(self, *, discard: bool = False) -> int:
        """From now on `submit` sends in the caller and `try_submit`
        refuses. The threads end once what was queued before has gone; with
        `discard`, once the sends under way are done: the queued ones are
        dropped, and how many is returned."""
        with self._lock:
            if self._closed:
                return 0
            self._closed = True
            dropped = 0
            while discard:
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    break
                dropped += 1
            self._discarded += dropped
            if self._started:
                for _ in self._threads:
                    self._queue.put(None)
        return dropped

    def join(self, timeout: float) -> bool:
        """Wait (blocking: off the loop) for the threads to end; False if one
        is still stuck on a send after `timeout` seconds."""
        if not self._started:
            return True
        deadline = time.monotonic() + timeout
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        return not any(t.is_alive() for t in self._threads)


def in_own_thread(fn: Callable, *args, name: str) -> asyncio.Future:
    """`fn(*args)` on a daemon thread of its own, as a future of the loop.
    Unlike asyncio.to_thread, a call that never returns holds nothing:
    asyncio.run waits for its executor's threads at the end (without a
    bound before Python 3.12), and this thread is none of them. (A result
    that comes after its waiter gave up is dropped.)"""
    loop = asyncio.get_running_loop()
    fut = loop.create_future()

    def settle(ok: bool, value) -> None:
        if not fut.done():  # (cancelled: whoever waited has gone)
            if ok:
                fut.set_result(value)
            else:
                fut.set_exception(value)

    def run() -> None:
        try:
            ok, value = True, fn(*args)
        except BaseException as e:  # raised in the waiter, as to_thread would
            ok, value = False, e
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody waits
            loop.call_soon_threadsafe(settle, ok, value)

    threading.Thread(target=run, name=name, daemon=True).start()
    return fut
