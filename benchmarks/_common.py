"""Plumbing shared by the benchmarks: child processes (always reaped),
ports and Zenoh sessions, status queries, /proc readings, percentiles and
the printed tables. The pty that stands in for the MCU, and the frames
written to it, are in `_pty.py`.

Every Zenoh session here uses explicit tcp/127.0.0.1 endpoints with
multicast scouting off. Every child process is started through a `Procs`
group, which ends each one by its own PID (SIGTERM, then SIGKILL) and reaps
it, whatever happened.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

from mcu_bridge.common.session import zenoh_config  # noqa: E402

PY = sys.executable


def log(msg: str) -> None:
    print(f"[bench] {msg}", file=sys.stderr, flush=True)


# --- ports, endpoints, sessions ---------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def open_client(port: int, timeout: float = 15.0):
    """A client-mode Zenoh session to a loopback port, retried until it listens."""
    import zenoh

    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(zenoh_config(mode="client", connect=[endpoint(port)], listen=[], multicast_scouting=False))
        except Exception:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.1)


def query_json(session, selector: str, payload: bytes | None = None, timeout: float = 2.0):
    """The JSON of the first ok reply, or None."""
    kw = {"timeout": timeout}
    if payload is not None:
        kw["payload"] = payload
    for reply in session.get(selector, **kw):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return None


def wait_status(session, prefix: str, procs: list, *, state: str | None = None, timeout: float = 30.0) -> dict:
    """Poll `<prefix>/status` until it answers (and reports `state`)."""
    deadline = time.monotonic() + timeout
    while True:
        st = None
        with contextlib.suppress(Exception):
            st = query_json(session, f"{prefix}/status", timeout=1.0)
        if st is not None and (state is None or st.get("state") == state):
            return st
        for p in procs:
            if p.poll() is not None:
                raise RuntimeError(f"{p.name} exited with {p.returncode}: {p.stderr_tail()}")
        if time.monotonic() > deadline:
            raise TimeoutError(f"{prefix}/status did not answer{' ' + state if state else ''} within {timeout} s: {st}")
        time.sleep(0.1)


# --- child processes -----------------------------------------------------------


class Child:
    """One child process: stdin/stdout pipes for line commands, stderr to a file."""

    def __init__(self, name: str, args: list[str], env: dict[str, str] | None = None, cwd: Path | None = None) -> None:
        self.name = name
        self.args = args
        self._err = tempfile.TemporaryFile()
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.proc = subprocess.Popen(
            args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._err, env=env, cwd=str(cwd or ROOT)
        )
        self.pid = self.proc.pid
        self._buf = b""

    @property
    def returncode(self):
        return self.proc.returncode

    def poll(self):
        return self.proc.poll()

    def send(self, line: str) -> None:
        self.proc.stdin.write(line.encode() + b"\n")
        self.proc.stdin.flush()

    def readline(self, timeout: float = 30.0) -> str:
        """The next line the child printed (its own line buffer: select works on the fd)."""
        fd = self.proc.stdout.fileno()
        deadline = time.monotonic() + timeout
        while b"\n" not in self._buf:
            r, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
            if not r:
                raise TimeoutError(f"{self.name}: no output within {timeout} s; stderr: {self.stderr_tail()}")
            data = os.read(fd, 1 << 20)
            if not data:
                raise RuntimeError(f"{self.name} exited ({self.proc.wait()}): {self.stderr_tail()}")
            self._buf += data
        line, _, self._buf = self._buf.partition(b"\n")
        return line.decode().strip()

    def request(self, line: str, timeout: float = 30.0) -> str:
        self.send(line)
        return self.readline(timeout)

    def stderr_tail(self, n: int = 1500) -> str:
        try:
            self._err.seek(0)
            return self._err.read().decode(errors="replace")[-n:]
        except Exception:
            return ""

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM by PID, SIGKILL after `timeout`, always reaped."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGTERM)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)
            self.proc.wait()
        for f in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(Exception):
                f.close()
        with contextlib.suppress(Exception):
            self._err.close()
        return self.proc.returncode


class Procs:
    """`with Procs() as procs:` every child started through it is ended by
    its PID and reaped on the way out, in reverse order, even on error."""

    def __init__(self) -> None:
        self.children: list[Child] = []

    def start(self, name: str, args: list[str], env: dict[str, str] | None = None, cwd: Path | None = None) -> Child:
        c = Child(name, args, env, cwd)
        self.children.append(c)
        return c

    def stop(self, child: Child) -> int:
        rc = child.stop()
        with contextlib.suppress(ValueError):
            self.children.remove(child)
        return rc

    def __enter__(self) -> Procs:
        return self

    def __exit__(self, *exc) -> None:
        # SIGTERM everything first (they shut down in parallel), then reap.
        for c in reversed(self.children):
            if c.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(c.pid, signal.SIGTERM)
        for c in reversed(self.children):
            c.stop()
        self.children.clear()


def daemon_args(port_path: str | None, prefix: str, *, listen: int | None = None, connect: int | None = None,
                extra: tuple[str, ...] = (), wrap: tuple[str, ...] = (), entry: tuple[str, ...] = ()) -> list[str]:
    """`python -m mcu_bridge run ...`; `wrap` prefixes it (a profiler);
    `entry` replaces `-m mcu_bridge` (a script that runs the same CLI)."""
    args = [*wrap, PY, *(entry or ("-m", "mcu_bridge")), "run", "--prefix", prefix, "--motion-timeout", "0", "--log-level", "warning"]
    if port_path is not None:
        args += ["--port", port_path]
    if listen is not None:
        args += ["--listen", endpoint(listen)]
    if connect is not None:
        args += ["--mode", "client", "--connect", endpoint(connect)]
    return args + list(extra)


#: A git ref whose daemon runs beside the current one ("bridge_before"), set
#: by run.py --before REF: a before/after comparison in the same run.
BEFORE_REF: str | None = os.environ.get("MCU_BENCH_BEFORE") or None
_checkouts: dict[str, Path] = {}


def checkout(ref: str) -> Path:
    """A directory holding `mcu_bridge/` as of git `ref` (git archive, once
    per process, removed at exit). `python -m mcu_bridge` started there runs
    that version: the current directory comes first on sys.path. A `ref`
    that is a directory holding mcu_bridge/ is used as it is (a proposal
    tried before it is committed)."""
    if (Path(ref) / "mcu_bridge").is_dir():
        return Path(ref).resolve()
    if ref not in _checkouts:
        import atexit
        import shutil

        d = Path(tempfile.mkdtemp(prefix="mcub-before-"))
        atexit.register(shutil.rmtree, d, True)
        archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref, "mcu_bridge"], capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", str(d)], input=archive.stdout, check=True)
        _checkouts[ref] = d
    return _checkouts[ref]


def script(name: str, *args: str) -> list[str]:
    return [PY, str(HERE / name), *args]


# --- /proc ---------------------------------------------------------------------

CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads), seconds."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def cpu_ns(pid: int) -> int:
    """CPU time of a process's live threads, ns, from /proc/<pid>/task/*/schedstat
    (the scheduler's own accounting: ns resolution, where utime/stime count
    10 ms ticks). Threads that exited are not in it: use on steady processes."""
    total = 0
    for run_ns, _slices in thread_stats(pid).values():
        total += run_ns
    return total


def thread_stats(pid: int) -> dict[str, tuple[int, int]]:
    """{"<tid> <name>": (cpu ns, times scheduled in)} of every live thread:
    how often each thread woke up, and what it cost."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                name = f.read().strip()
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                run_ns, _wait_ns, slices = map(int, f.read().split())
        except (OSError, ValueError):
            continue  # the thread ended meanwhile
        out[f"{tid} {name}"] = (run_ns, slices)
    return out


