"""Plumbing shared by the benchmarks: child processes (always reaped), the
pty that stands in for the MCU, stamped McuData frames, status queries,
/proc readings and percentiles.

Every Zenoh session here uses explicit tcp/127.0.0.1 endpoints with
multicast scouting off. Every child process is started through a `Procs`
group, which ends each one by its own PID (SIGTERM, then SIGKILL) and reaps
it, whatever happened.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import termios
import time
import tty
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(HERE))

import codec  # noqa: E402  (benchmarks/codec.py: the realistic frame stream)
import msgspec  # noqa: E402

from mcu_bridge.common.session import zenoh_config  # noqa: E402
from mcu_bridge.protocol import (  # noqa: E402
    CommandDecoder,
    FrameDecoder,  # noqa: E402
    GetSerialNumber,
    McuSerialNumber,
    encode_frame,
)

PY = sys.executable
FRAME_LEN = 116
SEQ = struct.Struct("<I")


def paced(count: int, rate: float, start: float | None = None):
    """Yield (first, end) index ranges of items due at `rate` per second
    against absolute deadlines (item i at start + i / rate, CLOCK_MONOTONIC
    seconds), sleeping until the next one is due: no drift, and items that
    fell due together (after a descheduling) come out together."""
    period = 1.0 / rate
    t0 = time.monotonic() + 0.001 if start is None else start
    i = 0
    while i < count:
        now = time.monotonic()
        due = min(count, int((now - t0) / period) + 1)
        if due <= i:
            time.sleep(max(0.0, t0 + i * period - now))
            continue
        yield i, due
        i = due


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


# --- the pty and the frames written to it -----------------------------------------


def template_frames() -> list[bytes]:
    """256 distinct, realistic 116-byte McuData frames (from codec.make_stream)."""
    stream = codec.make_stream(256)
    return [stream[i : i + FRAME_LEN] for i in range(0, len(stream), FRAME_LEN)]


def template_json() -> list[tuple[bytes, bytes]]:
    """The bridge's JSON of each template frame, split around response_time:
    (b'{"response_time":', b',"transform":...}')."""
    dec = FrameDecoder()
    out = []
    for frame in dec.feed(b"".join(template_frames())):
        js = msgspec.json.encode(frame)
        head = b'{"response_time":'
        assert js.startswith(head)
        out.append((head, js[js.index(b",") :]))
    return out


def seq_of(payload: bytes) -> int:
    """response_time out of a McuData JSON payload (it is the first field)."""
    if payload.startswith(b'{"response_time":'):
        return int(payload[17 : payload.index(b",", 17)])
    return json.loads(payload)["response_time"]


#: The dropping writer drops a frame while this many bytes wait unread
#: (the tty's read buffer: FIONREAD on the slave counts up to 4095).
DROP_ABOVE = 4095


class Pty:
    """The MCU side of a pty: the benchmark writes frames to the master and
    reads the bridge's commands from it. The slave stays open here too, so
    the pty lives as long as this object whoever else opens or closes it."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.frames = template_frames()
        self.cmd = CommandDecoder()
        self._pending = b""  # bytes accepted by nobody yet (a short write)
        self.bytes_written = 0
        self.frames_dropped = 0  # by the dropping writer (write_paced(drop=True))

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def __enter__(self) -> Pty:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def frame(self, seq: int) -> bytes:
        f = bytearray(self.frames[seq & 0xFF])
        SEQ.pack_into(f, 3, seq & 0xFFFFFFFF)
        return bytes(f)

    def _write_all(self, data, deadline: float | None = None, stall: float = 20.0) -> bool:
        """Write every byte (waiting for room); False if `deadline` passed
        first (the rest is kept for the next write). Raises if the pty takes
        nothing for `stall` seconds (the daemon is gone or stuck)."""
        data = self._pending + bytes(data)
        self._pending = b""
        last_progress = time.monotonic()
        while data:
            try:
                n = os.write(self.master, data)
                self.bytes_written += n
                data = data[n:]
                last_progress = time.monotonic()
            except BlockingIOError:
                now = time.monotonic()
                if deadline is not None and now >= deadline:
                    self._pending = data
                    return False
                if now - last_progress > stall:
                    raise TimeoutError(f"the pty took no byte for {stall} s: is the daemon reading?")
                timeout = 0.5 if deadline is None else min(0.5, deadline - now)
                select.select([], [self.master], [], timeout)
            self.drain()
        return True

    def drain(self) -> list:
        """Read whatever the bridge wrote (commands) without blocking."""
        out = []
        while True:
            try:
                data = os.read(self.master, 65536)
            except (BlockingIOError, OSError):
                return out
            if not data:
                return out
            out += self.cmd.feed(data)

    def write_frames(self, first_seq: int, count: int) -> None:
        self._write_all(b"".join(self.frame(s) for s in range(first_seq, first_seq + count)))

    def write_paced(self, first_seq: int, count: int, rate: float, start: float | None = None,
                    *, drop: bool = False) -> dict[int, int]:
        """Write `count` frames at `rate` frames/s against absolute deadlines
        (frame i at `start` + i / rate, CLOCK_MONOTONIC seconds); each frame
        due by the time of a write goes out in that write. Returns
        {seq: monotonic_ns at write} of the frames written.

        The default writer blocks until the pty takes every byte: it waits
        for the daemon, so nothing can be lost before the daemon's read.
        `drop=True` behaves like the firmware, which drops a frame when USB
        is busy, i.e. when the host has not read what it was sent: a frame
        is not written (and not in the result; `frames_dropped` counts it)
        while more than DROP_ABOVE bytes wait unread in the pty. The pty
        itself would take about 19 KB before refusing; the tty's 4 KiB read
        buffer is the limit used, which is stricter than a real USB link
        (the host's cdc-acm buffers more)."""
        sent: dict[int, int] = {}
        for i, due in paced(count, rate, start):
            stamp = time.monotonic_ns()
            seqs = range(first_seq + i, first_seq + due)
            if drop:
                for s in seqs:
                    if self._write_or_drop(self.frame(s)):
                        sent[s] = stamp
                    else:
                        self.frames_dropped += 1
                self.drain()
                continue
            self._write_all(b"".join(self.frame(s) for s in seqs))
            for s in seqs:
                sent[s] = stamp
        return sent

    def unread(self) -> int:
        """Bytes written to the pty and not yet read by the daemon, as the
        tty's read buffer counts them (it holds 4095 at most; more waits
        behind it)."""
        return struct.unpack("i", fcntl.ioctl(self.slave, termios.FIONREAD, b"\0\0\0\0"))[0]

    def _write_or_drop(self, frame: bytes) -> bool:
        """One frame if the reader has kept up: True if it went in whole,
        False if it was dropped because more than DROP_ABOVE bytes (less
        one frame) were still unread, or the pty took nothing. A frame the
        pty took only part of is completed (a wire never carries half a frame)."""
        if self._pending:
            self._write_all(b"")
        if self.unread() > DROP_ABOVE - len(frame):
            return False
        try:
            n = os.write(self.master, frame)
        except BlockingIOError:
            return False
        self.bytes_written += n
        if n < len(frame):
            self._pending = frame[n:]
            self._write_all(b"")
        return True

    def write_flat_out(self, first_seq: int, seconds: float, batch: int = 64) -> int:
        """Write frames as fast as the pty takes them for `seconds`; returns
        the number of whole frames written (the rest of a short write is
        completed before returning). One prebuilt chunk of `batch` frames,
        sequence numbers patched in place, keeps the writer cheap."""
        start_bytes = self.bytes_written - len(self._pending)
        chunk = bytearray(b"".join(self.frames[i & 0xFF] for i in range(batch)))
        offsets = range(3, batch * FRAME_LEN, FRAME_LEN)
        pack = SEQ.pack_into
        seq = first_seq
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for j, off in enumerate(offsets):
                pack(chunk, off, (seq + j) & 0xFFFFFFFF)
            seq += batch
            self._write_all(chunk, deadline=end)
        self._write_all(b"")  # finish the frame in flight
        return (self.bytes_written - start_bytes) // FRAME_LEN

    def answer_serial_number(self, timeout: float = 3.0) -> bool:
        """Wait for the bridge's get_serial_number after connect and answer it,
        so the daemon is in its steady state before anything is measured."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(isinstance(c, GetSerialNumber) for c in self.drain()):
                self._write_all(encode_frame(McuSerialNumber("0000BEEF0000CAFE00001234", 0xBEEF, 0xCAFE, 0x1234)))
                return True
            select.select([self.master], [], [], 0.05)
        return False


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

