"""The command path without a task: SerialLink.submit and CommandRouter.start.

A command arriving while the writer task is idle is written by its caller
at once; otherwise it queues as before. These tests hold the rules that
must not change because of it: one command per write with a drain between
them, the connect stop first, the order of commands, the closing state,
the watchdog, and a write that raises ending the link.
"""

from __future__ import annotations

import asyncio
import os
import time

import pytest
from harness import RunningBridge, fill_pty, raw_pty, running_link, until

from mcu_bridge.common.requests import RequestError
from mcu_bridge.daemon.router import STOP, CommandRouter
from mcu_bridge.daemon.serial_link import NotConnected, SerialLink
from mcu_bridge.protocol import (
    CommandDecoder,
    GetSerialNumber,
    InverseKinematics,
    Motor,
    SavePid,
)
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(120)


def _read_all(master: int) -> bytes:
    out = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except BlockingIOError:
            return out
        if not chunk:
            return out
        out += chunk


def _link(on_up=None, **kw):
    """A SerialLink on a raw pty, open, that writes the stop on connect."""
    return running_link(on_up, connect_command=STOP.encode(), **kw)


async def _written(master: int, n: int, timeout: float = 5.0) -> list:
    """The first n commands read from the master."""
    dec, got = CommandDecoder(), []
    deadline = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < deadline:
        got += dec.feed(_read_all(master))
        await asyncio.sleep(0.005)
    return got


async def test_an_idle_link_writes_in_the_caller_after_the_connect_stop():
    async with _link() as (link, master, _):
        assert await _written(master, 1) == [STOP]  # first, before anything else
        await until(lambda: link._writer_idle, 5, "writer idle")
        cmd = Motor(motor=2, velocity=1.5)
        assert link.submit(cmd.encode(), moves=True) is None  # done: no future to wait for
        # The bytes are in the pty already, without one loop iteration in between.
        assert CommandDecoder().feed(_read_all(master)) == [cmd]
        assert link.commands_written == 2


async def test_a_command_submitted_as_the_link_comes_up_goes_after_the_connect_stop():
    """The connect stop is queued by the writer task, which has not run yet
    when on_state(True) fires: a command submitted right then must queue
    behind the stop, not overtake it."""
    cmd = Motor(motor=0, velocity=1.0)
    results = []
    async with _link(on_up=lambda link: results.append(link.submit(cmd.encode(), moves=True))) as (link, master, _):
        await until(lambda: results, 5, "on_state(True)")
        assert results[0] is not None  # queued, not written in the caller
        await asyncio.wait_for(results[0], 5)
        assert await _written(master, 2) == [STOP, cmd]


async def test_every_write_holds_one_command_and_order_is_kept_when_the_port_backs_up(monkeypatch):
    """The firmware reads one command per USB packet: a write that carried
    the end of one command and the start of the next would lose the second.
    Every os.write to the port is spied on while the pty fills up, callers
    mix submit() (the fast path) and send() (tasks), and the master is
    read only late."""
    async with _link(write_timeout=10.0) as (link, master, slave):
        assert await _written(master, 1) == [STOP]
        await until(lambda: link._writer_idle, 5, "writer idle")
        fd = link._transport._serial.fd
        writes: list[bytes] = []
        real_write = os.write

        def spy(f, data):
            n = real_write(f, data)
            if f == fd:
                writes.append(bytes(data[:n]))
            return n

        monkeypatch.setattr(os, "write", spy)
        # Commands until the pty is full and some more behind it, mixing
        # submit() and send() from tasks (which try the fast path too).
        cmds, futs, tasks, backed_up = [], [], [], 0
        while backed_up < 300 and len(cmds) < 40000:
            c = Motor(motor=len(cmds) % 4, velocity=float(len(cmds)))
            cmds.append(c)
            if len(cmds) % 3 == 0:
                tasks.append(asyncio.create_task(link.send(c.encode())))
                await asyncio.sleep(0)  # that task hands its command over before the next one
            else:
                futs.append(link.submit(c.encode()))
                backed_up += futs[-1] is not None
        assert futs[0] is None, "the first command found the writer idle"
        assert backed_up == 300, "the port never backed up: the test proves nothing"
        got = await _written(master, len(cmds), timeout=30)
        await asyncio.gather(*tasks)
        await asyncio.gather(*[f for f in futs if f is not None])
        monkeypatch.undo()
        assert got == cmds
        # Each write lies inside one command's bytes (a short write leaves
        # the rest for the next one, which then finishes that command only).
        ends, pos = [], 0
        for c in cmds:
            pos += len(c.encode())
            ends.append(pos)
        pos, k = 0, 0
        for w in writes:
            end = pos + len(w)
            while ends[k] <= pos:
                k += 1
            assert end <= ends[k], f"a write spans two commands at byte {pos}"
            pos = end
        assert pos == ends[-1]
        assert link.commands_written == 1 + len(cmds)


