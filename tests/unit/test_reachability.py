"""Goals that robots parked at theirs would seal off (drho_world.reachability)."""

from __future__ import annotations

import pytest

from drho_world.bench.suites import SUITES
from protocol.reachability import sealed_goals
from protocol.scenario import is_random_scenario, list_scenarios, load_scenario, parse_scenario
from tests.helpers import gate_toml

# gate_toml's defaults: a 3 m corridor (wall faces at y = +-1.5), two fireflies (r 0.3) parked
# across it at x = 4 and a neo (r 0.4) whose goal lies beyond them.


def test_a_gate_narrower_than_the_late_robot_seals_its_goal_and_names_both_blockers():
    # Fireflies at +-0.7 m leave 1.4 - 0.6 = 0.8 m between them: the neo's width, no margin.
    # Either one gone would open a lane between the other and the wall.
    sealed = sealed_goals(parse_scenario(gate_toml()))
    assert [(s.robot, s.blockers) for s in sealed] == [("late", ("left", "right"))]


def test_a_gate_wide_enough_for_the_robot_and_its_margins_is_open():
    # +-1.0 m: 1.4 m between them, 0.8 m of neo and 0.1 m of margin each side to spare.
    assert sealed_goals(parse_scenario(gate_toml(left_y_m=1.0, right_goal=(4.0, -1.0)))) == []


def test_one_robot_in_the_middle_of_a_narrower_corridor_is_named_alone():
    # Wall faces at +-1.0 m, "left" parked in the middle: 0.7 m each side, short of the neo's
    # 0.8 m. "right" parks well behind the neo's start and blocks nothing.
    text = gate_toml(wall_y_m=1.05, start_y_m=0.5, left_y_m=0.0, right_goal=(0.5, -0.5))
    sealed = sealed_goals(parse_scenario(text))
    assert [(s.robot, s.blockers) for s in sealed] == [("late", ("left",))]


def test_the_arena_edge_is_a_wall_so_no_way_leads_round_an_open_corridor_end():
    # Walls end at x = 8 and the goal (6.5) is beyond the gate; with the arena padded only by a
    # robot radius there is no room past the wall ends, so the gate still seals it.
    text = gate_toml(late_goal=(7.6, 0.0))
    assert [s.robot for s in sealed_goals(parse_scenario(text))] == ["late"]


@pytest.mark.parametrize(
    "name", sorted(set(SUITES["all"]) | {n for n, _ in list_scenarios() if not n.endswith("-N")})
)
def test_no_built_in_scenario_has_a_goal_that_parked_robots_seal_off(name):
    # intersection-aerial-13's first goals did: fireflies parked in pairs at +-0.7 m across
    # three arms left 0.8 m for the neos bound beyond them (and the bench's failures were those
    # neos). Random scenes: their first three seeds, as the bench runs them.
    for seed in range(3) if is_random_scenario(name) else (None,):
        assert sealed_goals(load_scenario(name, seed=seed)) == [], (name, seed)
