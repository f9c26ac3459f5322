"""Behaviour kept: the recorded inputs of two robots of a lockstep fleet (``tests/data``, made by
``python -m tests.replay_fixture``), replayed through today's perception, tracking and planning
code, give the plans those robots published when the fixture was made."""

from __future__ import annotations

import pytest

from drho_agent.commands.replay import SAME_M, read_inputs
from drho_agent.planning.config import planner_config_for
from drho_agent.replay import Replay, summary
from protocol.scenario import load_scenario
from tests.replay_fixture import ROBOTS, SCENARIO, fixture_path


@pytest.mark.parametrize("robot", ROBOTS)
def test_the_recorded_fleet_inputs_replay_to_the_recorded_plans(robot):
    inputs, world_map, _, rejected, truncated = read_inputs(str(fixture_path(robot)), robot)
    assert rejected == 0 and truncated is None and world_map.scenario == SCENARIO
    spec = load_scenario(SCENARIO).robot(robot)
    replay = Replay(spec, planner_config_for(spec), inputs)
    assert replay.config_matches, "the planner config changed: regenerate the fixture"
    out = summary(robot, replay.run(), len(inputs.diags))
    assert out["compared"] == out["cycles"] > 150
    assert replay.missing_scans == 0 and all(c["missing_states"] == 0 for c in out["per_cycle"])
    differing = [c for c in out["per_cycle"] if c["diff_m"] > SAME_M]
    assert not differing, f"{len(differing)} cycles plan otherwise, first {differing[0]}"
    # The fixture exercised what it is meant to pin: neighbours, the map, more than holding.
    assert max(len(d.states_crc) for d in inputs.diags) >= 3
    assert any(p.scan_stamp >= 0 for p in inputs.preps)
    assert sum(c["fallback"] == "none" for c in out["per_cycle"]) > 100
