"""Every bench's JSON as its table in docs/benchmarks.md (``python -m drho_world.bench.report``)."""

from __future__ import annotations

import copy
import json
import subprocess
from pathlib import Path

import pytest

from drho_world.bench.report import (
    END,
    KINDS,
    ReportError,
    kind_of,
    main,
    markdown,
    markers,
    replace_table,
)

ROOT = Path(__file__).resolve().parents[2]


def _roundtrip(doc: dict) -> dict:
    return json.loads(json.dumps(doc))  # as the report reads it: Infinity and all


@pytest.fixture(scope="module")
def world_doc() -> dict:
    from drho_world.bench.world import bench_json, run_bench

    return _roundtrip(bench_json(run_bench(0.1, (2,), 0.005), 0.005))


@pytest.fixture(scope="module")
def planner_doc() -> dict:
    from drho_agent.bench.planner import bench_json, run_bench

    grid = [(0, 0, 2, "samples"), (2, 5, 2, "samples")]
    return _roundtrip(bench_json(run_bench(cycles=2, grid=grid, other=False), cycles=2, seed=0))


@pytest.fixture(scope="module")
def perception_doc() -> dict:
    from drho_agent.bench.perception import bench_json, run_bench

    rows = run_bench(["field"], ["lsq"], [0.01], max_scans=4)
    return _roundtrip(bench_json(rows, robot="disc", seed=0, max_scans=4))


@pytest.fixture(scope="module")
def crowd_results() -> list:
    from drho_agent.bench.crowd import run_crowd
    from protocol.scenario import jitter_starts, load_scenario

    sc = load_scenario("empty-swap-2")
    return [run_crowd(sc, duration_s=0.4), run_crowd(jitter_starts(sc, 0.02, 1), duration_s=0.4)]


@pytest.fixture(scope="module")
def crowd_doc(crowd_results) -> dict:
    from drho_agent.bench.crowd import bench_json

    return _roundtrip(bench_json(crowd_results[0]))


@pytest.fixture(scope="module")
def fleet_doc() -> dict:
    from drho_world.bench.fleet import bench_json, make_row, plan_runs
    from tests.unit.test_bench import canned

    return _roundtrip(bench_json([make_row(plan_runs(["circle-4"])[0], 0, canned(makespan=9.0))]))


def _head_ok(doc: dict, table: str) -> None:
    assert "cores" in doc["machine"]
    assert table.startswith(f"Machine: {doc['machine']}. Commit: {doc['commit'] or 'not recorded'}")


def test_every_bench_json_says_which_bench_and_where_it_ran(
    world_doc, planner_doc, perception_doc, crowd_doc, fleet_doc
):
    docs = {
        "world": world_doc,
        "planner": planner_doc,
        "perception": perception_doc,
        "crowd": crowd_doc,
        "fleet": fleet_doc,
    }
    for kind, doc in docs.items():
        assert kind_of(doc) == kind
        assert {"machine", "commit"} <= set(doc)
        _head_ok(doc, markdown(doc))
    # Older JSONs without "bench" are told by their keys.
    for kind, doc in docs.items():
        assert kind_of({k: v for k, v in doc.items() if k != "bench"}) == kind


def test_the_commit_is_the_checkout_s_own():
    from protocol.provenance import commit

    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    head = subprocess.run(
        ["git", "rev-parse", "--short=12", "HEAD"], cwd=ROOT, capture_output=True, text=True
    )
    if head.returncode != 0:
        pytest.skip("git unavailable")
    assert (commit() or "").split("+")[0] == head.stdout.strip()


def test_world_table(world_doc):
    table = markdown(world_doc)
    assert "Physics 200 Hz" in table
    assert "| robots | lidar | sim s | step s per sim s | total s per sim s | max RTF |" in table
    assert "| 2 | off | 0.1 |" in table and "| 2 | on | 0.1 |" in table
    assert table.count("\n| 2 |") == 2