def thread_profile(before: dict, after: dict, seconds: float) -> list[dict]:
    """Per-thread wake-ups/s, % of a core and us per wake-up between two
    thread_stats() snapshots; threads that did not run are left out,
    threads of the same name are summed (Zenoh's rx-0, rx-1 ... stay apart)."""
    by_name: dict[str, list[int]] = {}
    for key, (run1, sl1) in after.items():
        run0, sl0 = before.get(key, (0, 0))
        name = key.split(" ", 1)[1]
        acc = by_name.setdefault(name, [0, 0])
        acc[0] += run1 - run0
        acc[1] += sl1 - sl0
    rows = []
    for name, (run, sl) in sorted(by_name.items(), key=lambda kv: -kv[1][0]):
        if sl <= 0:
            continue
        rows.append({
            "thread": name,
            "wakeups_per_s": round(sl / seconds, 1),
            "cpu_pct": round(100 * run / 1e9 / seconds, 3),
            "us_per_wakeup": round(run / 1e3 / sl, 1),
        })
    return rows


def mem_kb(pid: int) -> dict[str, int]:
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0])
    return out


# --- statistics ------------------------------------------------------------------


def percentile(sorted_values: list, q: float):
    """Nearest-rank percentile of an already sorted list."""
    if not sorted_values:
        return None
    k = max(0, min(len(sorted_values) - 1, int(round(q / 100.0 * len(sorted_values) + 0.5)) - 1))
    return sorted_values[k]


def lat_stats(latencies_ns: list[int]) -> dict:
    """p50/p99/max in microseconds (rounded to 0.1 us)."""
    v = sorted(latencies_ns)
    if not v:
        return {"n": 0, "p50_us": None, "p99_us": None, "max_us": None}

    def us(x):
        return round(x / 1000.0, 1)

    return {"n": len(v), "p50_us": us(percentile(v, 50)), "p99_us": us(percentile(v, 99)), "max_us": us(v[-1])}


def ratio(a, b):
    if a is None or b in (None, 0):
        return None
    return round(a / b, 2)


def table(title: str, header: list[str], rows: list[list]) -> str:
    def fmt(x):
        if x is None:
            return "-"
        if isinstance(x, float):
            return f"{x:,.1f}" if abs(x) >= 100 else f"{x:.2f}"
        if isinstance(x, int):
            return f"{x:,}"
        return str(x)

    cells = [[fmt(x) for x in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(header)]
    lines = [f"\n== {title} ==", "  ".join(h.rjust(w) if i else h.ljust(w) for i, (h, w) in enumerate(zip(header, widths)))]
    lines.append("  ".join("-" * w for w in widths))
    for r in cells:
        lines.append("  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))))
    return "\n".join(lines)


def module_main(name: str, measure, render, *, frames: bool = False) -> None:
    """`python benchmarks/<name>.py [--quick] [--frames N]`: run one measure,
    print its table and then its JSON line."""
    import argparse

    ap = argparse.ArgumentParser(description=f"mcu-bridge benchmark: {name}")
    ap.add_argument("--quick", action="store_true", help="a shorter run")
    if frames:
        ap.add_argument("--frames", type=int, help="how many frames (or queries)")
    a = ap.parse_args()
    r = measure(a.quick, a.frames) if frames else measure(a.quick)
    print(render(r))
    print(json.dumps({name: r}))

