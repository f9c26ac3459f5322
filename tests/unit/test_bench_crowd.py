"""The headless crowd: real planners and trackers of a whole scenario in one process."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drho_agent.bench.crowd import CrowdError, CrowdResult, run_crowd, summarize
from drho_agent.cli import main
from drho_agent.planning.config import planner_config_for
from protocol.scenario import load_scenario, parse_scenario


def test_two_robots_swap_without_touching_and_no_faster_than_physics():
    sc = load_scenario("empty-swap-2")
    res = run_crowd(sc)
    assert res.reached == 2 and res.makespan_s is not None
    assert res.min_separation_m > 0.0
    dist = max(float(np.hypot(*(r.final_goal - r.start_xy))) for r in sc.robots)
    v_max = max(r.model.v_max_mps for r in sc.robots)
    assert res.makespan_s >= dist / v_max  # the straight-line lower bound
    assert set(res.arrivals_s) == {r.name for r in sc.robots}
    assert sum(res.fallbacks.values()) == 2 * round(res.sim_s / 0.04)


def test_stops_at_the_duration_with_robots_short_of_their_goals():
    res = run_crowd(load_scenario("empty-swap-2"), duration_s=1.0)
    assert res.reached == 0 and res.makespan_s is None and res.mean_arrival_s is None
    assert res.sim_s == pytest.approx(1.0)


AROUND_A_BOX = """
name = "around-a-box"
duration_s = 20.0
[[obstacles]]
kind = "box"
center = [0.0, 0.0]
size = [1.0, 1.0]
[[robots]]
name = "a"
model = "disc"
start = [-2.5, 0.1]
goal = [2.5, 0.1]
"""


def test_obstacles_are_known_and_kept_clear_of():
    # The straight line runs through the box: only the map's regions keep the robot out of it.
    res = run_crowd(parse_scenario(AROUND_A_BOX))
    assert res.reached == 1
    assert 0.0 < res.min_obstacle_clearance_m < 0.5  # it went round close by, not through
    assert res.makespan_s > 5.0 / 1.0  # longer than the straight line at v_max


def test_obstacle_free_scenes_report_no_obstacle_gap():
    assert (
        run_crowd(load_scenario("empty-swap-2"), duration_s=0.2).min_obstacle_clearance_m
        == math.inf
    )


def test_a_config_per_robot_is_required():
    sc = load_scenario("empty-swap-2")
    with pytest.raises(CrowdError, match="configs"):
        run_crowd(sc, configs=[planner_config_for(sc.robots[0])])


def test_cli_prints_json_and_rejects_bad_input(tmp_path, capsys):
    assert main(["bench-crowd", "empty-swap-2", "--duration", "2", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["robots"] == 2 and out["sim_s"] == pytest.approx(2.0)
    assert math.isfinite(out["min_separation_m"])
    bad = tmp_path / "bad.toml"
    bad.write_text("neighbour_tilt_radians = 0.3\n")
    assert main(["bench-crowd", "empty-swap-2", "--planner-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "bad.toml" in err and "neighbour_tilt_radians" in err
    assert main(["bench-crowd", "no-such-scenario"]) == 2
    assert "no-such-scenario" in capsys.readouterr().err
    assert main(["bench-crowd", "empty-swap-2", "--duration", "0"]) == 2


def test_a_stalled_robot_is_guided_round_a_neighbour_standing_on_its_line():
    from drho_agent.planning.config import PlannerConfig
    from drho_agent.planning.step import PlanStep
    from protocol import Waypoint
    from tests.unit.test_guide import _track

    cfg, goal = PlannerConfig(), np.array([5.0, 0.0])
    standing = _track([2.0, 0.0], [0.0, 0.0], 0.0, 1.5)
    passing = _track([2.0, -0.75], [0.0, 0.5], 0.0, 1.5)  # at the same place now, but moving

    def targets(track, still_s):
        # The bench's order each cycle: the guide (as the preparation thread), then the step.
        step = PlanStep(cfg, [Waypoint(p=goal)], 0.1)
        out = None
        for t in np.arange(0.0, still_s + 1e-9, 0.04):
            step.guide(float(t), np.zeros(2), lambda p, r: [], [track])
            step.advance(float(t), np.zeros(2), np.zeros(2))
            out = step.targets(float(t))
        return out

    via = targets(standing, 1.24)[0].p
    assert np.hypot(*(via - goal)) > 0.5  # a guide point, not the goal
    assert np.hypot(*(via - standing.newest_state()[1])) >= 0.3 + cfg.radius_m
    assert np.array_equal(targets(standing, 0.5)[0].p, goal)  # not stalled yet
    assert np.array_equal(targets(passing, 1.24)[0].p, goal)  # a moving neighbour: the rows'


def _result(makespan, arrival, sep, reached=2):
    return CrowdResult(
        scenario="s",
        robots=2,
        reached=reached,
        makespan_s=makespan,
        mean_arrival_s=arrival,
        min_separation_m=sep,
        min_obstacle_clearance_m=math.inf,
        sim_s=10.0,
        cpu_s=1.0,
    )


def test_the_summary_over_runs_counts_unfinished_runs_and_keeps_the_smallest_separation():
    s = summarize(
        [
            _result(10.0, 8.0, 0.2),
            _result(14.0, 9.0, 0.05),
            _result(None, 11.0, -0.01, reached=1),
            _result(12.0, 10.0, 0.3),
        ]
    )
    assert (s["runs"], s["all_reached"], s["makespan_unfinished"]) == (4, 3, 1)
    assert (s["makespan_mean_s"], s["makespan_median_s"]) == pytest.approx((12.0, 12.0))
    assert (s["makespan_min_s"], s["makespan_max_s"]) == (10.0, 14.0)
    assert s["mean_arrival_s"] == pytest.approx(9.5) and s["min_separation_m"] == -0.01
    empty = summarize([_result(None, None, 0.1, reached=0)])
    assert empty["makespan_mean_s"] is None and empty["mean_arrival_s"] is None


def _runs(out: str) -> list:
    return [{k: v for k, v in r.items() if k != "cpu_s"} for r in json.loads(out)["runs"]]


def test_jittered_layouts_each_run_once_and_alike_in_parallel(capsys):
    args = [
        "bench-crowd",
        "empty-swap-2",
        "--jitter",
        "0.05",
        "--repeats",
        "2",
        "--duration",
        "3",
        "--json",
        "--quiet",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    doc = json.loads(out)
    assert [r["scenario"] for r in doc["runs"]] == ["empty-swap-2-j0", "empty-swap-2-j1"]
    assert doc["summary"]["runs"] == 2 and doc["jitter_m"] == 0.05 and not doc["stopped"]
    assert doc["runs"][0]["min_separation_m"] != doc["runs"][1]["min_separation_m"]
    assert main(args + ["--jobs", "2"]) == 0  # worker processes: the same (deterministic) runs
    assert _runs(capsys.readouterr().out) == _runs(out)
    assert main(args[:-2] + ["--quiet"]) == 0
    text = capsys.readouterr().out
    assert "empty-swap-2-j1" in text and "every robot reached in" in text


@pytest.mark.parametrize(
    "flags, said",
    [
        (["--repeats", "3"], "needs --jitter"),
        (["--jitter", "-1"], "--jitter"),
        (["--jitter", "0.01", "--repeats", "0"], "--repeats"),
        (["--jitter", "0.01", "--jobs", "0"], "--jobs"),
    ],
)
def test_bad_jitter_flags_are_refused(capsys, flags, said):
    assert main(["bench-crowd", "empty-swap-2", *flags]) == 2
    assert said in capsys.readouterr().err


def test_a_jittered_layout_with_overlapping_starts_is_refused_before_any_run(tmp_path, capsys):
    close = tmp_path / "close.toml"
    close.write_text(
        "[[robots]]\nname = 'a'\nmodel = 'disc'\nstart = [0.0, 0.0]\n"
        "goal = [3.0, 0.0]\n[[robots]]\nname = 'b'\nmodel = 'disc'\n"
        "start = [0.41, 0.0]\ngoal = [-3.0, 0.0]\n"
    )
    assert main(["bench-crowd", str(close), "--jitter", "0.05", "--repeats", "20"]) == 2
    captured = capsys.readouterr()
    assert "robots[1].start" in captured.err and captured.out == ""  # nothing ran
