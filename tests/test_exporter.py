"""`mcu-bridge exporter` against real bridges: `run --simulate` processes
in client mode behind a router process, the exporter as a process of its
own, scraped over HTTP and read with prometheus_client's own parser."""

from __future__ import annotations

import asyncio
import collections
import json
import signal
import sys
import time
import urllib.error
import urllib.request

import pytest
from harness import endpoint, free_port, query, unique_prefix
from procs import Daemon, Router, reap, run_cli, spawn
from prometheus_client.parser import text_string_to_metric_families

from mcu_bridge.client.fleet_snapshot import STATUS_TIMEOUT
from mcu_bridge.common.zenoh_async import Subscription

pytestmark = pytest.mark.timeout(120)

#: Seconds a bridge that went away stays as up 0 in these tests (--forget).
FORGET = 3.0


class Metrics:
    """One scrape: sample name and labels -> value."""

    def __init__(self, text: str) -> None:
        self.samples: dict[tuple[str, frozenset], float] = {}
        self.help: dict[str, str] = {}
        for family in text_string_to_metric_families(text):
            self.help[family.name] = family.documentation
            for s in family.samples:
                self.samples[(s.name, frozenset(s.labels.items()))] = s.value

    def get(self, name: str, **labels) -> float | None:
        return self.samples.get((name, frozenset(labels.items())))

    def of(self, prefix: str) -> set[str]:
        """The sample names carrying this prefix label."""
        return {name for name, labels in self.samples if ("prefix", prefix) in labels}

    def prefixes(self, name: str) -> set[str]:
        return {dict(labels)["prefix"] for n, labels in self.samples if n == name}


class Exporter:
    """`python -m mcu_bridge exporter` as a child process."""

    def __init__(self, zport: int, pattern: str, *extra: str) -> None:
        self.port = free_port()
        self.args = [
            sys.executable, "-m", "mcu_bridge", "exporter",
            "--listen", f"127.0.0.1:{self.port}",
            "--prefix", pattern,
            "--connect", endpoint(zport),
            *extra,
        ]  # fmt: skip
        self.proc = None

    async def __aenter__(self) -> Exporter:
        self.proc = await spawn(*self.args)
        deadline = time.monotonic() + 15
        while True:
            try:
                await self.scrape()
                return self
            except (urllib.error.URLError, ConnectionError):
                if self.proc.returncode is not None or time.monotonic() > deadline:
                    err = (await self.proc.log.closed()) if self.proc.returncode is not None else ""
                    raise AssertionError(f"exporter not serving: {err[-2000:]}") from None
                await asyncio.sleep(0.1)

    async def scrape(self) -> Metrics:
        def get() -> str:
            with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/metrics", timeout=5) as r:
                return r.read().decode()

        return Metrics(await asyncio.to_thread(get))

    async def until(self, pred, timeout: float = 15.0, what: str = "condition") -> Metrics:
        """Scrape until `pred(metrics)` holds; the last scrape."""
        deadline = time.monotonic() + timeout
        while True:
            m = await self.scrape()
            if pred(m):
                return m
            assert time.monotonic() < deadline, f"{what} not met within {timeout} s: {sorted(m.samples)[:40]}"
            await asyncio.sleep(0.1)

    async def stop(self, sig: int = signal.SIGTERM) -> tuple[int, str]:
        self.proc.send_signal(sig)
        code = await reap(self.proc, 15)
        return code, await self.proc.log.closed()

    async def __aexit__(self, *exc) -> None:
        if self.proc is not None and self.proc.returncode is None:
            self.proc.send_signal(signal.SIGTERM)
        if self.proc is not None:
            await reap(self.proc)


def _is_up(m: Metrics, prefix: str) -> bool:
    """Up, with its status and telemetry both seen (a token comes first)."""
    return (
        m.get("mcu_bridge_up", prefix=prefix) == 1
        and m.get("mcu_bridge_connected", prefix=prefix) == 1
        and m.get("mcu_bridge_battery_volts", prefix=prefix, battery="1") is not None
    )


async def _fleet_ready(router: Router, *bridges: Daemon) -> None:
    for d in bridges:
        await d.connect(router.zport)
        await d.wait_state("connected")


