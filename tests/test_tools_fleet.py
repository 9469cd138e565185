"""`list` and `status --prefix '*'` on a fleet: bridges in client mode
behind a router process, one of them without an MCU."""

from __future__ import annotations

import asyncio
import json

import pytest
from harness import endpoint, query, unique_prefix
from procs import Daemon, Router, run_cli

pytestmark = pytest.mark.timeout(120)


async def test_list_and_status_show_every_robot(tmp_path):
    group = unique_prefix("fleet")  # a/b: the robots are a/b/r1, a/b/r2, a/b/r3
    async with Router() as router:
        via = ["--mode", "client", "--connect", endpoint(router.zport)]
        async with Daemon("--simulate", *via, prefix=f"{group}/r1") as r1, Daemon(
            "--simulate", "--simulate-revision", "2026-02", *via, prefix=f"{group}/r2"
        ) as r2, Daemon(*via, port=str(tmp_path / "unplugged"), prefix=f"{group}/r3") as r3:
            for d in (r1, r2):
                await d.connect(router.zport)
                await d.wait_state("connected")
                # The firmware revision is known from the first McuData frame
                # (a 2026-02 MCU sends none for a while after boot).
                deadline = asyncio.get_running_loop().time() + 20
                while True:
                    _, status = await query(d.session, f"{d.prefix}/status")
                    if status.get("firmware_revision") and status.get("data_rate_hz", 0) > 0:
                        break
                    assert asyncio.get_running_loop().time() < deadline, status
                    await asyncio.sleep(0.1)
            await r3.connect(router.zport)
            c = ["--connect", endpoint(router.zport)]

            code, out, err = await run_cli("list", "--prefix", f"{group}/*", *c)
            assert code == 0, err
            lines = out.splitlines()
            assert [line.split()[0] for line in lines] == [f"{group}/r1", f"{group}/r2", f"{group}/r3"]
            f1, f2, f3 = (line.split() for line in lines)
            assert f1[1:3] == ["connected", "2025-11"] and f2[1:3] == ["connected", "2026-02"]
            assert len(f1[3]) == 24 and f1[4].endswith("Hz") and f1[5].endswith("V") and f1[6].endswith("V")
            assert f1[7] == "none"
            assert f3[1] == "disconnected"

            code, out, err = await run_cli("list", "--json", "--prefix", f"{group}/*", *c)
            rows = [json.loads(line) for line in out.splitlines()]
            assert code == 0 and [r["prefix"] for r in rows] == [f"{group}/r1", f"{group}/r2", f"{group}/r3"]
            assert rows[0]["battery1_v"] > 5 and rows[0]["emergency_stops"] == []
            assert rows[2]["state"] == "disconnected" and "unplugged" in rows[2]["last_error"]

            code, out, err = await run_cli("status", "--prefix", f"{group}/*", *c)
            docs = [json.loads(line) for line in out.splitlines()]
            assert code == 0 and sorted(d["prefix"] for d in docs) == [f"{group}/r1", f"{group}/r2", f"{group}/r3"]

            # The default pattern is every bridge behind the router.
            code, out, err = await run_cli("list", *c)
            assert code == 0 and len(out.splitlines()) == 3

        code, out, err = await run_cli("list", "--connect", endpoint(router.zport))
        assert code == 1 and "no live bridge" in err
