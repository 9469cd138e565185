"""benchmarks/report.py: the committed tables of RESULTS.md and
docs/benchmarks.md are what the committed results files give
(benchmarks/results.json and benchmarks/dashboard-results.json), and the
generator puts each figure of a results file where it belongs (no timing is
asserted anywhere)."""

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
from report_sections.codec import block_codec  # noqa: E402
from report_sections.dashboard import DASHBOARD_KEYS, block_readme_dashboard  # noqa: E402
from report_sections.fleet import block_fleet, fleet_model, kept_up  # noqa: E402
from report_sections.formatting import MISSING, fmt, pct, span  # noqa: E402
from report_sections.latency import block_latency  # noqa: E402
from report_sections.query import block_query  # noqa: E402
from report_sections.resources import block_resources  # noqa: E402
from report_sections.ros2 import block_readme_ros2, block_ros2, ros2_cpu_split  # noqa: E402
from report_sections.summary import block_readme  # noqa: E402
from report_sections.throughput import block_loss_free  # noqa: E402

RESULTS = report.load()  # results.json, with dashboard-results.json under "dashboard"


def test_committed_files_match_the_committed_results():
    proc = subprocess.run([sys.executable, str(BENCH / "report.py"), "--check"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, ("RESULTS.md / docs/benchmarks.md differ from benchmarks/results.json and "
                                  "benchmarks/dashboard-results.json; run benchmarks/report.py\n" + proc.stdout[-4000:])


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
    assert set(report.PAGE_BLOCKS) <= set(report.blocks_in((ROOT / "docs" / "benchmarks.md").read_text()))
    # The README is not a file the report writes: a block there would never be filled.
    assert report.blocks_in((ROOT / "README.md").read_text()) == []
    results_blocks = set(report.blocks_in((BENCH / "RESULTS.md").read_text()))
    assert set(report.BLOCKS) - set(report.PAGE_BLOCKS) <= results_blocks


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
    assert f"{res['codec']['struct_unpack_fps']:,}" in block_codec(res)
    lat = res["latency"]["100hz"]
    assert fmt(lat["bridge"]["latency"]["p50_us"]) in block_latency(res)
    assert fmt(res["query"]["bridge"]["deliver"]["p50_us"]) in block_query(res)
    sweep = block_loss_free(res)
    for name, sw in res["throughput"]["sweeps"].items():
        assert name in sweep and sw["writer"] in sweep
    for n in res["fleet"]:
        assert f"N={n} bridge" in block_fleet(res)
    idle = res["resources"]["idle_cpu_pct"]["bridge"]
    assert pct(idle) in block_resources(res)


def test_readme_ros2_block_follows_the_results():
    res = copy.deepcopy(RESULTS)
    r = res["ros2"]
    r["cpu_ratio"] = 1.23
    r["imu_tf"]["ros2_odom"]["latency"]["p50_us"] = 987.6
    r["cdr_cost"]["ours_us"] = 12.3
    r["imu_tf"]["latency_target_met"] = False
    res["meta"]["date"] = "2099-01-02T03:04:05+00:00"
    out = block_readme_ros2(res)
    for figure in ("1.23x", "987.6 vs", "12.3 µs", "2026-02 +tf: **missed**", "2099-01-02T03:04:05+00:00"):
        assert figure in out, figure
    assert out != block_readme_ros2(RESULTS)
    # The ROS 2 table of docs/benchmarks.md is the RESULTS.md table's figures, not others.
    base = RESULTS["ros2"]
    for figure in (fmt(base["cpu_ratio"]), fmt(base["ros2_odom"]["latency"]["p50_us"]),
                   fmt(base["cdr_cost"]["serialize_cdr_us"])):
        assert figure in block_readme_ros2(RESULTS) and figure in block_ros2(RESULTS), figure


def test_ros2_targets_show_the_threshold_the_run_recorded():
    res = copy.deepcopy(RESULTS)
    for x in (res["ros2"], res["ros2"]["imu_tf"]):
        x["cpu_ratio_target"], x["latency_ratio_target"] = 2.5, 1.75
    out = block_readme_ros2(res)
    assert "at most 2.5x — " in out and "at most 1.75x — " in out
    assert "at most 1.75x: " in block_ros2(res)
    # A file without the thresholds (written before ros2.py recorded them)
    # states whether each was met and names no threshold of its own.
    for x in (res["ros2"], res["ros2"]["imu_tf"]):
        del x["cpu_ratio_target"], x["latency_ratio_target"]
    assert "at most" not in block_readme_ros2(res)


def test_ros2_cpu_split_is_the_conversion_cost_at_the_runs_frame_rate():
    r = copy.deepcopy(RESULTS["ros2"])
    r.update(frames=1000, seconds=10.0)
    r["plain"]["cpu_pct"], r["ros2_native"]["cpu_pct"], r["cdr_cost"]["ours_us"] = 2.0, 3.0, 25.0
    split = ros2_cpu_split(r)
    # 25 µs x 100 frames/s = 2.5 ms of CPU a second = 0.25 % of one core.
    assert split["added_pct"] == pytest.approx(1.0) and split["conversion_pct"] == pytest.approx(0.25)
    assert split["share"] == pytest.approx(0.25)
    r["cdr_cost"]["ours_us"] = None
    assert ros2_cpu_split(r) is None


def test_readme_dashboard_block_shows_every_figure_it_reads():
    # Distinct figures per key: each must come out where the block puts it.
    d = {k: 100 + i + 0.25 for i, k in enumerate(DASHBOARD_KEYS)}
    d.update(date="2099-01-02T03:04:05+00:00", load_avg=[7.77, 8.88, 9.99], plot_note="buffer note 4242",
             requests_outside_loopback=["http://x/", "http://y/"], cpu_target_met=False)
    out = " ".join(block_readme_dashboard({"dashboard": d}).split())  # unwrapped
    for k in DASHBOARD_KEYS:
        if isinstance(d[k], float):
            assert str(d[k]) in out, k
    for figure in ("2099-01-02T03:04:05+00:00", "7.77", "9.99", "buffer note 4242", "requests outside loopback: 2",
                   f"target at most {d['cpu_target_pct']:g} %: **missed**"):
        assert figure in out, figure
    assert block_readme_dashboard(RESULTS) != block_readme_dashboard({"dashboard": d})


def test_dashboard_results_are_read_from_their_own_file(tmp_path):
    d = copy.deepcopy(RESULTS["dashboard"])
    d["page_fps"] = 43.21
    f = tmp_path / "dash.json"
    f.write_text(json.dumps(d))
    res = report.load(BENCH / "results.json", f)
    assert "43.21 frames/s" in " ".join(block_readme_dashboard(res).split())
    assert block_readme_dashboard(report.load(BENCH / "results.json", tmp_path / "none.json")) == MISSING


def test_indented_blocks_keep_their_indent():
    """A block inside a list item (as the dashboard's was in the README)
    stays inside it: every line of the block, and its end marker, are
    indented like its start marker, and rendering again changes nothing."""
    text = "- item\n  <!-- report:readme-dashboard -->\n  old\n  <!-- /report:readme-dashboard -->\n- next\n"
    out = report.render_text(text, RESULTS)
    lines = out.splitlines()
    i, j = lines.index("  <!-- report:readme-dashboard -->"), lines.index("  <!-- /report:readme-dashboard -->")
    assert j > i + 1 and all(x.startswith("  ") for x in lines[i:j + 1] if x), out
    assert "old" not in out and out.endswith("- next\n")
    assert report.render_text(out, RESULTS) == out


def test_missing_measures_render_as_missing_not_as_old_figures():
    res = {"meta": RESULTS["meta"], "codec": {"error": "RuntimeError: boom"}}
    for name, fn in report.BLOCKS.items():
        if name in ("run", "readme"):
            continue
        assert fn(res) == MISSING, name
    assert block_readme(res) == MISSING
    # Parts of a measure missing (an older or partial file): the block
    # renders, with "–" where a figure is not in the file.
    partial = {"meta": RESULTS["meta"], "ros2": {k: v for k, v in RESULTS["ros2"].items() if k not in ("imu_tf", "cdr_cost")},
               "dashboard": {"date": RESULTS["dashboard"]["date"]}}
    partial["ros2"]["plain"] = {}
    out = block_readme_ros2(partial)
    assert "2026-02" not in out and "conversion" not in out and "vs – of a core" in out
    assert "2026-02" not in block_ros2(partial)
    assert "**– of one core**" in " ".join(block_readme_dashboard(partial).split())


def test_unknown_block_is_an_error():
    with pytest.raises(KeyError):
        report.render_text("<!-- report:no-such-table -->\n<!-- /report:no-such-table -->", RESULTS)


def test_fleet_model_plans_with_the_costliest_fleet_that_kept_up():
    res = copy.deepcopy(RESULTS)
    m = fleet_model(res)
    assert m is not None and m["router_us_per_msg"] > 0 and len(m["spread"]) >= 2
    assert m["router_us_per_msg"] == max(m["spread"])
    n, kind = str(m["robots"]), m["kind"]
    res["fleet"][n][kind]["router_cpu_pct"] *= 2
    assert fleet_model(res)["router_us_per_msg"] == pytest.approx(2 * m["router_us_per_msg"])
    # Another fleet made the costliest: the model follows it.
    other = next((k, x) for k, v in res["fleet"].items() if k.isdigit() and int(k) >= 16
                 for x in (v["bridge"], v["bare"]) if (k, x["kind"]) != (n, kind) and kept_up(x))
    other[1]["router_cpu_pct"] *= 10
    m3 = fleet_model(res)
    assert (str(m3["robots"]), m3["kind"]) == (other[0], other[1]["kind"])
    # A fleet that lost nothing but received too little (frames late, or
    # never produced) did not keep up: neither the model nor the summary
    # calls it fine.
    behind = copy.deepcopy(res)
    x = behind["fleet"][other[0]][other[1]["kind"]]
    x["received_fps"] = 0.75 * x["expected_fps"]
    assert not kept_up(x)
    m4 = fleet_model(behind)
    assert (str(m4["robots"]), m4["kind"]) != (other[0], other[1]["kind"])
    largest = max((k for k in RESULTS["fleet"] if k.isdigit() and kept_up(RESULTS["fleet"][k]["bridge"])), key=int)
    assert f"{largest} bridges behind one router (the largest" in block_readme(RESULTS)
    late = copy.deepcopy(RESULTS)
    late["fleet"][largest]["bridge"]["received_fps"] = 0.75 * late["fleet"][largest]["bridge"]["expected_fps"]
    text = block_readme(late)
    assert f"{largest} bridges behind one router (the largest" not in text
    assert "(behind: it did not keep up)" in text
    assert "every size kept up" not in text
    # A fleet that lost frames is not one the model is built on.
    res["fleet"][other[0]][other[1]["kind"]]["lost"] = 5
    m2 = fleet_model(res)
    assert m2 is None or (str(m2["robots"]), m2["kind"]) != (other[0], other[1]["kind"])


def test_span_and_formatting():
    assert span([1.0, 1.0]) == "1.00"
    assert span([2.5, 1.25], unit=" %") == "1.25–2.50 %"
    assert span([None]) == "–"
    assert fmt(1234567) == "1,234,567"
    assert fmt(None) == "–"


@pytest.mark.timeout(150)
def test_dashboard_benchmark_writes_what_the_readme_block_reads(tmp_path):
    """benchmarks/dashboard.py (real bridge, dashboard, Chromium; one-second
    windows) writes every figure the docs/benchmarks.md block reads, to
    --json FILE rather than over the committed file, and the block renders
    from it."""
    out = tmp_path / "dashboard.json"
    committed = (BENCH / "dashboard-results.json").read_bytes()
    proc = subprocess.run([sys.executable, str(BENCH / "dashboard.py"), "--seconds", "1", "--json", str(out)],
                          capture_output=True, text=True, timeout=140)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert (BENCH / "dashboard-results.json").read_bytes() == committed
    d = json.loads(out.read_text())
    assert set(DASHBOARD_KEYS) <= set(d), set(DASHBOARD_KEYS) - set(d)
    assert d["requests_outside_loopback"] == []
    text = " ".join(block_readme_dashboard(report.load(BENCH / "results.json", out)).split())
    assert f"**{d['page_fps']} frames/s**" in text and f"target at most {d['cpu_target_pct']:g} %" in text


# --- the targets of issue #23 (benchmarks/run.py) ---------------------------------

import run as bench_run  # noqa: E402
from report_sections.run import block_targets  # noqa: E402

ISSUE_23_TARGETS = {
    "ros2_no_reader_cpu_le_1.1x_run",
    "ros2_all_read_cpu_le_1.4x_run",
    "data_cpu_100hz_le_1.15x_relay_every_run",
    "loss_free_dropping_writer_ge_relay",
    "command_deliver_p50_le_1.15x_relay",
    "command_deliver_p99_le_1.15x_relay",
    "command_reply_p50_le_1.15x_relay",
    "command_reply_p99_le_1.15x_relay",
}


def _issue_23_results() -> dict:
    """The committed results with the figures a run made since the #23
    targets would hold too (the no-reader daemon of the ROS 2 measure)."""
    res = copy.deepcopy(RESULTS)
    for x in (res["ros2"], res["ros2"]["imu_tf"]):
        x["no_reader_cpu_ratio"], x["no_reader_cpu_target_met"] = 1.05, True
    return res


def test_targets_are_exactly_the_issues_each_against_its_same_run_baseline():
    res = _issue_23_results()
    t = bench_run.targets(res)
    assert set(t) == ISSUE_23_TARGETS
    th = res["throughput"]["sweeps"]
    ours, relay = th["bridge_dropping"]["max_zero_loss_fps_first"], th["relay_dropping"]["max_zero_loss_fps_first"]
    assert t["loss_free_dropping_writer_ge_relay"]["value"] == (round(ours / relay, 2) if relay else None)
    assert t["loss_free_dropping_writer_ge_relay"]["met"] == (bool(relay) and ours >= relay)
    assert f"{ours:,}" in t["loss_free_dropping_writer_ge_relay"]["detail"]
    q = res["query"]
    for what in ("deliver", "reply"):
        for p in ("p50", "p99"):
            x = t[f"command_{what}_{p}_le_1.15x_relay"]
            assert x["value"] == round(q["bridge"][what][f"{p}_us"] / q["relay"][what][f"{p}_us"], 2)
            assert x["met"] == (x["value"] <= 1.15)
    assert t["data_cpu_100hz_le_1.15x_relay_every_run"]["value"] == res["resources"]["vs_relay_max"]
    assert t["ros2_all_read_cpu_le_1.4x_run"]["value"] == max(res["ros2"]["cpu_ratio"], res["ros2"]["imu_tf"]["cpu_ratio"])
    # Only measures that ran have targets; none of the stale names is left.
    assert set(bench_run.targets({"meta": {}, "resources": res["resources"]})) == {"data_cpu_100hz_le_1.15x_relay_every_run"}
    assert not {"ros2_cpu_le_2x_plain", "cpu_100hz_le_1.0x_relay_every_run", "zero_loss_ge_5000fps"} & set(t)


def test_each_target_is_met_only_within_its_threshold():
    res = _issue_23_results()
    r = res["resources"]
    r["runs"] = [dict(r["runs"][0], vs_relay=1.1), dict(r["runs"][0], vs_relay=1.16)]
    r["vs_relay_max"], r["vs_relay_target_met"] = 1.16, False
    sw = res["throughput"]["sweeps"]
    sw["bridge_dropping"]["max_zero_loss_fps_first"], sw["relay_dropping"]["max_zero_loss_fps_first"] = 40000, 20000
    q = res["query"]
    q["bridge"]["reply"]["p99_us"], q["relay"]["reply"]["p99_us"] = 1150.0, 1000.0
    q["bridge"]["deliver"]["p50_us"], q["relay"]["deliver"]["p50_us"] = 1160.0, 1000.0
    for key in [k for k in q if k.startswith("vs_relay_")]:
        del q[key]  # without query.py's own ratios they are computed from the figures
    q["vs_relay_reply_p50_ratio"] = 0.99  # the command path's own key wins where query.py gives one
    res["ros2"]["imu_tf"]["no_reader_cpu_ratio"], res["ros2"]["imu_tf"]["no_reader_cpu_target_met"] = 1.2, False
    t = bench_run.targets(res)
    assert t["data_cpu_100hz_le_1.15x_relay_every_run"] == {
        "value": 1.16, "met": False, "detail": "daemon/relay per run: 1.1x, 1.16x"}
    assert t["loss_free_dropping_writer_ge_relay"]["value"] == 2.0 and t["loss_free_dropping_writer_ge_relay"]["met"]
    assert t["command_reply_p99_le_1.15x_relay"]["value"] == 1.15 and t["command_reply_p99_le_1.15x_relay"]["met"]
    assert t["command_deliver_p50_le_1.15x_relay"]["value"] == 1.16 and not t["command_deliver_p50_le_1.15x_relay"]["met"]
    assert t["command_reply_p50_le_1.15x_relay"]["value"] == 0.99
    assert t["ros2_no_reader_cpu_le_1.1x_run"]["value"] == 1.2 and not t["ros2_no_reader_cpu_le_1.1x_run"]["met"]
    # The targets table shows what each ratio was made of.
    out = block_targets({"targets": t})
    assert "daemon/relay per run: 1.1x, 1.16x" in out and "**missed**" in out and "40,000 vs the relay's 20,000" in out


def test_ros2_conversion_rows_name_what_the_run_timed():
    res = copy.deepcopy(RESULTS)
    c = res["ros2"]["cdr_cost"]
    c.pop("templates_us", None)  # a results file from before the precompiled layouts timed the templates as the bridge's
    assert "templates + reused buffers | " + fmt(c["ours_us"]) in block_ros2(res)
    c["ours_us"], c["templates_us"] = 3.4, 21.9
    out = block_ros2(res)
    assert "precompiled layouts (the bridge) | 3.40" in out and "templates + reused buffers | 21.9" in out


def test_query_block_shows_the_loop_relay_and_what_the_rules_cost():
    """The loop relay (the command relay under the daemon's threading rules)
    splits the bridge's cost over the command relay in two: what the rules
    cost any bridge, and what the daemon's own code costs. Both ratios come
    from the results' own keys; an older results file without the loop
    relay renders without those rows."""
    res = copy.deepcopy(RESULTS)
    q = res["query"]
    if "loop_relay" not in q:  # (a results file from before the loop relay)
        q["loop_relay"] = copy.deepcopy(q["relay"])
    q["loop_relay"]["deliver"]["p50_us"] = 777.7
    q["loop_relay_vs_relay_deliver_p50_ratio"], q["loop_relay_vs_relay_reply_p50_ratio"] = 1.11, 1.22
    q["vs_loop_relay_deliver_p50_ratio"], q["vs_loop_relay_reply_p50_ratio"] = 1.33, 1.44
    for name in ("loop_relay_vs_relay", "vs_loop_relay"):
        for what in ("deliver", "reply"):
            q[f"{name}_{what}_p99_ratio"] = 0.99
    out = block_query(res)
    assert "loop relay: get → bytes at the pty master" in out and "777.7" in out
    rules = next(line for line in out.splitlines() if "what the threading rules cost" in line)
    own = next(line for line in out.splitlines() if "what the daemon's own code costs" in line)
    assert "1.11 / 1.22" in rules and "1.33 / 1.44" in own
    del q["loop_relay"]
    assert "loop relay" not in block_query(res)


def test_a_baseline_with_nothing_to_compare_is_not_measured_not_met_nor_missed():
    """The relay lost frames at its lowest rate on its first attempt (seen
    in a full run): its loss-free rate is 0, the ratio has no value, and
    the target says "not measured" with why, rather than a result."""
    res = _issue_23_results()
    sw = res["throughput"]["sweeps"]
    sw["bridge_dropping"]["max_zero_loss_fps_first"], sw["relay_dropping"]["max_zero_loss_fps_first"] = 5000, 0
    t = bench_run.targets(res)["loss_free_dropping_writer_ge_relay"]
    assert t["value"] is None and not t["met"]
    assert "5,000 vs the relay's 0" in t["detail"] and t["not_measured"]
    row = next(line for line in block_targets({"targets": {"loss_free_dropping_writer_ge_relay": t}}).splitlines()
               if "loss_free" in line)
    assert "not measured" in row and "missed" not in row and "nothing to compare with" in row
    assert "not measured" in bench_run.targets_render({"loss_free_dropping_writer_ge_relay": t})
    sw["relay_dropping"]["max_zero_loss_fps_first"] = 10000
    t = bench_run.targets(res)["loss_free_dropping_writer_ge_relay"]
    assert t["value"] == 0.5 and not t["met"] and "**missed**" in block_targets({"targets": {"x": t}})


def test_a_bridge_that_measured_nothing_misses_its_targets():
    """"Not measured" is only for a baseline with nothing to compare with:
    a bridge that answered no query (no p50 of its own) misses the command
    targets, and says so."""
    res = _issue_23_results()
    res["query"]["bridge"]["deliver"]["p50_us"] = None
    res["query"]["vs_relay_deliver_p50_ratio"] = None
    t = bench_run.targets(res)["command_deliver_p50_le_1.15x_relay"]
    assert t["value"] is None and not t["met"] and "not_measured" not in t
    assert "**missed**" in block_targets({"targets": {"command_deliver_p50_le_1.15x_relay": t}})
    assert "MISSED" in bench_run.targets_render({"command_deliver_p50_le_1.15x_relay": t})


def test_the_summary_does_not_compare_with_a_relay_that_lost_frames_at_its_lowest_rate():
    res = copy.deepcopy(RESULTS)
    sw = res["throughput"]["sweeps"]
    sw["bridge_dropping"]["max_zero_loss_fps_first"], sw["relay_dropping"]["max_zero_loss_fps_first"] = 5000, 0
    row = next(line for line in block_readme(res).splitlines() if "dropping" in line)
    assert "relay: 0/s (it lost frames at its lowest rate: this run does not compare them)" in row
    sw["relay_dropping"]["max_zero_loss_fps_first"] = 5000
    row = next(line for line in block_readme(res).splitlines() if "dropping" in line)
    assert "relay: 5,000/s" in row and "does not compare" not in row