def _power(doc: dict) -> tuple[float, float, float, float]:
    b1, b2 = doc["battery1"], doc["battery2"]
    return (b1["voltage"], b1["current"], b2["voltage"], b2["current"])


async def test_two_bridges_show_their_own_status_telemetry_and_commands():
    group = unique_prefix("exp")
    async with Router() as router:
        via = ["--mode", "client", "--connect", endpoint(router.zport)]
        cli = ["--connect", endpoint(router.zport)]
        async with Daemon("--simulate", *via, prefix=f"{group}/r1") as r1, Daemon(
            "--simulate", "--read-only", *via, prefix=f"{group}/r2"
        ) as r2:
            await _fleet_ready(router, r1, r2)
            async with Exporter(router.zport, f"{group}/*") as exp:
                m = await exp.until(lambda m: _is_up(m, r1.prefix) and _is_up(m, r2.prefix), what="both bridges up")
                assert m.prefixes("mcu_bridge_up") == {r1.prefix, r2.prefix}
                for d in (r1, r2):
                    assert m.get("mcu_bridge_connected", prefix=d.prefix) == 1
                    assert m.help["mcu_bridge_frames"] and m.help["mcu_bridge_battery_volts"]

                # Frames: the bridge's own counts, at most one status timeout behind, and monotonic.
                _, before = await query(r1.session, f"{r1.prefix}/status")
                m = await exp.scrape()
                _, after = await query(r1.session, f"{r1.prefix}/status")
                n = m.get("mcu_bridge_frames_total", prefix=r1.prefix, type="D")
                assert before["frames"]["D"] - STATUS_TIMEOUT * 110 <= n <= after["frames"]["D"], (before, n, after)
                assert m.get("mcu_bridge_frames_total", prefix=r1.prefix, type="S") == after["frames"]["S"]
                assert m.get("mcu_bridge_reconnects_total", prefix=r1.prefix) == after["reconnects"] == 0
                assert m.get("mcu_bridge_watchdog_stops_total", prefix=r1.prefix) == after["watchdog_stops"]
                assert 50 < m.get("mcu_bridge_data_rate_hertz", prefix=r1.prefix) < 150
                assert 0 <= m.get("mcu_bridge_last_frame_age_seconds", prefix=r1.prefix) < STATUS_TIMEOUT
                ok = after["commands_ok"]["get_serial_number"]
                assert m.get("mcu_bridge_commands_ok_total", prefix=r1.prefix, command="get_serial_number") == ok
                info = {
                    "prefix": r1.prefix,
                    "version": after["version"],
                    "firmware_revision": after["firmware_revision"],
                    "serial_number": after["serial_number"],
                    "device": after["device"],
                    "replay": "",
                }
                assert m.get("mcu_bridge_info", **info) == 1
                last = n
                for _ in range(3):
                    m = await exp.until(
                        lambda m: m.get("mcu_bridge_frames_total", prefix=r1.prefix, type="D") != last, what="frames move"
                    )
                    now = m.get("mcu_bridge_frames_total", prefix=r1.prefix, type="D")
                    assert now > last
                    last = now

                # Batteries: exactly the values of a McuData frame the simulator sent.
                with Subscription(r1.session, f"{r1.prefix}/data", maxlen=2000) as sub:
                    seen = collections.deque(maxlen=2000)
                    while len(seen) < 50:  # the subscription is live, and some frames back
                        seen.append(_power(json.loads((await sub.next(5)).payload.to_bytes())))
                    m = await exp.scrape()
                    shown = tuple(
                        m.get(f"mcu_bridge_battery_{unit}", prefix=r1.prefix, battery=b)
                        for b in "12"
                        for unit in ("volts", "amperes")
                    )
                    deadline = time.monotonic() + 5
                    while shown not in seen:  # a frame the exporter had may reach us a moment later
                        assert time.monotonic() < deadline, (shown, list(seen)[-5:])
                        seen.append(_power(json.loads((await sub.next(5)).payload.to_bytes())))
                assert 10 < shown[0] < 20 and 10 < shown[2] < 20

                # The e-stop engaged through the real CLI shows as 1, on that robot only.
                for d in (r1, r2):
                    for stop in ("software", "hardware", "battery_low"):
                        assert m.get("mcu_bridge_emergency_stop", prefix=d.prefix, stop=stop) == 0
                code, out, err = await run_cli("call", "software_emergency_stop", "enabled=true", "--prefix", r1.prefix, *cli)
                assert code == 0, err
                m = await exp.until(
                    lambda m: m.get("mcu_bridge_emergency_stop", prefix=r1.prefix, stop="software") == 1
                    and m.get("mcu_bridge_commands_ok_total", prefix=r1.prefix, command="software_emergency_stop") == 1,
                    what="software e-stop shown",
                )
                assert m.get("mcu_bridge_emergency_stop", prefix=r2.prefix, stop="software") == 0
                assert m.get("mcu_bridge_commands_failed_total", prefix=r1.prefix, command="software_emergency_stop") is None

                # A command the read-only bridge refuses counts as failed there.
                code, out, err = await run_cli("call", "inverse_kinematics", "x=0.1", "y=0", "rotation=0", "--prefix", r2.prefix, *cli)
                assert code == 1 and "read_only" in out, (out, err)
                m = await exp.until(
                    lambda m: m.get("mcu_bridge_commands_failed_total", prefix=r2.prefix, command="inverse_kinematics") == 1,
                    what="failed command counted",
                )
                assert m.get("mcu_bridge_commands_ok_total", prefix=r2.prefix, command="inverse_kinematics") is None
                assert m.get("mcu_bridge_commands_failed_total", prefix=r1.prefix, command="inverse_kinematics") is None

                code, err = await exp.stop(signal.SIGTERM)
                assert code == 0, err
                assert "Traceback" not in err


