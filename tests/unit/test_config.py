"""Planner configuration from a robot and an override file (drho_agent.planning.config)."""

from __future__ import annotations

import pytest

from drho_agent.planning.config import ConfigError, planner_config_for
from protocol.scenario import load_scenario


def robot(name="disc1"):
    return load_scenario("default").robot(name)


def test_model_figures_and_robot_goal_tolerance(tmp_path):
    r = robot("disc1")
    cfg = planner_config_for(r)
    assert cfg.order == r.model.order
    assert cfg.radius_m == pytest.approx(r.model.radius_m)
    assert cfg.v_max_mps == pytest.approx(r.model.v_max_mps)
    assert cfg.goal_tol_m == pytest.approx(r.goal_tol_m)
    assert cfg.safety.mode == "samples"


def test_aerial_models_plan_with_the_hull_mode():
    assert planner_config_for(robot("firefly1")).safety.mode == "hull"
    assert planner_config_for(robot("neo1")).order == 4


def test_overrides_apply_and_are_checked(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('horizon_s = 3\n[safety]\nmode = "samples"\n[neighbours]\nmargin_m = 0.2\n')
    cfg = planner_config_for(robot("firefly1"), str(f))
    assert cfg.safety.mode == "samples" and cfg.neighbours.margin_m == 0.2 and cfg.horizon_s == 3.0
    f.write_text("neighbour_margn_m = 0.2\n")
    with pytest.raises(ConfigError, match="neighbour_margn_m: unknown planner parameter"):
        planner_config_for(robot(), str(f))
    f.write_text("[neighbours]\nmargn_m = 0.2\n")
    with pytest.raises(ConfigError, match=r"p.toml: neighbours.margn_m: unknown parameter"):
        planner_config_for(robot(), str(f))
    f.write_text("neighbours = 0.2\n")
    with pytest.raises(ConfigError, match="neighbours: expected a table"):
        planner_config_for(robot(), str(f))
    f.write_text("[guide]\nenabled = 1\n")
    with pytest.raises(ConfigError, match="guide.enabled: expected bool"):
        planner_config_for(robot(), str(f))
    f.write_text('horizon_s = "long"\n')
    with pytest.raises(ConfigError, match="horizon_s: expected float"):
        planner_config_for(robot(), str(f))
    f.write_text("horizon_s = [\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        planner_config_for(robot(), str(f))
    with pytest.raises(ConfigError, match="no such file"):
        planner_config_for(robot(), str(tmp_path / "missing.toml"))
