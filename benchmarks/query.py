"""Query -> serial latency of `inverse_kinematics`, against a bare Zenoh get
to a trivial queryable.

    python benchmarks/query.py [--quick] [--frames N]

Bridge: t0 = CLOCK_MONOTONIC just before `session.get(<p>/cmd/inverse_kinematics)`
from this process (client session to the daemon); `deliver` = the command's
15 bytes read back from the pty master (this process, decoded with
CommandDecoder, matched by x = the query number); `reply` = the
`{"ok": true}` reply callback (the bridge replies after the write drained).
Baseline: the same get to a `_bare.py queryable` process; `deliver` = its
CLOCK_MONOTONIC at the query callback (carried back in the reply), `reply`
= the reply callback here. Like-for-like baseline, the command relay
(`_bare.py queryable --pty`: in its query callback it parses, checks,
packs and writes the 15 bytes to a pty, then replies), measured as the
bridge is: `deliver` = the bytes read back from its pty master. The
loop relay (`_bare.py queryable --pty --loop`) is the command relay under
the daemon's threading rules: written from an event loop, replied from a
reply thread. bridge/relay is issue #23's target; loop_relay/relay says
what those rules cost any bridge, bridge/loop_relay what the daemon's own
code costs over a bridge that keeps them, and relay/bare what any Python
bridge pays for the serial hop. The queries go
one at a time, interleaved: query i goes to the bridge, then to the
baselines (then, with run.py
--before REF, to the daemon of REF), before query i + 1 goes to any, so
noise on the machine hits every target alike.

Profile (`profile`): a third run on `_stamped_daemon.py`, the same daemon
with CLOCK_MONOTONIC stamps at each stage of the command path (see that
file), so each query's time splits into: get -> queryable callback (Zenoh,
client to daemon), the hand-off to the loop, parsing and validation, the
task start, the router, the writer task, the write, the pty hop to the
bytes read here, the drain and reply, and the reply's way back. Medians of
each stage over the queries (with run.py --before REF, the daemon of
git REF is measured too, `bridge_before`); the stamps cost a little, so the stamped
run's total is a bit above the plain run's.
"""

from __future__ import annotations

import json
import select
import sys
import threading
import time
from pathlib import Path

import _common
from _common import (
    HERE,
    Procs,
    free_port,
    lat_stats,
    module_main,
    open_client,
    percentile,
    ratio,
    script,
    table,
)
from _pty import Pty
from _pubsub import BridgeSource, unique_prefix

from mcu_bridge.protocol import InverseKinematics


class _Target:
    """One queryable under test: a client session to it, the selector, and
    `deliver(i, box, got)`, which blocks until query i reached its target
    and returns that moment (CLOCK_MONOTONIC ns), or None."""

    def __init__(self, session, selector: str, deliver, status=lambda: None) -> None:
        self.session, self.selector, self.deliver, self.status = session, selector, deliver, status
        self.got = threading.Event()
        self.box: dict = {}
        self.d_lat: list[int] = []
        self.r_lat: list[int] = []
        self.raw: list = []  # (i, t0, t_deliver, t_reply) of every query, for the profile
        self.errors = 0

    def on_reply(self, reply) -> None:
        self.box["t"] = time.monotonic_ns()
        self.box["reply"] = reply.ok.payload.to_bytes() if reply.ok is not None else None
        self.got.set()

    def one(self, i: int, warm: int) -> None:
        self.got.clear()
        self.box.clear()
        payload = b'{"x":%d.0,"y":0.0,"rotation":0.0}' % i
        t0 = time.monotonic_ns()
        self.session.get(self.selector, self.on_reply, payload=payload, timeout=5.0)
        t_del = self.deliver(i, self.box, self.got)
        if not self.got.wait(5.0) or self.box.get("reply") is None or t_del is None:
            self.errors += 1
            return
        self.raw.append((i, t0, t_del, self.box["t"]))
        if i >= warm:
            self.d_lat.append(t_del - t0)
            self.r_lat.append(self.box["t"] - t0)

    def result(self, n: int, keep: bool = False) -> dict:
        out = {"queries": n, "errors": self.errors, "deliver": lat_stats(self.d_lat), "reply": lat_stats(self.r_lat)}
        st = self.status()
        if st is not None:
            out["daemon_commands_ok"] = (st.get("commands_ok") or {}).get("inverse_kinematics")
        if keep:
            out["raw"] = self.raw
        return out