async def test_a_command_waiting_behind_a_full_port_is_settled_by_the_writer():
    async with _link(write_timeout=10.0) as (link, master, slave):
        assert await _written(master, 1) == [STOP]
        await until(lambda: link._writer_idle, 5, "writer idle")
        await fill_pty(link._transport._serial.fd)
        fut = link.submit(Motor(motor=0, velocity=1.0).encode())
        assert fut is not None and not fut.done()  # written in part, or not at all: the writer waits for the drain
        later = link.submit(Motor(motor=1, velocity=2.0).encode())
        assert later is not None
        await asyncio.sleep(0.2)
        assert not fut.done() and not later.done()
        dec, got = CommandDecoder(), []
        deadline = time.monotonic() + 10
        while len(got) < 2 and time.monotonic() < deadline:
            got += [c for c in dec.feed(_read_all(master)) if isinstance(c, Motor)]
            await asyncio.sleep(0.01)
        await asyncio.wait_for(asyncio.gather(fut, later), 5)
        assert got == [Motor(motor=0, velocity=1.0), Motor(motor=1, velocity=2.0)]


async def test_a_link_that_is_down_refuses_at_once():
    master, slave, path = raw_pty()
    os.close(slave)
    os.close(master)
    link = SerialLink(path, on_frames=lambda f, t: None)
    with pytest.raises(NotConnected):
        link.submit(STOP.encode())


# --- the router's start(): the same rules as execute() ----------------------------------


class _FakeLink:
    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.pending: asyncio.Future | None = None
        self.connected = True

    def submit(self, data, *, moves=False, deadline=None, must=False):
        if not self.connected:
            raise NotConnected("serial link is down")
        self.written.append(data)
        return self.pending

    async def send(self, data, *, moves=False, deadline=None, must=False):
        fut = self.submit(data, moves=moves, deadline=deadline, must=must)
        if fut is not None:
            await fut


def _router(link: _FakeLink, **kw) -> CommandRouter:
    return CommandRouter(link.send, submit=link.submit, is_connected=lambda: link.connected, **kw)


async def test_start_writes_a_plain_command_at_once_and_arms_the_watchdog():
    link = _FakeLink()
    router = _router(link, motion_timeout=0.2)
    cmd = InverseKinematics(x=0.3, y=0.0, rotation=0.0)
    assert router.start(cmd) is None
    assert link.written == [cmd.encode()]
    assert router.commands_ok == {"inverse_kinematics": 1}
    assert router.watchdog_armed
    await until(lambda: router.watchdog_stops == 1, 3, "the watchdog stop")
    await until(lambda: link.written[-1] == STOP.encode(), 3)


async def test_a_command_stream_moves_one_watchdog_timer_and_it_fires_after_the_last():
    """At teleop rates every command re-arms the watchdog. That moves its
    due time and nothing else on the loop: one timer for the whole stream,
    which still fires motion_timeout after the last command, not after the
    first. Made shorter mid-stream, the timeout holds from the next command."""
    timeout = 1.0
    loop = asyncio.get_running_loop()
    link = _FakeLink()
    router = _router(link, motion_timeout=timeout)
    go = InverseKinematics(x=0.3, y=0.0, rotation=0.0)
    timers = []  # every timer made on the loop (call_later goes through call_at)
    call_at = loop.call_at

    def counting_call_at(when, callback, *args, **kw):
        timers.append(getattr(callback, "__name__", repr(callback)))
        return call_at(when, callback, *args, **kw)

    loop.call_at = counting_call_at
    sent = []
    try:
        for _ in range(40):  # 1.2 s of commands: longer than the timeout
            assert router.start(go) is None
            sent.append(loop.time())
            await asyncio.sleep(0.03)
    finally:
        del loop.call_at
    # A stop while the stream went on only where a loaded machine left a
    # gap of a whole timeout between two commands (then it is right).
    assert router.watchdog_stops == sum(b - a >= timeout for a, b in zip(sent, sent[1:]))
    stops = router.watchdog_stops
    ours = [t for t in timers if "watchdog" in t]
    assert 1 <= len(ours) < len(sent) // 4, ours  # made once, moved when it came early: not once per command
    await until(lambda: router.watchdog_stops == stops + 1, 5, "the watchdog stop")
    waited = loop.time() - sent[-1]
    assert timeout <= waited <= 1.35 * timeout, waited
    await until(lambda: link.written[-1] == STOP.encode(), 3, "the stop written")  # (its task runs after the timer)

    router.start(go)
    router.motion_timeout = 0.05  # far shorter than what the armed timer waits for
    t0 = loop.time()
    router.start(go)
    await until(lambda: router.watchdog_stops == stops + 2, 5, "the second stop")
    assert loop.time() - t0 < 0.6 * timeout, loop.time() - t0


