"""A querier that never reads its replies must not block the daemon.

Zenoh gives a reply the congestion control of its query, and a get blocks
by default: once a querier stops reading, every reply to it waits for room
on its link. The daemon sends replies off its event loop, so the loop, and
with it the motion watchdog and the telemetry, carries on. Here the querier
is a real Zenoh session behind a TCP relay that stops passing what the
daemon sends (a querier on a link that went dead, or a process that stopped
reading): the daemon's socket to it fills and stays full. The querier
floods the daemon with status queries (large replies, to fill the link
fast) and motion commands; a second, healthy client watches the telemetry
and the status.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import json
import socket
import sys
import threading
import time

import pytest
from harness import free_port, truth, unique_prefix
from procs import Daemon, Output, reap, spawn

from mcu_bridge.protocol import InverseKinematics
from mcu_bridge.sim import VirtualMcu

pytestmark = pytest.mark.timeout(180)

WATCHDOG = 1.0
#: The motion commands in the flood.
MOTION = InverseKinematics(x=0.25, y=0.0, rotation=0.0)


class _FreezingRelay:
    """A TCP relay to `target` on a port of its own that, once `freeze()`
    is called, no longer reads what the target sends (the other way keeps
    flowing). Its socket to the target has a small receive buffer, so the
    target's sends back up soon."""

    def __init__(self, target: int) -> None:
        self.target = target
        self.port = free_port()
        self._listener = socket.create_server(("127.0.0.1", self.port))
        self._frozen = threading.Event()
        self._closed = threading.Event()
        self._socks: list[socket.socket] = [self._listener]
        threading.Thread(target=self._accept, daemon=True).start()

    def freeze(self) -> None:
        self._frozen.set()

    def _accept(self) -> None:
        try:
            client, _ = self._listener.accept()
        except OSError:
            return
        upstream = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        upstream.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        upstream.connect(("127.0.0.1", self.target))
        self._socks += [client, upstream]
        threading.Thread(target=self._pump, args=(client, upstream, None), daemon=True).start()
        threading.Thread(target=self._pump, args=(upstream, client, self._frozen), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket, frozen: threading.Event | None) -> None:
        src.settimeout(0.05)
        while not self._closed.is_set():
            if frozen is not None and frozen.is_set():
                self._closed.wait(0.05)  # read nothing more from the target
                continue
            try:
                data = src.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            try:
                dst.sendall(data)
            except OSError:
                return

    def close(self) -> None:
        self._closed.set()
        for s in self._socks:
            with contextlib.suppress(OSError):
                s.close()


#: The congested querier, a process of its own (its flood must not load the
#: test's process, where the simulated MCU times the commands): a client
#: session to PORT that says "open", then, once told "flood", sends status
#: queries (about 2,500 a second, to fill the link in a second or two) and
#: motion commands (500 a second) until its stdin closes. Not so many that
#: the daemon's loop does nothing else: the point is a stuck link, not a
#: saturated loop. Its reply callback is run by Zenoh on its own thread
#: (zenoh-python's default would start a Python thread for each get).
FLOOD = """
import os, sys, threading, time, zenoh
from mcu_bridge.common.session import zenoh_config
port, prefix, payload = int(sys.argv[1]), sys.argv[2], sys.argv[3].encode()
session = zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"], listen=[], multicast_scouting=False))
print("open", flush=True)
assert sys.stdin.readline().strip() == "flood"
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
ignore = zenoh.handlers.Callback(lambda reply: None, indirect=False)
while not done.is_set():
    for _ in range(5):
        session.get(f"{prefix}/status", ignore, timeout=60)
    session.get(f"{prefix}/cmd/inverse_kinematics", ignore, payload=payload, timeout=60)
    time.sleep(0.002)
os._exit(0)  # its link is stuck: no goodbye to wait for
"""