def _run_gets(targets: list[_Target], n: int, warm: int) -> None:
    """Query i goes to every target in turn before query i + 1 goes to any:
    the targets are measured interleaved, so noise on the machine hits all
    of them alike."""
    for i in range(warm + n):
        for t in targets:
            t.one(i, warm)
            time.sleep(0.002)


STAGES = ["thread", "parse", "parsed", "loop", "task", "send", "write", "written", "reply", "replied"]


def _span(a: str, b: str):
    """b - a, where both were stamped; "x|y" for a: x if stamped, else y."""

    def span(st: dict) -> int | None:
        a1 = next((x for x in a.split("|") if x in st), None)
        return st[b] - st[a1] if a1 is not None and b in st else None

    return span


def _latest_before(stages: tuple[str, ...], b: str):
    """From the latest of `stages` stamped before b, to b: what happened on
    the way to b after those, wherever the daemon does them (a daemon that
    parses a request on the Zenoh thread does it before the hand-off to the
    loop, an older one after)."""

    def span(st: dict) -> int | None:
        if b not in st:
            return None
        before = [st[x] for x in stages if x in st and st[x] <= st[b]]
        return st[b] - max(before) if before else None

    return span


# (label, how): the stages of one command, in the order they happen.
SPANS = [
    ("get -> queryable callback (Zenoh, client to daemon)", _span("t0", "thread")),
    ("parse + validate the JSON (Zenoh thread, or the loop in older daemons)", _span("parse", "parsed")),
    ("hand-off: Zenoh thread -> event loop", _latest_before(("thread", "parsed"), "loop")),
    ("router gets it (older daemons: a task starts)", _latest_before(("loop", "parsed"), "task")),
    ("router (checks, counters)", _span("task", "send")),
    ("link writes it (idle writer) or its writer task takes it", _span("send", "write")),
    ("os.write to the pty", _span("write", "written")),
    ("pty hop: written -> bytes read by the benchmark", _span("written", "deliver")),
    ("drain + router returns -> reply starts", _span("written", "reply")),
    ("hand-off to a reply thread (if the bridge has one)", _span("reply", "reply_thread")),
    ("query.reply", _span("reply_thread|reply", "replied")),
    ("reply's way back to the querier", _span("replied", "reply_rx")),
    ("total: get -> bytes at the pty", _span("t0", "deliver")),
    ("total: get -> reply", _span("t0", "reply_rx")),
]


def profile(raw: list, stamps: list, warm: int) -> list[dict]:
    """Median and p90 (us) of each span over the queries after the warm-up.
    Query k's stamps are the k-th run of stamps that starts at "thread"
    (one query at a time, so they cannot interleave)."""
    per_query: list[dict] = []
    for stage, ns in stamps:
        if stage == "thread":
            per_query.append({})
        if per_query and stage not in per_query[-1]:
            per_query[-1][stage] = ns
    if len(per_query) != len(raw):
        return [{"span": f"stamps of {len(per_query)} queries for {len(raw)} sent: not matched", "p50_us": None, "p90_us": None, "n": 0}]
    rows = []
    for label, how in SPANS:
        vals = []
        for (i, t0, t_del, t_rep), st in zip(raw, per_query):
            if i < warm:
                continue
            v = how({**st, "t0": t0, "deliver": t_del, "reply_rx": t_rep})
            if v is not None:
                vals.append(v)
        v = sorted(vals)
        rows.append({"span": label, "n": len(v), "p50_us": round(percentile(v, 50) / 1e3, 1) if v else None,
                     "p90_us": round(percentile(v, 90) / 1e3, 1) if v else None})
    return rows


def bridge_target(ptys, sessions, procs: Procs, *, stamps_file: str | None = None, before: str | None = None) -> _Target:
    """`ptys`, `sessions`: ExitStacks, the first outside `procs` (a pty
    closes after its daemon ended), the second inside (sessions close first)."""
    pty = ptys.enter_context(Pty())
    if stamps_file:
        env = {"MCU_BENCH_STAMPS": stamps_file}
        if before:
            env["MCU_BENCH_ROOT"] = str(_common.checkout(before))
        src = BridgeSource(procs, pty, entry=(str(HERE / "_stamped_daemon.py"),), env=env)
    elif before:
        src = BridgeSource(procs, pty, before=before)
    else:
        src = BridgeSource(procs, pty)
    sessions.callback(src.close)

    return _Target(src.session, f"{src.prefix}/cmd/inverse_kinematics", _pty_deliver(pty), src.status)


