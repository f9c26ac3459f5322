"""The headless crowd: real planners and trackers of a whole scenario in one process."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drho_agent.bench_crowd import CrowdError, run_crowd
from drho_agent.cli import main
from drho_agent.config import planner_config_for
from drho_world.scenario import load_scenario, parse_scenario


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
    assert run_crowd(load_scenario("empty-swap-2"), duration_s=0.2).min_obstacle_clearance_m \
        == math.inf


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
    from drho_agent.bench_crowd import _KnownMap, _targets
    from drho_agent.guide import GuideConfig, StallTrigger
    from drho_agent.planner import PlannerConfig, WaypointQueue
    from protocol import Waypoint
    from tests.unit.test_guide import _track

    cfg, goal = PlannerConfig(), np.array([5.0, 0.0])
    standing = _track([2.0, 0.0], [0.0, 0.0], 0.0, 1.5)
    passing = _track([2.0, -0.75], [0.0, 0.5], 0.0, 1.5)  # at the same place now, but moving

    def targets(track, still_s):
        stall = StallTrigger(0.1 * cfg.v_max_mps, after_s=1.0)
        queue = WaypointQueue([Waypoint(p=goal)], tol_m=0.1)
        out = None
        for t in np.arange(0.0, still_s + 1e-9, 0.04):
            out = _targets(queue, stall, _KnownMap(()), float(t), np.zeros(2), np.zeros(2), cfg,
                           GuideConfig(), [track])
        return out

    via = targets(standing, 1.2)[0].p
    assert np.hypot(*(via - goal)) > 0.5  # a guide point, not the goal
    assert np.hypot(*(via - standing.newest_state()[1])) >= 0.3 + cfg.radius_m
    assert np.array_equal(targets(standing, 0.5)[0].p, goal)  # not stalled yet
    assert np.array_equal(targets(passing, 1.2)[0].p, goal)  # a moving neighbour: the rows'