async def test_a_querier_that_never_reads_replies_blocks_neither_the_watchdog_nor_the_telemetry(tmp_path):
    link = tmp_path / "tty"
    prefix = unique_prefix("congest")
    async with VirtualMcu(link=link, seed=41) as mcu, Daemon("--motion-timeout", str(WATCHDOG), port=link, prefix=prefix) as d:
        await d.connect()
        await d.wait_state("connected")
        # The healthy client: telemetry arrival times, and the status documents published.
        data_at: list[float] = []
        statuses: list[dict] = []
        data_sub = d.session.declare_subscriber(f"{prefix}/data", lambda s: data_at.append(time.monotonic()))
        status_sub = d.session.declare_subscriber(
            f"{prefix}/status", lambda s: statuses.append({**json.loads(s.payload.to_bytes()), "_t": time.monotonic()})
        )
        relay = _FreezingRelay(d.zport)
        payload = json.dumps({"x": MOTION.x, "y": MOTION.y, "rotation": MOTION.rotation})
        querier = await spawn(sys.executable, "-c", FLOOD, str(relay.port), prefix, payload, stdin=asyncio.subprocess.PIPE)
        try:
            out = Output(querier.stdout, "the congested querier's stdout")
            await out.expect("open", timeout=20)
            relay.freeze()  # from now on nothing the daemon sends reaches the querier
            n = len(mcu.commands)
            t_flood = time.monotonic()
            querier.stdin.write(b"flood\n")
            await querier.stdin.drain()
            # The motion commands are written while the replies pile up; once
            # 512 are in flight the daemon answers `busy` (into the same
            # stuck link) and writes no more of them. The watchdog must then
            # stop the robot on time, with the replies still stuck.
            stop = await mcu.wait_for_command(lambda c: c == InverseKinematics(0.0, 0.0, 0.0), timeout=60)
            assert stop is not None
            got = mcu.commands[n:]
            t_stop = next(t for t, c in reversed(got) if c == InverseKinematics(0.0, 0.0, 0.0))
            drives = [t for t, c in got if c == MOTION and t < t_stop]
            assert len(drives) >= 10, f"only {len(drives)} motion commands reached the MCU before the stop"
            t_last = drives[-1]
            # Late is what congestion could do. Early is not measurable here:
            # the watchdog counts from when the router took the command, and
            # under this flood it reaches the MCU up to the writer queue's delay
            # later (0.4 s seen on a loaded machine); test_bridge pins 0.9-1.35 x.
            assert 0 < t_stop - t_last <= 1.35 * WATCHDOG, (
                f"the watchdog's stop came {t_stop - t_last:.3f} s after the last motion command "
                f"(motion_timeout {WATCHDOG} s) while a querier was congested"
            )
            # The telemetry kept flowing to the healthy client meanwhile
            # (the MCU sends 100 frames/s; half of them is a loaded machine's margin).
            during = [t for t in data_at if t_last <= t <= t_stop]
            assert len(during) >= 0.5 * 100 * (t_stop - t_last), (len(during), t_stop - t_last)

            # And that was under congestion indeed: the replies are stuck, so
            # the daemon answers `busy` (512 in flight) or drops queries
            # unanswered (2048 wait), which it says in the status it keeps
            # publishing. (On a loaded machine the flood can be slow to reach
            # 2048 before the querier's own lease closes the stuck link.)
            async def until_(pred, timeout: float, what: str) -> None:
                deadline = time.monotonic() + timeout
                while not truth(pred()):
                    assert time.monotonic() < deadline, what
                    await asyncio.sleep(0.05)

            first = [None]

            def congested() -> bool:
                last = statuses[-1] if statuses else None
                if last and (last["replies_dropped"] > 0 or last["queries_busy"] > 0) and first[0] is None:
                    first[0] = last["_t"]
                return first[0] is not None and last["watchdog_stops"] >= 1

            try:
                await until_(congested, 60, "no query answered busy or dropped (no congestion), or no watchdog stop counted")
            except AssertionError as e:
                counts = {k: statuses[-1][k] for k in ("replies_dropped", "queries_busy", "watchdog_stops")} if statuses else None
                raise AssertionError(f"{e}; last status: {counts}") from None
            t_congested = first[0]
            # The flood goes on, the link stays stuck: two more seconds of telemetry.
            await until_(lambda: data_at and data_at[-1] > t_congested + 2.0, 30, "telemetry stopped after the congestion began")
            t_end = data_at[-1]
            gaps = [b - a for a, b in itertools.pairwise(data_at) if t_flood <= b <= t_end]
            status_gaps = [b["_t"] - a["_t"] for a, b in itertools.pairwise(statuses) if t_flood <= b["_t"] <= t_end]
            print(
                f"\nCONGESTION flood at 0: last motion +{t_last - t_flood:.2f} s, stop +{t_stop - t_flood:.2f} s, "
                f"congested from +{t_congested - t_flood:.2f} s ({statuses[-1]['replies_dropped']} dropped by "
                f"+{statuses[-1]['_t'] - t_flood:.2f} s, {statuses[-1]['queries_busy']} busy), "
                f"longest gap in telemetry {max(gaps):.3f} s, in status {max(status_gaps, default=0):.3f} s"
            )
            # Not a frame missing for long, from the flood's start to its end
            # (the MCU sends 100 a second; a status goes at least once a second).
            assert max(gaps) <= 1.0, f"telemetry stopped for {max(gaps):.3f} s while a querier was congested"
            assert status_gaps and max(status_gaps) <= 2.5, f"no status for {max(status_gaps, default=0):.3f} s"
        finally:
            querier.stdin.close()
            code = await reap(querier)
            data_sub.undeclare()
            status_sub.undeclare()
            relay.close()
        assert code == 0, f"the congested querier exited {code}: {querier.log.tail()}"


class _StuckReplies:
    """A SendThreads whose threads are all stuck behind congested queriers."""

    def __init__(self, pending: int) -> None:
        self.pending = pending
        self.submitted: list = []

    def submit(self, fn, *args) -> None:
        self.submitted.append(fn)


def test_error_replies_are_bounded_like_every_other_reply():
    """Invalid, unknown and wildcard requests from a congested querier get
    no reply once MAX_PENDING_REPLIES are waiting: each would queue a body
    behind the stuck ones. They are dropped (the query's end only), and
    still counted as invalid."""
    from mcu_bridge.common.requests import RequestError
    from mcu_bridge.daemon import command_server as cs

    server = cs.CommandServer("p", status=lambda: None)
    server._replies = stuck = _StuckReplies(cs.MAX_PENDING_REPLIES)
    server._on_command(RequestError("invalid_request", "velocity: expected a number"), object())
    server._on_other("p/cmd/no_such_command", object())
    server._on_other("p/cmd/*", object())
    assert stuck.submitted == [cs._finish] * 3
    assert server.replies_dropped == 3 and server.invalid_requests == 3
    stuck.pending = cs.MAX_PENDING_REPLIES - 1  # room again: the error is answered
    server._on_other("p/cmd/no_such_command", object())
    assert stuck.submitted[-1] is cs._send_reply_err and server.replies_dropped == 3