async def test_a_bridge_that_goes_away_leaves_within_the_bound():
    group = unique_prefix("exp")
    async with Router() as router:
        via = ["--mode", "client", "--connect", endpoint(router.zport)]
        async with Daemon("--simulate", *via, prefix=f"{group}/r1") as r1, Daemon("--simulate", *via, prefix=f"{group}/r2") as r2:
            await _fleet_ready(router, r1, r2)
            async with Exporter(router.zport, f"{group}/*", "--forget", str(FORGET)) as exp:
                await exp.until(lambda m: _is_up(m, r1.prefix) and _is_up(m, r2.prefix), what="both bridges up")

                # A frozen bridge keeps its token (until Zenoh's 10 s lease), but
                # its status stops: up 0 after the status timeout, not before.
                r2.signal(signal.SIGSTOP)
                try:
                    t0 = time.monotonic()
                    m = await exp.until(
                        lambda m: m.get("mcu_bridge_up", prefix=r2.prefix) == 0, STATUS_TIMEOUT + 3, "frozen bridge down"
                    )
                    elapsed = time.monotonic() - t0
                    assert STATUS_TIMEOUT - 1.5 <= elapsed <= STATUS_TIMEOUT + 2, elapsed
                    assert m.of(r2.prefix) == {"mcu_bridge_up"}
                    assert _is_up(m, r1.prefix)
                finally:
                    r2.signal(signal.SIGCONT)
                await exp.until(lambda m: _is_up(m, r2.prefix), 10, "thawed bridge up again")

                # A clean exit withdraws the token: every series but up 0 ends at once,
                # and up 0 stays for --forget seconds.
                r1.signal(signal.SIGTERM)
                assert await reap(r1.proc, 15) == 0
                t0 = time.monotonic()
                m = await exp.until(lambda m: m.get("mcu_bridge_up", prefix=r1.prefix) == 0, STATUS_TIMEOUT, "stopped bridge down")
                down = time.monotonic()
                assert down - t0 < STATUS_TIMEOUT - 1, down - t0  # the token's delete, not the timeout
                assert m.of(r1.prefix) == {"mcu_bridge_up"}
                m = await exp.until(lambda m: not m.of(r1.prefix), FORGET + 3, "stopped bridge forgotten")
                assert time.monotonic() - down >= FORGET - 0.5
                assert _is_up(m, r2.prefix)

                code, err = await exp.stop(signal.SIGINT)  # Ctrl-C
                assert code == 0, err
                assert "Traceback" not in err