def test_planner_table_one_line_per_family_when_few(planner_doc):
    table = markdown(planner_doc)
    assert "2 problem families, 2 cycles each (seed 0)" in table and "slowest" not in table
    assert "| 2 | samples | 0 | 0 |" in table and "| 2 | samples | 2 | 5 |" in table
    assert "feedback p50 / p95" in table and "solve p50 / p95" in table
    assert "| - |" in table  # no daqp comparison: its column says so


def test_planner_table_summarises_the_full_grid_to_twenty_lines(planner_doc):
    template = planner_doc["rows"][0]
    rows = []
    for order in (2, 4):
        for safety in ("samples", "hull"):
            for nb in (0, 4, 8, 16):
                for ob in (0, 10, 30):
                    r = copy.deepcopy(template)
                    r.update(order=order, safety=safety, neighbours=nb, obstacles=ob)
                    r["feedback_ms"] = {"p50": 1.0 + ob, "p95": 2.0 + nb, "max": 50.0}
                    r["fallbacks"] = {"none": 20, "samples": 1} if ob == 30 else {"none": 21}
                    rows.append(r)
    doc = dict(planner_doc, rows=rows)
    table = markdown(doc)
    lines = [ln for ln in table.splitlines() if ln.startswith("| ") and "safety" not in ln]
    assert len(lines) == 16 and len(rows) == 48
    assert "slowest of the families it lists" in table
    # Worst of the obstacle counts: p50 from obstacles 30, p95 from the neighbours.
    assert lines[-1].startswith("| 4 | hull | 16 | 0, 10, 30 |")
    assert "| 31.00 / 18.00 |" in lines[-1] and lines[-1].endswith("| samples 1 |")


def test_perception_table(perception_doc):
    table = markdown(perception_doc)
    assert "robot disc" in table and "at most 4 scans a drive" in table
    assert "| field | lsq | 0.010 | on |" in table and "| field | lsq | 0.010 | off |" in table
    assert f"Targets of {perception_doc['default_method']} at σ = 1 cm" in table


def test_crowd_tables_one_run_and_jittered(crowd_doc, crowd_results):
    from drho_agent.bench.crowd import jittered_json

    table = markdown(crowd_doc)
    assert "default planner parameters" in table
    assert "| scenario | reached | makespan s | mean arrival s | min separation m |" in table
    # Not finished in 0.4 s, and no obstacles: the gaps with nothing to say are dashes.
    assert "| empty-swap-2 | 0/2 | - | - |" in table and "| 0.4 |" in table
    doc = _roundtrip(jittered_json("empty-swap-2", 0.02, crowd_results, planner_config="t.toml"))
    assert kind_of(doc) == "crowd"
    table = markdown(doc)
    assert "jittered by up to 0.02 m per axis, 2 layouts" in table and "overrides t.toml" in table
    assert table.count("| empty-swap-2") == 2
    assert "Every robot reached in 0 of 2 runs" in table and "(2 unfinished)" in table


DOCS = """# Benches
<!-- bench-table:world generated -->

old world

<!-- end bench-table:world -->
text between
<!-- bench-table: fleet, generated -->
old fleet
<!-- end bench-table -->
<!-- bench-table:planner -->
<!-- end bench-table:planner -->
<!-- bench-table:perception -->
<!-- end bench-table:perception -->
<!-- bench-table:crowd -->
old crowd
<!-- end bench-table:crowd -->
<!-- bench-table:cost -->
old cost
<!-- end bench-table:cost -->
<!-- bench-table:stress -->
old stress
<!-- end bench-table:stress -->
tail
"""


@pytest.mark.parametrize("kind", KINDS)
def test_docs_replace_only_the_block_of_the_kind(kind):
    out = replace_table(DOCS, f"NEW {kind} TABLE", kind=kind)
    assert f"NEW {kind} TABLE" in out and f"old {kind}" not in out
    for other in ("world", "fleet", "crowd"):
        if other != kind:
            assert f"old {other}" in out
    assert "text between" in out and out.endswith("tail\n")
    again = replace_table(out, f"NEWER {kind} TABLE", kind=kind)
    assert "NEWER" in again and f"NEW {kind} TABLE" not in again
    assert again.count(markers(kind)[1]) == 1


