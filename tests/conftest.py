import sys
from pathlib import Path

# Make tests/harness.py and friends importable from every test module.
sys.path.insert(0, str(Path(__file__).resolve().parent))


import json as _json

import procs
import pytest

#: A copy of ../shared/protocol-vectors.json, so a clone tests on its own;
#: test_protocol_vectors checks the copy against shared/ when that is present.
VECTORS = Path(__file__).resolve().parent / "data" / "protocol-vectors.json"
SHARED_VECTORS = Path(__file__).resolve().parent.parent.parent / "shared" / "protocol-vectors.json"


@pytest.fixture(scope="session")
def vectors():
    return _json.loads(VECTORS.read_text())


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
