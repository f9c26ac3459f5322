"""The stress bench's pure parts: planning random-mixed runs, the per-seed rows and summary from a
fake report, the text and markdown tables, the CLI's argument errors, and reading a robot's last
mode and position from a recording."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drho_world import cli
from drho_world.bench.fleet import make_row
from drho_world.bench.report import markdown, replace_table
from drho_world.bench.stress import (
    format_table,
    last_states,
    plan_stress_runs,
    stress_json,
    stress_row,
    stress_summary,
)
from drho_world.bench.suites import robot_lower_bound_s, stress_names
from drho_world.commands import bench as bench_cmd
from drho_world.recording.metrics import RunMetrics
from protocol.scenario import load_scenario

# The smallest scene the family makes: 8 robots forced (seed 1's layout, obstacles and all).
NAME = "random-mixed-1-n8"


def _report(scenario, reached: set[str], rr=0, ro=0, clearance=0.12, last=None) -> dict:
    """An inspect report of ``scenario`` (as the launcher returns it, plus StressRunner's
    ``last_state``) in which the robots of ``reached`` arrived, each at twice its own bound."""
    rep = RunMetrics().result()
    per_robot = {}
    for r in scenario.robots:
        ok = r.name in reached
        per_robot[r.name] = {
            "reached": ok,
            "time_to_goal_s": 2.0 * robot_lower_bound_s(r) if ok else None,
        }
    everyone = len(reached) == len(scenario.robots)
    rep.update(
        duration_s=30.0,
        robots=len(scenario.robots),
        reached=len(reached),
        success=everyone and rr == 0 and ro == 0,
        collisions={"robot_robot": rr, "robot_obstacle": ro},
        min_clearance_m=clearance,
        makespan_s=max(p["time_to_goal_s"] for p in per_robot.values()) if everyone else None,
        per_robot=per_robot,
        stalled=[],
        rtf=0.8,
        wall_s=40.0,
    )
    rep["last_state"] = last or {}
    return rep


@pytest.fixture(scope="module")
def plan():
    specs, facts = plan_stress_runs(2, first_seed=1, robots=8, duration_s=20.0)
    return specs, facts, load_scenario(NAME)


def test_plan_names_one_run_per_seed_caps_the_duration_and_keeps_each_scenes_facts(plan):
    specs, facts, sc = plan
    assert stress_names(3, 4) == ["random-mixed-4", "random-mixed-5", "random-mixed-6"]
    assert [s.name for s in specs] == ["random-mixed-1-n8", "random-mixed-2-n8"]
    assert [s.seed for s in specs] == [1, 2] and all(s.robots == 8 for s in specs)
    assert all(s.duration_s == 20.0 for s in specs)  # every scene's own is longer
    f = facts[NAME]
    assert f["obstacles"] == len(sc.obstacles) and sum(f["models"].values()) == 8
    assert len(f["models"]) == 5
    r0 = sc.robots[0]
    assert f["robots"][r0.name]["lower_bound_s"] == pytest.approx(robot_lower_bound_s(r0), 1e-4)
    uncapped, _ = plan_stress_runs(1, first_seed=1, robots=8)
    assert uncapped[0].duration_s == sc.duration_s


def test_a_seed_where_everyone_arrives(plan):
    specs, facts, sc = plan
    everyone = {r.name for r in sc.robots}
    row = stress_row(make_row(specs[0], 0, _report(sc, everyone)), facts[NAME])
    assert row["seed"] == 1 and row["robots"] == 8 and row["reached"] == 8 and row["success"]
    assert row["contacts"] == 0 and row["min_clearance_m"] == 0.12
    assert row["not_arrived"] == []
    assert row["robot_ratio_max"] == pytest.approx(2.0) and row["robot_ratio_mean"] == (
        pytest.approx(2.0)
    )
    slowest = max(robot_lower_bound_s(r) for r in sc.robots)
    assert row["makespan_ratio"] == pytest.approx(2.0 * slowest / specs[0].lower_bound_s, 1e-3)


def test_a_robot_that_did_not_arrive_is_named_with_its_last_mode_and_position(plan):
    specs, facts, sc = plan
    stuck, stuck2 = sc.robots[2], sc.robots[5]
    reached = {r.name for r in sc.robots} - {stuck.name, stuck2.name}
    g = stuck.final_goal
    last = {
        stuck.name: {"mode": "yielding", "fallback": "yield", "position_m": [g[0] + 3, g[1] + 4]},
        stuck2.name: {"fallback": "brake", "mode": "brake"},  # no truth for it
    }
    report = _report(sc, reached, rr=1, ro=2, clearance=-0.01, last=last)
    # inspect's own per-robot figures fill what the recording did not give.
    report["per_robot"][stuck2.name]["last_position_m"] = [1.0, 2.0]
    row = stress_row(make_row(specs[0], 1, report), facts[NAME])
    assert not row["success"] and row["reached"] == 6 and row["contacts"] == 3
    assert [s["name"] for s in row["not_arrived"]] == [stuck.name, stuck2.name]
    a, b = row["not_arrived"]
    assert a["model"] == stuck.model.name and a["mode"] == "yielding" and a["fallback"] == "yield"
    assert a["distance_to_goal_m"] == pytest.approx(5.0)
    assert b["mode"] == "brake" and b["position_m"] == [1.0, 2.0]
    assert row["makespan_s"] is None and row["makespan_ratio"] is None

    ok = stress_row(make_row(specs[1], 0, _report(sc, {r.name for r in sc.robots})), facts[NAME])
    s = stress_summary([row, ok])
    assert s["seeds"] == 2 and s["success"] == 1 and s["robots"] == 16 and s["arrived"] == 14
    assert s["arrived_pct"] == pytest.approx(87.5) and s["contacts"] == 3
    assert s["min_clearance_m"] == -0.01 and s["not_arrived"] == 2 and s["crashed"] == 0

    text = format_table({"rows": [row, ok], "summary": s})
    assert (
        "not arrived:" in text and f"{stuck.name} ({stuck.model.name}) last mode yielding" in text
    )
    assert "5.00 m from its goal" in text and "14/16 robots arrived (87.5%)" in text


def test_crashed_runs_and_missing_data_still_make_rows(plan):
    specs, facts, sc = plan
    row = stress_row(make_row(specs[0], 3, None, error="RuntimeError: boom"), facts[NAME])
    assert not row["ran_as_intended"] and not row["success"] and row["reached"] == 0
    assert row["not_arrived"] == []  # a crash says nothing of the planner: no robot listed
    ok = stress_row(make_row(specs[1], 0, _report(sc, {r.name for r in sc.robots})), facts[NAME])
    s = stress_summary([row, ok])
    # The planner's figures are over the seeds that ran; the crash is counted apart.
    assert s["crashed"] == 1 and s["crashed_seeds"] == [1] and s["success"] == 1
    assert s["robots"] == 8 and s["arrived"] == 8 and s["arrived_pct"] == 100.0
    text = format_table({"rows": [row, ok], "summary": s})
    assert "crashed:" in text and "did not run as intended (RuntimeError: boom)" in text
    assert "1 crashed (seeds 1)" in text and "8/8 robots arrived in the 1 that ran" in text


def test_json_names_the_bench_machine_and_commit_and_renders_as_markdown(plan, tmp_path):
    specs, facts, sc = plan
    rows = [make_row(specs[0], 0, _report(sc, {r.name for r in sc.robots}))]
    doc = json.loads(json.dumps(stress_json(rows, facts, 1, 1, robots=8, duration_s=20.0)))
    assert doc["bench"] == "stress" and "cores" in doc["machine"] and "commit" in doc
    assert doc["summary"]["arrived"] == 8 and doc["runs"][0]["name"] == NAME
    table = markdown(doc)
    assert "random-mixed-<seed> for seeds 1-1, 8 robots each" in table
    assert "| 1 | 8 | " in table and "Not arrived: none." in table
    text = "# B\n<!-- bench-table:stress x -->\nold\n<!-- end bench-table:stress -->\ntail\n"
    out = replace_table(text, table, kind="stress")
    assert "old" not in out and "| 1 | 8 | " in out and out.endswith("tail\n")


def test_the_real_docs_have_one_stress_block():
    from pathlib import Path

    from drho_world.bench.report import markers

    lines = (Path(__file__).resolve().parents[2] / "docs" / "benchmarks.md").read_text()
    lines = lines.splitlines()
    is_start, end_line = markers("stress")
    assert sum(map(is_start, lines)) == 1 and lines.count(end_line) == 1


class _Never:
    calls: list = []

    def __call__(self, spec):
        raise AssertionError("must not run")


def _args(argv):
    return cli.build_parser().parse_args(["bench", *argv])


def test_cli_bad_flags_exit_2_with_one_line(capsys):
    for argv in (
        ["bench", "stress", "--robots", "7"],
        ["bench", "stress", "--first-seed", "-1"],
        ["bench", "stress", "--first-seed", "x"],
        ["bench", "stress", "--duration", "0"],
        ["bench", "stress", "--duration", "nan"],
        ["bench", "stress", "--seeds", "0"],
    ):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
    capsys.readouterr()
    assert bench_cmd.run(_args(["stress", "circle-4"]), runner=_Never()) == 2
    assert bench_cmd.run(_args(["circle-4", "--first-seed", "3"]), runner=_Never()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "runs alone" in err[0] and "only with the stress suite" in err[1]
    assert bench_cmd.run(_args(["stress", "--list", "--seeds", "2"]), runner=_Never()) == 0
    listed = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in listed] == ["random-mixed-0", "random-mixed-1"]


def test_cli_with_a_fake_runner_prints_the_table_and_writes_json(tmp_path, capsys):
    sc = load_scenario(NAME)
    stuck = sc.robots[0].name
    reached = {r.name for r in sc.robots} - {stuck}
    last = {stuck: {"mode": "holding", "fallback": "hold", "position_m": [0.5, -0.25]}}

    def runner(spec):
        return 1, _report(sc, reached, last=last)

    out = tmp_path / "stress.json"
    argv = ["stress", "--first-seed", "1", "--robots", "8", "--quiet", "--json", str(out)]
    status = bench_cmd.run(_args([*argv, "--out-dir", str(tmp_path / "runs")]), runner=runner)
    assert status == 0
    text = capsys.readouterr().out
    assert f"seed 1: {stuck}" in text and "last mode holding at (0.50, -0.25)" in text
    doc = json.loads(out.read_text())
    assert doc["rows"][0]["not_arrived"][0]["name"] == stuck and doc["first_seed"] == 1


def test_last_states_reads_the_last_diag_and_truth_of_each_robot(tmp_path, monkeypatch):
    from protocol.messages import Diag, Truth

    class Msg:
        def __init__(self, key, value):
            self.key, self.value = key, value

        def decode(self):
            return self.value

    def diag(t, fallback):
        return Diag(t, 1.0, 1.0, 0.5, 2.0, 1, 3, fallback, 0, 0, 0)

    def truth(t, xy):
        p = np.array(xy, float)
        z = np.zeros(len(p))
        return Truth(t, ("a", "b"), p, p * 0, z, p, z.astype(np.uint8))

    msgs = [
        Msg("world/truth", truth(1.0, [[0, 0], [1, 1]])),
        Msg("robot/a/diag", diag(1.0, "none")),
        Msg("robot/a/diag", diag(2.0, "brake")),
        Msg("robot/b/odom", None),
        Msg("world/truth", truth(2.0, [[0.25, 0.5], [3, 4]])),
    ]

    class FakeRunFile:
        def __init__(self, path):
            pass

        def messages(self, keys):
            return [m for m in msgs if keys(m.key)]

    import drho_world.recording.mcap_io as mcap_io

    monkeypatch.setattr(mcap_io, "RunFile", FakeRunFile)
    out = last_states(tmp_path / "x.mcap")
    assert out["a"]["position_m"] == [0.25, 0.5] and out["b"]["position_m"] == [3.0, 4.0]
    # Diag's ``mode`` where the message has one, else its fallback.
    want = getattr(diag(0, "brake"), "mode", None) or "brake"
    assert out["a"]["fallback"] == "brake" and out["a"]["mode"] == want
    assert "mode" not in out["b"]