def test_docs_without_the_block_of_the_kind_are_refused():
    with pytest.raises(ReportError, match="no crowd bench block"):
        replace_table("# B\n<!-- bench-table: x -->\n" + END + "\n", "t", "b.md", "crowd")
    # The fleet marker is not any other bench's, nor theirs the fleet's.
    with pytest.raises(ReportError, match="no fleet bench block"):
        replace_table("<!-- bench-table:world -->\n<!-- end bench-table:world -->\n", "t")


def test_the_real_docs_have_one_block_per_bench():
    text = (ROOT / "docs" / "benchmarks.md").read_text()
    lines = text.splitlines()
    for kind in KINDS:
        is_start, end_line = markers(kind)
        assert sum(map(is_start, lines)) == 1, kind
        assert lines.count(end_line) == 1, kind


def test_main_writes_each_json_into_its_block(tmp_path, world_doc, crowd_doc, capsys):
    docs = tmp_path / "b.md"
    docs.write_text(DOCS)
    w, c = tmp_path / "w.json", tmp_path / "c.json"
    w.write_text(json.dumps(world_doc))
    c.write_text(json.dumps(crowd_doc))
    assert main([str(w), str(c), "--docs", str(docs)]) == 0
    out = docs.read_text()
    assert "old world" not in out and "old crowd" not in out and "old fleet" in out
    assert "| 2 | on | 0.1 |" in out and "| empty-swap-2 | 0/2 |" in out
    assert main([str(c)]) == 0 and "| empty-swap-2 | 0/2 |" in capsys.readouterr().out


@pytest.mark.parametrize(
    "doc, said",
    [
        ([1, 2], "expected a JSON object, got list"),
        ({"bench": "nope"}, "unknown bench 'nope'"),
        ({"foo": 1}, "not a bench JSON"),
        ({"bench": "world", "physics_dt_s": 0.005, "rows": [{}]}, "missing 'robots'"),
        ({"bench": "planner", "rows": [{"order": 2}]}, "drho-agent bench-planner JSON"),
        ({"bench": "perception", "rows": []}, "missing 'default_method'"),
        ({"bench": "crowd", "scenario": "x"}, "drho-agent bench-crowd JSON"),
        ({"runs": []}, "missing 'summary'"),
    ],
)
def test_unknown_or_malformed_json_is_refused_with_exit_2(tmp_path, capsys, doc, said):
    with pytest.raises(ReportError, match=said):
        markdown(doc)
    docs = tmp_path / "b.md"
    docs.write_text(DOCS)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(doc))
    assert main([str(bad), "--docs", str(docs)]) == 2
    assert said in capsys.readouterr().err and docs.read_text() == DOCS  # nothing written


def test_main_refuses_a_missing_file_or_bad_json(tmp_path, capsys):
    assert main([str(tmp_path / "none.json")]) == 2
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main([str(bad)]) == 2
    assert "report:" in capsys.readouterr().err


def test_the_bench_commands_stamp_their_json(capsys):
    from drho_agent.cli import main as agent
    from drho_world.cli import main as world

    runs = [
        (world, ["bench-world", "--json", "--sim-seconds", "0.05", "--robots", "2"], "world"),
        (
            agent,
            ["bench-planner", "--json", "--cycles", "1", "--neighbours", "0", "--obstacles", "0"]
            + ["--order", "2", "--safety", "samples", "--no-other"],
            "planner",
        ),
        (
            agent,
            ["bench-perception", "--json", "--scenario", "field", "--method", "lsq"]
            + ["--noise", "0", "--max-scans", "2"],
            "perception",
        ),
        (agent, ["bench-crowd", "empty-swap-2", "--duration", "0.2", "--json", "--quiet"], "crowd"),
    ]
    for cli, argv, kind in runs:
        assert cli(argv) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["bench"] == kind and "cores" in doc["machine"] and "commit" in doc
        assert markdown(doc)
