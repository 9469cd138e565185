"""A per-test timeout that a hung asyncio test cannot swallow.

pytest-timeout's signal method fails a test by raising from a SIGALRM
handler. In an asyncio test the signal often lands inside one of the
loop's callbacks, and asyncio logs an exception raised there ("Exception
in callback ...") and carries on: the test never ends. A full run once hung
for ten minutes that way, its test's 180 s timeout long past.

This plugin takes over pytest-timeout's timer (its `pytest_timeout_set_timer`
hook), with the same `timeout` settings and markers, in two steps:

1. At the timeout, the stacks of every thread and of every task of a running
   event loop go to stderr (the test's report shows them), then the test's
   own task is cancelled: the test fails with a CancelledError whose
   traceback ends where it waited. A test without a running loop of its own
   gets pytest-timeout's treatment: a SIGALRM that fails it.
2. If the test is still running GRACE_S later (it swallowed the
   cancellation, or it is stuck outside Python), the stacks go to the
   worker's stderr again, every process the worker started is killed, and
   the worker exits. pytest-xdist reports the test as failed ("worker
   crashed") and goes on with a new worker: a run never hangs.
"""

from __future__ import annotations

import asyncio
import faulthandler
import gc
import io
import os
import signal
import sys
import threading

import pytest

#: Seconds between cancelling a timed-out test and ending its worker.
GRACE_S = float(os.environ.get("MCUB_HANG_GRACE_S", "30"))


def _running_loops() -> list[asyncio.AbstractEventLoop]:
    return [o for o in gc.get_objects() if isinstance(o, asyncio.BaseEventLoop) and o.is_running()]


def _is_the_test(task: asyncio.Task, item) -> bool:
    code = getattr(task.get_coro(), "cr_code", None)
    return code is not None and code.co_name == item.originalname and code.co_filename == str(item.path)


def _dump(file, why: str) -> None:
    """Every thread's stack, then every task's, into `file`."""
    print(f"\n+++ {why}: the stacks of every thread +++", file=file, flush=True)
    faulthandler.dump_traceback(file=file, all_threads=True)
    for loop in _running_loops():
        for task in list(asyncio.all_tasks(loop)):
            out = io.StringIO()
            try:
                task.print_stack(file=out)
            except (RuntimeError, ValueError, AttributeError) as e:  # the task moved on while we looked
                out.write(f"({type(e).__name__}: {e})\n")
            print(f"--- {task.get_name()}: {task.get_coro()!r}\n{out.getvalue()}", file=file, flush=True)


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


class _Guard:
    def __init__(self, item, timeout: float) -> None:
        self.item = item
        self.timeout = timeout
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"hang guard {item.nodeid}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def cancel(self) -> None:
        self._done.set()
        self._thread.join()

    def _run(self) -> None:
        if self._done.wait(self.timeout):
            return
        why = f"Timeout: {self.item.nodeid} still ran after {self.timeout:g} s"
        _dump(sys.stderr, why)
        message = f"{why} (the traceback ends where it waited)"
        tasks = [(loop, t) for loop in _running_loops() for t in asyncio.all_tasks(loop) if _is_the_test(t, self.item)]
        for loop, task in tasks:
            loop.call_soon_threadsafe(task.cancel, message)
        if not tasks:
            signal.pthread_kill(threading.main_thread().ident, signal.SIGALRM)
        if self._done.wait(GRACE_S):
            return
        # Stuck for good: nothing in this process can end the test any more.
        _dump(sys.__stderr__, f"{why}, and {GRACE_S:g} s after it was cancelled; ending this worker")
        for pid in _descendants(os.getpid()):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        os._exit(1)


@pytest.hookimpl(tryfirst=True)
def pytest_timeout_set_timer(item, settings):
    if settings.timeout <= 0:
        return None

    def on_alarm(signum, frame):
        __tracebackhide__ = True
        pytest.fail(f"Timeout: {item.nodeid} still ran after {settings.timeout:g} s")

    guard = _Guard(item, settings.timeout)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGALRM, on_alarm)

    def cancel() -> None:
        guard.cancel()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGALRM, signal.SIG_DFL)

    item.cancel_timeout = cancel
    guard.start()
    return True
