"""One publish -> subscribe scenario, run the same way for the bridge and
for its bare-Zenoh baseline, so the two figures differ only in what sits
between the sender's stamp and the subscriber.

Bridge:   this process writes stamped McuData frames to a pty master
          (stamp = CLOCK_MONOTONIC just before os.write) -> the daemon (a
          real `python -m mcu_bridge run` process, peer, listening on a
          loopback port) -> subscriber process(es), client mode.
Baseline: a `_bare.py pub` process (peer, listening on a loopback port)
          puts the same JSON payloads (stamp = CLOCK_MONOTONIC just before
          put) -> the same subscriber process(es).

The sequence number rides in McuData.response_time (u32) in both cases.
`pubsub_pair` runs the bridge and its baselines at once, interleaved (latency, resources);
`pubsub` runs one alone (fan-out, where 2 x 16 subscribers would crowd
each other).
"""

from __future__ import annotations

import time
import uuid

from _common import (
    Procs,
    cpu_ns,
    daemon_args,
    free_port,
    json,
    lat_stats,
    log,
    mem_kb,
    open_client,
    script,
    thread_profile,
    thread_stats,
    wait_status,
)
from _pty import Pty

WARM_SEQ = 0xFFFFFF00  # warm-up frames: never matched against a measurement


def unique_prefix(tag: str) -> str:
    return f"mcub-bench/{tag}-{uuid.uuid4().hex[:8]}"


class BridgeSource:
    """The daemon under test on a fresh pty; frames come from this process."""

    kind = "bridge"

    def __init__(self, procs: Procs, pty: Pty, *, extra: tuple[str, ...] = (), wrap: tuple[str, ...] = (),
                 entry: tuple[str, ...] = (), env: dict[str, str] | None = None, before: str | None = None) -> None:
        """`before`: run the daemon of that git ref instead (kind "bridge_before")."""
        self.pty = pty
        cwd = None
        if before:
            from _common import checkout

            cwd = checkout(before)
            self.kind = "bridge_before"
        self.zport = free_port()
        self.prefix = unique_prefix("b")
        self.key = f"{self.prefix}/data"
        self.proc = procs.start("daemon", daemon_args(pty.path, self.prefix, listen=self.zport, extra=extra, wrap=wrap,
                                                      entry=entry), env, cwd)
        self.session = open_client(self.zport)
        try:
            wait_status(self.session, self.prefix, [self.proc], state="connected")
        except BaseException:
            self.close()
            raise
        if not pty.answer_serial_number():
            log("bridge did not ask for the serial number (continuing)")
        self._warm = WARM_SEQ

    def warm(self) -> None:
        self.pty.write_frames(self._warm, 1)
        self._warm += 1

    def run(self, first: int, count: int, rate: float, start: float | None = None, *, drop: bool = False) -> dict[int, int]:
        return self.pty.write_paced(first, count, rate, start, drop=drop)

    def flat_out(self, first: int, seconds: float) -> int:
        return self.pty.write_flat_out(first, seconds)

    def status(self) -> dict | None:
        from _common import query_json

        return query_json(self.session, f"{self.prefix}/status", timeout=2.0)

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None


class BareSource:
    """A bare Zenoh publisher process sending the same payloads."""

    kind = "bare"

    def __init__(self, procs: Procs) -> None:
        self.zport = free_port()
        self.key = f"{unique_prefix('z')}/data"
        self.proc = procs.start("bare-pub", script("_bare.py", "pub", "--listen", str(self.zport), "--key", self.key))
        assert self.proc.readline() == "ready"

    def warm(self) -> None:
        assert self.proc.request("warm") == "ok"

    def run(self, first: int, count: int, rate: float, start: float | None = None) -> dict[int, int]:
        timeout = 30 + count / rate * 2
        cmd = f"run {first} {count} {rate}" + ("" if start is None else f" {start!r}")
        d = json.loads(self.proc.request(cmd, timeout=timeout))
        return dict(zip(d["seq"], d["mono"]))

    def flat_out(self, first: int, seconds: float) -> int:
        return int(self.proc.request(f"flat {first} {seconds}", timeout=30 + seconds))

    def status(self) -> None:
        return None

    def close(self) -> None:
        pass


class PtyFloorSource:
    """`_bare.py ptypub` on its own pty: the least any Python serial -> Zenoh
    relay must pay (pty hop, one read, one put); frames written here."""

    kind = "pty_floor"

    def __init__(self, procs: Procs, pty: Pty) -> None:
        self.pty = pty
        self.zport = free_port()
        self.key = f"{unique_prefix('f')}/data"
        self.proc = procs.start("pty-floor", script("_bare.py", "ptypub", "--listen", str(self.zport), "--key", self.key,
                                                    "--pty", pty.path))
        assert self.proc.readline() == "ready"
        self._warm = WARM_SEQ

    warm = BridgeSource.warm
    run = BridgeSource.run
    flat_out = BridgeSource.flat_out

    def status(self) -> None:
        return None

    def close(self) -> None:
        pass