def _pty_deliver(pty: Pty):
    """`deliver` for a target that writes the command to `pty`: the moment
    its bytes are read back from the master, decoded, with x == i."""

    def deliver(i, box, got):
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            for cmd in pty.drain():
                if isinstance(cmd, InverseKinematics) and cmd.x == float(i):
                    return time.monotonic_ns()
            select.select([pty.master], [], [], 0.5)
        return None

    return deliver


def _bare_queryable(sessions, procs: Procs, name: str, *extra: str) -> tuple:
    zport = free_port()
    key = f"{unique_prefix('q')}/cmd/inverse_kinematics"
    q = procs.start(name, script("_bare.py", "queryable", "--listen", str(zport), "--key", key, *extra))
    assert q.readline() == "ready"
    session = open_client(zport)
    sessions.callback(session.close)
    # Wait until the queryable is known to this session.
    deadline = time.monotonic() + 15
    while not list(session.get(key, payload=b'{"x":-1.0,"y":0.0,"rotation":0.0}', timeout=1.0)):
        if time.monotonic() > deadline:
            raise TimeoutError(f"{name} not reachable")
    return session, key


def relay_target(ptys, sessions, procs: Procs, *, loop: bool = False) -> _Target:
    """The command relay (`_bare.py queryable --pty`): the like-for-like
    baseline, measured exactly as the bridge is (bytes read back from a pty).
    `loop`: the command relay under the daemon's threading rules (`--loop`)."""
    pty = ptys.enter_context(Pty())
    extra = ("--pty", pty.path, "--loop") if loop else ("--pty", pty.path)
    session, key = _bare_queryable(sessions, procs, "loop-relay" if loop else "command-relay", *extra)
    pty.drain()  # the reachability probes
    return _Target(session, key, _pty_deliver(pty))


def bare_target(sessions, procs: Procs) -> _Target:
    session, key = _bare_queryable(sessions, procs, "bare-queryable")

    def deliver(i, box, got):
        if not got.wait(5.0) or box.get("reply") is None:
            return None
        return json.loads(box["reply"])["t"]

    return _Target(session, key, deliver)


def bridge(n: int, warm: int, *, stamps_file: str | None = None, before: str | None = None) -> dict:
    """One daemon alone (the stamped profile)."""
    import contextlib

    with contextlib.ExitStack() as ptys, Procs() as procs, contextlib.ExitStack() as sessions:
        t = bridge_target(ptys, sessions, procs, stamps_file=stamps_file, before=before)
        _run_gets([t], n, warm)
        return t.result(n, keep=bool(stamps_file))


def stamped(n: int, warm: int, before: str | None = None) -> dict:
    import os
    import tempfile

    fd, path = tempfile.mkstemp(prefix="mcub-stamps-", suffix=".json")
    os.close(fd)
    try:
        r = bridge(n, warm, stamps_file=path, before=before)  # the daemon has exited (and written its stamps) on return
        stamps = json.loads(Path(path).read_text() or "[]")
    finally:
        os.unlink(path)
    raw = r.pop("raw")
    r["profile"] = profile(raw, stamps, warm)
    return r


