"""benchmarks/report.py: the committed RESULTS.md and README tables are what
the committed results file gives, and the generator puts each figure of a
results file where it belongs (no timing is asserted anywhere)."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BENCH = ROOT / "benchmarks"
sys.path.insert(0, str(BENCH))

import report  # noqa: E402

RESULTS = json.loads((BENCH / "results.json").read_text())


def test_committed_files_match_the_committed_results():
    proc = subprocess.run([sys.executable, str(BENCH / "report.py"), "--check"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, "RESULTS.md / README.md differ from benchmarks/results.json; run benchmarks/report.py\n" + proc.stdout[-4000:]


def test_results_file_says_when_where_and_with_what():
    meta = RESULTS["meta"]
    assert meta["date"] and not meta["quick"]
    for key in ("cpu_model", "cpus", "mem_total_mb", "kernel", "load_avg_start", "load_avg_end"):
        assert meta["machine"].get(key) is not None, key
    for key in ("python", "eclipse-zenoh", "msgspec", "mcu-bridge", "git_commit"):
        assert meta["versions"].get(key), key
    for name in ("codec", "latency", "query", "resources", "throughput", "fleet"):
        assert name in RESULTS and "error" not in RESULTS[name], name


def test_every_block_in_the_docs_is_known_and_filled():
    for path in report.TARGETS.values():
        text = path.read_text()
        names = report.blocks_in(text)
        assert names, path
        for name in names:
            assert name in report.BLOCKS, name
    assert "readme" in report.blocks_in((ROOT / "README.md").read_text())
    results_blocks = set(report.blocks_in((BENCH / "RESULTS.md").read_text()))
    assert set(report.BLOCKS) - {"readme"} <= results_blocks


def test_a_changed_figure_changes_the_rendered_tables():
    res = copy.deepcopy(RESULTS)
    res["codec"]["decode_fps"] = 123_457
    res["resources"]["runs"][0]["daemon_cpu_pct"] = 9.87
    res["throughput"]["sweeps"]["bridge"]["max_zero_loss_fps_first"] = 31_337
    res["query"]["deliver_p50_ratio"] = 4.56
    text = "x\n<!-- report:readme -->\nold\n<!-- /report:readme -->\ny\n"
    out = report.render_text(text, res)
    assert out.startswith("x\n<!-- report:readme -->\n") and out.endswith("<!-- /report:readme -->\ny\n")
    assert "old" not in out
    for figure in ("123,457", "9.87", "31,337", "4.56x"):
        assert figure in out, figure
    assert report.render_text(text, RESULTS) != out


def test_each_block_renders_from_its_own_figures():
    res = RESULTS
    assert f"{res['codec']['struct_unpack_fps']:,}" in report.block_codec(res)
    lat = res["latency"]["100hz"]
    assert report.fmt(lat["bridge"]["latency"]["p50_us"]) in report.block_latency(res)
    assert report.fmt(res["query"]["bridge"]["deliver"]["p50_us"]) in report.block_query(res)
    sweep = report.block_loss_free(res)
    for name, sw in res["throughput"]["sweeps"].items():
        assert name in sweep and sw["writer"] in sweep
    for n in res["fleet"]:
        assert f"N={n} bridge" in report.block_fleet(res)
    idle = res["resources"]["idle_cpu_pct"]["bridge"]
    assert report.pct(idle) in report.block_resources(res)


def test_missing_measures_render_as_missing_not_as_old_figures():
    res = {"meta": RESULTS["meta"], "codec": {"error": "RuntimeError: boom"}}
    for name, fn in report.BLOCKS.items():
        if name in ("run", "readme"):
            continue
        assert fn(res) == report.MISSING, name
    assert report.block_readme(res) == report.MISSING


def test_unknown_block_is_an_error():
    with pytest.raises(KeyError):
        report.render_text("<!-- report:no-such-table -->\n<!-- /report:no-such-table -->", RESULTS)


def test_fleet_model_follows_the_measured_router_cost():
    res = copy.deepcopy(RESULTS)
    m = report.fleet_model(res)
    assert m is not None and m["router_us_per_msg"] > 0
    n = str(m["robots"])
    res["fleet"][n]["bridge"]["router_cpu_pct"] *= 2
    assert report.fleet_model(res)["router_us_per_msg"] == pytest.approx(2 * m["router_us_per_msg"])
    # A fleet that lost frames is not the one the model is built on.
    res["fleet"][n]["bridge"]["lost"] = 5
    m2 = report.fleet_model(res)
    assert m2 is None or m2["robots"] != m["robots"]


def test_span_and_formatting():
    assert report.span([1.0, 1.0]) == "1.00"
    assert report.span([2.5, 1.25], unit=" %") == "1.25–2.50 %"
    assert report.span([None]) == "–"
    assert report.fmt(1234567) == "1,234,567"
    assert report.fmt(None) == "–"
