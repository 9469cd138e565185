import os
import sys
import tempfile
from pathlib import Path

# Make tests/harness.py and friends importable from every test module.
sys.path.insert(0, str(Path(__file__).resolve().parent))


import json as _json

import procs
import pytest
from hang_guard import pytest_timeout_set_timer  # noqa: F401  (the suite's per-test timeout; see hang_guard.py)

#: A copy of ../shared/protocol-vectors.json, so a clone tests on its own;
#: test_protocol_vectors checks the copy against shared/ when that is present.
VECTORS = Path(__file__).resolve().parent / "data" / "protocol-vectors.json"
SHARED_VECTORS = Path(__file__).resolve().parent.parent.parent / "shared" / "protocol-vectors.json"


@pytest.fixture(scope="session")
def vectors():
    return _json.loads(VECTORS.read_text())


def pytest_configure(config):
    """With PYTHONDONTWRITEBYTECODE set (no bytecode next to the sources),
    every process the suite starts compiled the project from source again,
    and every xdist worker rewrote every test module again: a third of a
    CLI's start, 3 s of CPU per worker. Its bytecode goes to a cache of its
    own instead (PYTHONPYCACHEPREFIX, in the temp directory), still nothing
    next to the sources; what the processes do is the same."""
    if not os.environ.get("PYTHONDONTWRITEBYTECODE") or os.environ.get("PYTHONPYCACHEPREFIX"):
        return
    prefix = str(Path(tempfile.gettempdir()) / f"mcub-pycache-{os.getuid()}")
    os.environ.pop("PYTHONDONTWRITEBYTECODE")
    os.environ["PYTHONPYCACHEPREFIX"] = prefix  # the workers and every child
    sys.dont_write_bytecode = False  # and this process, for what it has yet to import
    sys.pycache_prefix = prefix


#: Modules whose tests compute in the worker only: no process, no port, no timer.
_COMPUTATION_ONLY = frozenset({
    "test_protocol_commands.py", "test_protocol_decoder.py", "test_protocol_schema.py",
    "test_protocol_vectors.py", "test_decoder_fast_path.py", "test_ros2_messages.py",
    "test_ros2_wire.py", "test_schemas.py", "test_config.py", "test_tools_units.py",
    "test_sim_firmware.py", "test_docs_links.py",
})

#: Scopes of a fixture that one worker builds and its tests then share.
_SHARED_SCOPES = ("module", "class", "package")


def pytest_collection_modifyitems(config, items):
    """The tests that share a costly module-scoped fixture (a TLS fleet, a
    browser stack) run on one worker (`--dist loadgroup`), which builds it
    once: spread over the workers, each would build its own (seconds of
    processes and CPU per copy), and built again whenever its tests came
    back after another module's. The module's other tests stay free to run
    anywhere. A test that has its own `xdist_group` mark keeps it.

    A module whose shared tests are too long for one worker says into how
    many groups they go (`SHARED_FIXTURE_GROUPS = 2`: every other test):
    each group's worker builds the fixture for its own.

    xdist hands out the groups (the largest first) before the single tests,
    so a long group never starts last."""
    seen: dict[str, int] = {}
    for item in items:
        if item.get_closest_marker("xdist_group") is not None:
            continue
        info = getattr(item, "_fixtureinfo", None)
        if info is None:
            continue
        shared = sorted(
            f"{defs[-1].baseid}::{name}"
            for name, defs in info.name2fixturedefs.items()
            if name in info.names_closure and defs and defs[-1].scope in _SHARED_SCOPES
        )
        if not shared:
            continue
        group = "+".join(shared)
        split = getattr(item.module, "SHARED_FIXTURE_GROUPS", 1)
        if split > 1:
            index = seen.get(group, 0)
            seen[group] = index + 1
            group += f"#{index % split}"
        item.add_marker(pytest.mark.xdist_group(group))
    # The tests that are pure computation in the worker (no process, no
    # port, no clock) go last: they are the ones that fill a worker's tail in
    # short, even steps. A test of processes handed out last could leave one
    # worker running it for seconds after the others have finished.
    items.sort(key=lambda item: Path(str(item.fspath)).name in _COMPUTATION_ONLY)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A failed test's report shows the tail of the stderr of every child
    process it started (procs.spawn): the daemon's log says why, most often."""
    if call.when == "setup":
        procs.CHILDREN.clear()
    outcome = yield
    report = outcome.get_result()
    if report.failed:
        for proc in procs.CHILDREN:
            log = getattr(proc, "log", None)
            if log is not None and log.lines:
                title = f"stderr of {procs.describe(proc.args)} (exit code {proc.returncode})"
                report.sections.append((title, log.tail()))