def measure(quick: bool = False, frames: int | None = None) -> dict:
    import contextlib

    # (--quick: 500, so that a p99 is not just the run's second-worst query)
    n = frames or (500 if quick else 1000)
    warm = 20
    before = _common.BEFORE_REF
    with contextlib.ExitStack() as ptys, Procs() as procs, contextlib.ExitStack() as sessions:
        targets = {"bridge": bridge_target(ptys, sessions, procs), "bare": bare_target(sessions, procs),
                   "relay": relay_target(ptys, sessions, procs),
                   "loop_relay": relay_target(ptys, sessions, procs, loop=True)}
        if before:
            targets["bridge_before"] = bridge_target(ptys, sessions, procs, before=before)
        _run_gets(list(targets.values()), n, warm)
        res = {k: t.result(n) for k, t in targets.items()}
    b, z, rl, ll = res["bridge"], res["bare"], res["relay"], res["loop_relay"]
    p = stamped(min(n, 300), warm)
    out = {}
    if before:
        bb = res["bridge_before"]
        out = {"before_ref": before, "bridge_before": bb,
               "stamped_before": stamped(min(n, 300), warm, before=before),
               "before_deliver_p50_ratio": ratio(bb["deliver"]["p50_us"], z["deliver"]["p50_us"]),
               "before_reply_p50_ratio": ratio(bb["reply"]["p50_us"], z["reply"]["p50_us"])}
    return {
        **out,
        "interleaved": True,
        "stamped": p,
        "bridge": b,
        "bare": z,
        "relay": rl,
        "loop_relay": ll,
        # The target (#23): the bridge against the command relay of
        # the same run, delivery and reply, p50 and p99.
        "vs_relay_deliver_p50_ratio": ratio(b["deliver"]["p50_us"], rl["deliver"]["p50_us"]),
        "vs_relay_deliver_p99_ratio": ratio(b["deliver"]["p99_us"], rl["deliver"]["p99_us"]),
        "vs_relay_reply_p50_ratio": ratio(b["reply"]["p50_us"], rl["reply"]["p50_us"]),
        "vs_relay_reply_p99_ratio": ratio(b["reply"]["p99_us"], rl["reply"]["p99_us"]),
        "relay_vs_bare_deliver_p50_ratio": ratio(rl["deliver"]["p50_us"], z["deliver"]["p50_us"]),
        # What the threading rules cost (the loop relay over the command
        # relay), and what the daemon costs over a bridge that keeps them.
        **{f"{name}_{what}_{p}_ratio": ratio(x[what][f"{p}_us"], y[what][f"{p}_us"])
           for name, x, y in (("loop_relay_vs_relay", ll, rl), ("vs_loop_relay", b, ll))
           for what in ("deliver", "reply") for p in ("p50", "p99")},
        "deliver_p50_ratio": ratio(b["deliver"]["p50_us"], z["deliver"]["p50_us"]),
        "deliver_p99_ratio": ratio(b["deliver"]["p99_us"], z["deliver"]["p99_us"]),
        "reply_p50_ratio": ratio(b["reply"]["p50_us"], z["reply"]["p50_us"]),
        "reply_p99_ratio": ratio(b["reply"]["p99_us"], z["reply"]["p99_us"]),
    }


def render(r: dict) -> str:
    rows = []
    for kind, what in (("bridge", "get -> bytes at pty master"), ("relay", "get -> bytes at pty master"),
                       ("loop_relay", "get -> bytes at pty master"), ("bare", "get -> queryable callback")):
        x = r.get(kind)
        if x is None:
            continue
        rows.append([f"{kind}: {what}", x["queries"], x["errors"], x["deliver"]["p50_us"], x["deliver"]["p99_us"], x["deliver"]["max_us"]])
        rows.append([f"{kind}: get -> reply", None, None, x["reply"]["p50_us"], x["reply"]["p99_us"], x["reply"]["max_us"]])
    rows.append(["bridge/bare: delivery", None, None, r["deliver_p50_ratio"], r["deliver_p99_ratio"], None])
    rows.append(["bridge/bare: reply", None, None, r["reply_p50_ratio"], r["reply_p99_ratio"], None])
    if "relay" in r:
        rows.append(["bridge/relay: delivery", None, None, r["vs_relay_deliver_p50_ratio"], r.get("vs_relay_deliver_p99_ratio"), None])
        rows.append(["bridge/relay: reply", None, None, r["vs_relay_reply_p50_ratio"], r.get("vs_relay_reply_p99_ratio"), None])
    if "loop_relay" in r:
        for name, label in (("loop_relay_vs_relay", "loop_relay/relay"), ("vs_loop_relay", "bridge/loop_relay")):
            for what, w in (("deliver", "delivery"), ("reply", "reply")):
                rows.append([f"{label}: {w}", None, None, r[f"{name}_{what}_p50_ratio"], r[f"{name}_{what}_p99_ratio"], None])
    t = table("3. query -> serial latency, inverse_kinematics (us)", ["path", "queries", "errors", "p50", "p99", "max"], rows)
    before = {x["span"]: x for x in r["stamped_before"]["profile"]} if "stamped_before" in r else {}
    rows = [[x["span"], x["n"], x["p50_us"], x["p90_us"], before.get(x["span"], {}).get("p50_us")] for x in r["stamped"]["profile"]]
    return t + "\n" + table("3b. where a command's time goes (stamped daemon, us)",
                             ["span", "queries", "p50", "p90", f"p50 of {r.get('before_ref')}"], rows)


def main() -> None:
    module_main("query", measure, render, frames=True)


if __name__ == "__main__":
    sys.exit(main())
