"""The README is the newcomer's path: its commands and examples must work.

The CLI and Python examples are taken as written from README.md and from the
pages it sends a user to first (docs/usage.md, docs/deployment.md), and run
against a bridge on the simulator; only the endpoint and the prefix are
changed, so the test does not collide with anything else on the machine
(and the recording's length, see RECORD_SECONDS).
"""

from __future__ import annotations

import asyncio
import re
import shlex
import sys
from pathlib import Path

import pytest
from harness import RunningBridge, endpoint, free_port, unique_prefix
from procs import reap, run, run_cli, spawn

from mcu_bridge.sim import VirtualMcu

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
#: The pages whose shell and Python examples run against a bridge like the README's.
PAGES = (README, *((ROOT / "docs" / name).read_text() for name in ("usage.md", "deployment.md")))

pytestmark = pytest.mark.timeout(120)


def blocks(lang: str, texts: tuple[str, ...] = (README,)) -> list[str]:
    return [b for text in texts for b in re.findall(rf"```{lang}\n(.*?)```", text, re.S)]


def cli_examples(texts: tuple[str, ...] = PAGES) -> list[list[str]]:
    out = []
    for block in blocks("sh", texts):
        for line in block.splitlines():
            line = re.sub(r"\s+#.*$", "", line).strip()
            if not line.startswith("mcu-bridge "):
                continue
            argv = shlex.split(line)[1:]
            out.append(argv)
    return out


def retarget(argv: list[str], **flags: str) -> list[str]:
    """argv with the value of each --FLAG replaced (or the flag added): the
    example's endpoint and prefix become the test's own."""
    argv = list(argv)
    for name, value in flags.items():
        flag = "--" + name.replace("_", "-")
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    return argv


def test_ci_runs_the_readme_test_command():
    test_cmd = [b for b in blocks("sh") if "pytest" in b]
    assert len(test_cmd) == 1
    line = test_cmd[0].strip()
    ci = (ROOT / ".ci" / "run").read_text()
    assert line in ci.splitlines(), ".ci/run must run the README's test command exactly"
    run_cmd = [b for b in blocks("sh") if "--simulate" in b][0].strip()
    assert run_cmd.endswith("mcu-bridge run --simulate")


def test_readme_has_the_examples_this_test_runs():
    # The README's first five minutes...
    first = cli_examples((README,))
    names = {tuple(a[:2]) for a in first}
    assert ("call", "inverse_kinematics") in names and ("watch", "data") in names
    assert {"status", "teleop", "dashboard"} <= {a[0] for a in first}
    # ... and the pages after it.
    assert {"list", "record", "replay"} <= {a[0] for a in cli_examples()}
    assert len(blocks("python", PAGES)) >= 2


def test_the_replay_example_does_not_take_the_bridges_port():
    """docs/usage.md: a replay beside a running bridge needs a port of its own."""
    (replay,) = [a for a in cli_examples() if a[0] == "replay"]
    assert "--listen" in replay
    listen = replay[replay.index("--listen") + 1]
    assert listen.startswith("tcp/127.0.0.1:") and not listen.endswith(":7447")


#: The README records for 10 s (enough to see something in Foxglove); here
#: the same line records 2 s, which its replay then takes again: the
#: recording itself is test_recording's.
RECORD_SECONDS = "2"


def lane(argv: list[str]) -> str:
    """Which of the test's lanes runs an example: the lanes run side by side
    (one bridge answers them all), each in the pages' order. A recording and
    its replay share one; an example that takes its time (`--duration`, the
    open-ended watch) has one of its own; the rest go one after another."""
    if argv[0] in ("record", "replay"):
        return "recording"
    if "--duration" in argv or (argv[0] == "watch" and "--count" not in argv):
        return shlex.join(argv)
    return "in order"


async def test_readme_cli_examples_run_against_a_bridge(tmp_path):
    async with VirtualMcu(seed=11) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        conn = {"connect": endpoint(rb.zport), "prefix": rb.prefix}
        ran: list[list[str]] = []

        async def example(argv: list[str]) -> None:
            if argv[0] in ("record", "replay"):
                # Files in a scratch folder; the replay on a port of its own, under a prefix of its own.
                if argv[0] == "record":
                    argv = retarget(argv, duration=RECORD_SECONDS, **conn)
                else:
                    argv = retarget(argv, listen=endpoint(free_port()), prefix=unique_prefix())
                code, out, err = await run_cli(*argv, cwd=tmp_path, timeout=60)
                assert code == 0, (argv, err)
                if argv[0] == "replay":
                    assert re.search(r"published [1-9]\d* samples", err), err
            elif argv[0] == "watch" and "--count" not in argv:
                # The open-ended watch: start it, see it print, stop it like Ctrl-C.
                proc = await spawn(sys.executable, "-m", "mcu_bridge", *retarget(argv, **conn))
                try:
                    line = await asyncio.wait_for(proc.stdout.readline(), 10)
                    assert b'"transform"' in line
                finally:
                    proc.send_signal(2)
                    assert await reap(proc, 10) == 0
            else:
                code, out, err = await run_cli(*retarget(argv, **conn))
                assert code == 0, (argv, out, err)
                assert out.strip(), argv
            ran.append(argv)

        lanes: dict[str, list[list[str]]] = {}
        for argv in cli_examples():
            if argv[0] == "teleop":
                continue  # needs a terminal: test_tools_terminal drives it in tmux
            if argv[0] == "run":
                continue  # the daemon itself: test_daemon_process covers `run --simulate`
            if argv[0] == "dashboard":
                continue  # a web server: test_dashboard_browser runs the README's line in a browser
            lanes.setdefault(lane(argv), []).append(argv)

        async def run_lane(examples: list[list[str]]) -> None:
            for argv in examples:
                await example(argv)

        async with asyncio.TaskGroup() as tg:  # the first failure cancels the other lanes
            for examples in lanes.values():
                tg.create_task(run_lane(examples))
        assert len(ran) >= 16


async def test_readme_python_examples_run_against_a_bridge():
    async with VirtualMcu(seed=12) as mcu, RunningBridge(mcu.path) as rb:
        await rb.wait_connected()
        for code in blocks("python", PAGES):
            code = code.replace("tcp/127.0.0.1:7447", endpoint(rb.zport))
            code = code.replace('McuClient("mcu"', f'McuClient("{rb.prefix}"')
            code = code.replace('"mcu/cmd/', f'"{rb.prefix}/cmd/')
            rc, out, err = await run(sys.executable, "-c", code, timeout=60)
            assert rc == 0, err
            assert out.strip(), code
