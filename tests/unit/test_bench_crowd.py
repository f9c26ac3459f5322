"""The headless crowd: real planners and trackers of a whole scenario in one process."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drho_agent.bench_crowd import CrowdError, run_crowd
from drho_agent.cli import main
from drho_world.scenario import load_scenario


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


def test_scenarios_with_obstacles_are_refused():
    with pytest.raises(CrowdError, match="obstacles"):
        run_crowd(load_scenario("cross-8"))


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
    assert main(["bench-crowd", "cross-8"]) == 2
    assert "obstacles" in capsys.readouterr().err
    assert main(["bench-crowd", "empty-swap-2", "--duration", "0"]) == 2
