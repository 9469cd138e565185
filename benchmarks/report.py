"""RESULTS.md's tables and docs/benchmarks.md's figures, rendered from a
results file written by `run.py --json` and from the dashboard's results
file written by `dashboard.py`: no figure is typed in by hand.

    python benchmarks/report.py [RESULTS_JSON] [--dashboard FILE]          # rewrite the blocks
    python benchmarks/report.py [RESULTS_JSON] [--dashboard FILE] --check  # exit 1 if a block is stale

RESULTS_JSON defaults to benchmarks/results.json (the committed full run),
--dashboard to benchmarks/dashboard-results.json (the committed dashboard
run; its figures are read under the key "dashboard"). Each generated block
sits between `<!-- report:NAME -->` and `<!-- /report:NAME -->` in
benchmarks/RESULTS.md or docs/benchmarks.md (indented markers, e.g. inside
a list item, get their block indented alike); the prose around the blocks
is written by hand and carries no figure. A measure missing from the results
renders as "(not in this results file)".

Each section's blocks are rendered by a module of `report_sections/`;
this file maps block names to them, reads the results and rewrites the
files. tests/test_benchmarks_report.py checks that the committed files
match the committed results file.
"""

from __future__ import annotations

import argparse
import difflib
import json
import re
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
sys.path.insert(0, str(HERE))

from report_sections import (  # noqa: E402
    before_after,
    codec,
    dashboard,
    fleet,
    latency,
    query,
    resources,
    ros2,
    run,
    summary,
    throughput,
)

DEFAULT_RESULTS = HERE / "results.json"
DEFAULT_DASHBOARD = HERE / "dashboard-results.json"
TARGETS = {"RESULTS.md": HERE / "RESULTS.md", "docs/benchmarks.md": ROOT / "docs" / "benchmarks.md"}

BLOCKS = {
    "run": run.block_run,
    "targets": run.block_targets,
    "codec": codec.block_codec,
    "latency": latency.block_latency,
    "query": query.block_query,
    "query-profile": query.block_query_profile,
    "resources": resources.block_resources,
    "cpu-split": resources.block_cpu_split,
    "frame-costs": resources.block_frame_costs,
    "threads-idle": resources.block_threads_idle,
    "threads-100hz": resources.block_threads_100hz,
    "sweep": throughput.block_sweep,
    "loss-free": throughput.block_loss_free,
    "fanout": throughput.block_fanout,
    "fleet": fleet.block_fleet,
    "fleet-model": fleet.block_fleet_model,
    "before-after": before_after.block_before_after,
    "ros2": ros2.block_ros2,
    "readme": summary.block_readme,
    "readme-ros2": ros2.block_readme_ros2,
    "readme-dashboard": dashboard.block_readme_dashboard,
}
# Blocks of docs/benchmarks.md only (named for the README, where they were
# first); every other block is in RESULTS.md.
PAGE_BLOCKS = ("readme", "readme-ros2", "readme-dashboard")

_BLOCK = re.compile(r"^([ \t]*)(<!-- report:([\w-]+) -->\n)(.*?)^\1(<!-- /report:\3 -->)", re.S | re.M)


def render_text(text: str, res: dict) -> str:
    """`text` with every report block filled from `res`. Unknown block
    names raise KeyError: a typo must not leave a stale table in place."""

    def fill(m: re.Match) -> str:
        indent, name = m.group(1), m.group(3)
        if name not in BLOCKS:
            raise KeyError(f"unknown report block {name!r} (known: {', '.join(BLOCKS)})")
        body = "".join(indent + line if line.strip() else line for line in BLOCKS[name](res).rstrip("\n").splitlines(True))
        return indent + m.group(2) + body + "\n" + indent + m.group(5)

    return _BLOCK.sub(fill, text)


def blocks_in(text: str) -> list[str]:
    return [m.group(3) for m in _BLOCK.finditer(text)]


def load(results: str | Path = DEFAULT_RESULTS, dashboard: str | Path | None = DEFAULT_DASHBOARD) -> dict:
    """The results file, with the dashboard's own results file under
    "dashboard" (it is measured apart: a browser, not run.py). A dashboard
    file that does not exist leaves that block missing."""
    res = json.loads(Path(results).read_text())
    if dashboard is not None and Path(dashboard).exists():
        res["dashboard"] = json.loads(Path(dashboard).read_text())
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="?", default=str(DEFAULT_RESULTS))
    ap.add_argument("--dashboard", metavar="FILE", default=str(DEFAULT_DASHBOARD),
                    help="the dashboard's results file (benchmarks/dashboard.py writes it)")
    ap.add_argument("--check", action="store_true", help="exit 1 (with a diff) if a file is not what the results give")
    args = ap.parse_args(argv)
    res = load(args.results, args.dashboard)
    stale = False
    for label, path in TARGETS.items():
        old = path.read_text()
        new = render_text(old, res)
        if new == old:
            continue
        if args.check:
            stale = True
            sys.stdout.writelines(difflib.unified_diff(old.splitlines(True), new.splitlines(True), label, label + " (generated)"))
        else:
            path.write_text(new)
            print(f"updated {path.relative_to(ROOT)}")
    return 1 if stale else 0


if __name__ == "__main__":
    sys.exit(main())