class RelaySource(PtyFloorSource):
    """`_bare.py relay` on its own pty: the like-for-like baseline of the
    daemon (read the pty, check and decode each frame with struct, encode
    the same JSON, one put per frame); frames written here."""

    kind = "relay"

    def __init__(self, procs: Procs, pty: Pty) -> None:
        self.pty = pty
        self.zport = free_port()
        self.key = f"{unique_prefix('r')}/data"
        self.proc = procs.start("relay", script("_bare.py", "relay", "--listen", str(self.zport), "--key", self.key,
                                                "--pty", pty.path))
        assert self.proc.readline() == "ready"
        self._warm = WARM_SEQ


def _before_source(procs: Procs, pty: Pty):
    from _common import BEFORE_REF

    return BridgeSource(procs, pty, before=BEFORE_REF)


PTY_BASELINES = {"pty_floor": PtyFloorSource, "relay": RelaySource, "bridge_before": _before_source}


class Subscribers:
    """N subscriber processes on one source."""

    def __init__(self, procs: Procs, source, n: int) -> None:
        self.subs = [
            procs.start(f"sub{i}", script("_subscriber.py", "--connect", str(source.zport), "--key", source.key))
            for i in range(n)
        ]
        for s in self.subs:
            line = s.readline(timeout=60)
            assert line == "ready", line

    def counts(self) -> list[int]:
        return [int(s.request("count").split()[0]) for s in self.subs]

    def dump(self) -> list[dict]:
        return [json.loads(s.request("dump", timeout=60)) for s in self.subs]

    def warm_up(self, source, timeout: float = 20.0, extra: float = 0.3) -> None:
        """Send warm-up samples until every subscriber has seen some (the
        subscription has reached the publisher), a little longer, then forget them."""
        deadline = time.monotonic() + timeout
        while True:
            source.warm()
            time.sleep(0.02)
            if min(self.counts()) >= 3:
                break
            if time.monotonic() > deadline:
                raise TimeoutError(f"subscribers saw no sample within {timeout} s: {self.counts()}")
        end = time.monotonic() + extra
        while time.monotonic() < end:
            source.warm()
            time.sleep(0.01)
        self.settle()
        self.dump()

    def settle(self, quiet: float = 0.3, timeout: float = 5.0) -> None:
        """Wait until no subscriber receives anything for `quiet` seconds."""
        last = self.counts()
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            time.sleep(quiet)
            now = self.counts()
            if now == last:
                return
            last = now


def match(sent: dict[int, int], dumps: list[dict]) -> dict:
    """Latency (arrival - stamp) over every subscriber, and what was lost.
    `from_rx`: attachment rx_ns -> arrival (CLOCK_REALTIME); `to_rx`: the
    rest of each sample's latency, i.e. the stamp -> rx_ns (for the bridge:
    pty write -> the daemon's serial read; both clocks are read together in
    the subscriber, so their offset cancels)."""
    lat: list[int] = []
    from_rx: list[int] = []
    to_rx: list[int] = []
    received = 0
    for d in dumps:
        seen = set()
        for seq, t, fr in zip(d["seq"], d["mono"], d["from_rx"]):
            t0 = sent.get(seq)
            if t0 is None or seq in seen:
                continue
            seen.add(seq)
            lat.append(t - t0)
            if fr >= 0:
                from_rx.append(fr)
                to_rx.append(t - t0 - fr)
        received += len(seen)
    expected = len(sent) * len(dumps)
    return {
        "sent": len(sent),
        "received": received,
        "lost": expected - received,
        "latency": lat_stats(lat),
        "from_rx": lat_stats(from_rx),
        "to_rx": lat_stats(to_rx),
    }


def _finish(source, subs, sent, c0, c1, seconds, resources: bool) -> dict:
    out = {"kind": source.kind}
    out.update(match(sent, subs.dump()))
    out["seconds"] = round(seconds, 2)
    out["cpu_pct"] = round(100 * (c1 - c0) / 1e9 / seconds, 3)  # c0, c1: cpu_ns
    if resources:
        m = mem_kb(source.proc.pid)
        out["rss_mb"] = round(m["VmRSS"] / 1024, 1)
        out["peak_rss_mb"] = round(m["VmHWM"] / 1024, 1)
    st = source.status()
    if st is not None:
        out["daemon_frames_D"] = st["frames"].get("D")
        out["daemon_frames_published"] = st["frames_published"]
    return out