async def test_start_refuses_before_the_wire_like_execute():
    link = _FakeLink()
    router = _router(link, read_only=True, motion_timeout=0)
    with pytest.raises(RequestError) as e:
        router.start(Motor(motor=0, velocity=1.0))
    assert e.value.code == "read_only"
    with pytest.raises(RequestError) as e:
        router.start(Motor(motor=7, velocity=1.0))  # execute's order: read-only before validation
    assert e.value.code == "read_only"
    assert router.commands_failed == {"motor": 2}
    router = _router(link, motion_timeout=0)
    with pytest.raises(RequestError) as e:
        router.start(Motor(motor=7, velocity=1.0))
    assert e.value.code == "invalid_request"
    link.connected = False
    with pytest.raises(RequestError) as e:
        router.start(Motor(motor=0, velocity=1.0))
    assert e.value.code == "not_connected"
    link.connected = True
    router.begin_close()
    with pytest.raises(RequestError) as e:
        router.start(Motor(motor=0, velocity=1.0))
    assert e.value.code == "shutting_down"
    assert link.written == []
    assert router.commands_failed == {"motor": 3}


async def test_start_returns_a_future_when_the_link_queues_and_maps_its_errors():
    link = _FakeLink()
    router = _router(link, motion_timeout=0)
    link.pending = asyncio.get_running_loop().create_future()
    fut = router.start(Motor(motor=0, velocity=1.0))
    assert fut is not None and not router.commands_ok
    link.pending.set_result(None)
    assert await fut is None
    assert router.commands_ok == {"motor": 1}
    link.pending = asyncio.get_running_loop().create_future()
    fut = router.start(Motor(motor=0, velocity=1.0))
    link.pending.set_exception(NotConnected("serial link went down"))
    with pytest.raises(RequestError) as e:
        await fut
    assert e.value.code == "not_connected"
    assert router.commands_failed == {"motor": 1}


async def test_a_get_through_start_still_waits_for_its_reply():
    link = _FakeLink()
    router = _router(link, motion_timeout=0, get_attempts=1, get_interval=0.2)
    fut = router.start(GetSerialNumber())
    assert fut is not None
    with pytest.raises(RequestError) as e:
        await fut
    assert e.value.code == "timeout"
    assert link.written == [GetSerialNumber().encode()]


# --- end to end: the daemon's queries use it ------------------------------------------


async def test_queries_take_the_fast_path_and_the_watchdog_still_stops_the_robot():
    async with VirtualMcu(seed=31) as mcu, RunningBridge(mcu.path, motion_timeout=0.3) as rb:
        await rb.wait_connected()
        calls = []
        real = rb.bridge.router._submit  # the link's submit

        def counting(*a, **kw):
            fut = real(*a, **kw)
            calls.append(fut is None)
            return fut

        rb.bridge.router._submit = counting
        for i in range(5):
            ok, err = await rb.call("inverse_kinematics", {"x": 0.1 * (i + 1), "y": 0, "rotation": 0})
            assert ok, err
        assert calls and any(calls), "no command was written in _on_query's call"
        assert not rb.bridge.server._queries  # nothing left in flight
        n = len(mcu.commands)
        await until(lambda: any(c == STOP for _, c in mcu.commands[n:]), 3, "the watchdog's stop")
        assert rb.bridge.router.watchdog_stops >= 1


async def test_save_pid_is_refused_while_a_moving_command_waits_for_the_port():
    """The MCU stops its control loop while it writes flash, wheels at their
    last PWM: save_pid must not queue behind a motor command that has not
    reached the wire yet (the router's record of what moves is only
    updated once a command is written)."""
    async with _link(write_timeout=10.0) as (link, master, _):
        assert await _written(master, 1) == [STOP]
        await until(lambda: link._writer_idle, 5, "writer idle")
        router = CommandRouter(link.send, submit=link.submit, is_connected=lambda: link.connected, motion_timeout=0)
        await fill_pty(link._transport._serial.fd)
        pending = router.start(Motor(motor=0, velocity=1.0))
        assert pending is not None and not pending.done()
        with pytest.raises(RequestError) as e:
            router.start(SavePid())
        assert e.value.code == "invalid_request" and "moves" in e.value.message
        _read_all(master)  # the port drains: the motor command is written
        await asyncio.wait_for(pending, 5)
        with pytest.raises(RequestError):
            router.start(SavePid())  # and now the wheel is known to move
        stopping = router.start(Motor(motor=0, velocity=0.0))
        if stopping is not None:
            await asyncio.wait_for(stopping, 5)
        saved = router.start(SavePid())  # stopped: allowed
        if saved is not None:
            await asyncio.wait_for(saved, 5)