def pubsub(kind: str, rate: float, count: int, n_subs: int = 1, *, resources: bool = False) -> dict:
    """One source alone, fresh processes. Also the source process's CPU
    (% of one core over the run) and, with `resources`, its memory."""
    with Pty() as pty, Procs() as procs:  # the daemon ends before its pty closes
        source = BridgeSource(procs, pty) if kind == "bridge" else BareSource(procs)
        try:
            subs = Subscribers(procs, source, n_subs)
            subs.warm_up(source)
            c0, t0 = cpu_ns(source.proc.pid), time.monotonic()
            sent = source.run(0, count, rate)
            c1, t1 = cpu_ns(source.proc.pid), time.monotonic()
            subs.settle()
            out = _finish(source, subs, sent, c0, c1, t1 - t0, resources)
            out.update(rate_hz=rate, subscribers=n_subs)
            return out
        finally:
            source.close()


def pubsub_pair(rate: float, count: int, n_subs: int = 1, *, resources: bool = False, idle: float = 0.0,
                baselines: tuple[str, ...] = (), repeats: int = 1) -> dict:
    """The bridge and its baselines side by side, interleaved: all run at
    once on fresh processes, each baseline's deadlines a fraction of a
    period after the previous one's, so any noise on the machine hits all
    alike while their own work (well under a period at these rates) rarely
    overlaps. The bare publisher always runs; `baselines` adds pipelines
    that read their own pty (PTY_BASELINES: "pty_floor", "relay"), each
    written by its own thread of this process.
    `idle`: first measure every process's CPU for that long with no
    frames (after a quiet second), with every process's per-thread wake-ups.
    `repeats`: run the stream that many times on the same processes; the
    result holds each run (`runs`) and the first run's full figures."""
    import contextlib
    import threading

    with contextlib.ExitStack() as stack, Procs() as procs:  # the processes end before their ptys close
        pty = stack.enter_context(Pty())
        b = BridgeSource(procs, pty)
        extra: list = []
        try:
            z = BareSource(procs)
            for k in baselines:
                extra.append(PTY_BASELINES[k](procs, stack.enter_context(Pty())))
            sources = [b, z, *extra]
            subs = [Subscribers(procs, src, n_subs) for src in sources]
            for src, sb in zip(sources, subs):
                sb.warm_up(src)
            out: dict = {"rate_hz": rate, "subscribers": n_subs, "frames": count}
            if idle:
                time.sleep(1.0)  # the warm-up's last samples and status queries are over
                c0 = [cpu_ns(src.proc.pid) for src in sources]
                th0, t0 = [thread_stats(src.proc.pid) for src in sources], time.monotonic()
                time.sleep(idle)
                c1 = [cpu_ns(src.proc.pid) for src in sources]
                th1, t1 = [thread_stats(src.proc.pid) for src in sources], time.monotonic()
                out["idle_seconds"] = round(t1 - t0, 2)
                out["idle_cpu_pct"] = {src.kind: round(100 * (y - x) / 1e9 / (t1 - t0), 3)
                                       for src, x, y in zip(sources, c0, c1)}
                out["daemon_idle_cpu_pct"] = out["idle_cpu_pct"]["bridge"]
                out["idle_threads"] = {src.kind: thread_profile(x, y, t1 - t0) for src, x, y in zip(sources, th0, th1)}
                out["daemon_idle_threads"] = out["idle_threads"]["bridge"]
            n = len(sources)
            runs = []
            first = 0
            for _ in range(repeats):
                start = time.monotonic() + 0.05
                c0 = [cpu_ns(src.proc.pid) for src in sources]
                th0 = [thread_stats(src.proc.pid) for src in sources]
                t0 = time.monotonic()
                z.proc.send(f"run {first} {count} {rate} {start + 1.0 / n / rate!r}")
                sent_x: list[dict] = [{} for _ in extra]
                threads = [
                    threading.Thread(target=lambda d=d, src=src, k=k: d.update(
                        src.run(first, count, rate, start + (2.0 + k) / n / rate)))
                    for k, (src, d) in enumerate(zip(extra, sent_x))
                ]
                for th in threads:
                    th.start()
                sent_b = b.run(first, count, rate, start)
                for th in threads:
                    th.join()
                zd = json.loads(z.proc.readline(timeout=30 + 2 * count / rate))
                c1 = [cpu_ns(src.proc.pid) for src in sources]
                th1 = [thread_stats(src.proc.pid) for src in sources]
                t1 = time.monotonic()
                sent = [sent_b, dict(zip(zd["seq"], zd["mono"])), *sent_x]
                for sb in subs:
                    sb.settle()
                run = {src.kind: _finish(src, sb, snt, x, y, t1 - t0, resources)
                       for src, sb, snt, x, y in zip(sources, subs, sent, c0, c1)}
                # Every process's threads, so "the relay pays the same put" is a measurement.
                run["threads"] = {src.kind: thread_profile(x, y, t1 - t0) for src, x, y in zip(sources, th0, th1)}
                run["daemon_threads"] = run["threads"]["bridge"]
                runs.append(run)
                first += count
            out.update(runs[0])
            out["runs"] = runs
            return out
        finally:
            for src in (b, *extra):
                src.close()
