"""random-tour-N, the cost bench's family: fixed density, long seeded tours."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.reachability import sealed_goals
from protocol.scenario import (
    START_CLEARANCE_M,
    TOUR_AREA_PER_ROBOT_M2,
    TOUR_LEG_M,
    TOUR_LEGS,
    TOUR_MIN_SIDE_M,
    ScenarioError,
    is_random_scenario,
    list_scenarios,
    load_scenario,
    seeded_name,
    tour_side_m,
)

SIZES = (2, 4, 8, 16, 32)


def _gaps(points: np.ndarray, radius_m: float) -> np.ndarray:
    i, j = np.triu_indices(len(points), 1)
    return np.hypot(*(points[i] - points[j]).T) - 2 * radius_m


@pytest.mark.parametrize("n", SIZES)
@pytest.mark.parametrize("seed", range(3))
def test_tours_fill_a_square_of_fixed_density_with_clear_rounds_and_legs(n, seed):
    sc = load_scenario(f"random-tour-{n}", seed=seed)
    assert len(sc.robots) == n and sc.seed == seed and not sc.obstacles
    side = tour_side_m(n)
    assert side == pytest.approx(max(TOUR_MIN_SIDE_M, math.sqrt(TOUR_AREA_PER_ROBOT_M2 * n)))
    r = sc.robots[0].model.radius_m
    assert {x.model.name for x in sc.robots} == {"disc"}
    rounds = [np.array([x.start_xy for x in sc.robots])]
    rounds += [np.array([x.waypoints[k].p for x in sc.robots]) for k in range(TOUR_LEGS)]
    for pts in rounds:
        assert np.all(np.abs(pts) <= 0.5 * side - r + 1e-9)  # the whole disc inside
        assert _gaps(pts, r).min() >= START_CLEARANCE_M - 1e-9
    for a, b in zip(rounds, rounds[1:], strict=False):
        legs = np.hypot(*(b - a).T)
        assert np.all(legs >= TOUR_LEG_M[0] - 1e-9) and np.all(legs <= TOUR_LEG_M[1] + 1e-9)
    # Every robot is under way for longer than the bench's 20 sim s, and the run may finish.
    for i, x in enumerate(sc.robots):
        route = sum(
            float(np.hypot(*(b[i] - a[i]))) for a, b in zip(rounds, rounds[1:], strict=False)
        )
        assert route / x.model.v_max_mps >= TOUR_LEGS * TOUR_LEG_M[0] / x.model.v_max_mps > 20.0
    assert sc.duration_s > TOUR_LEGS * TOUR_LEG_M[1] / sc.robots[0].model.v_max_mps


def test_the_density_is_fixed_from_four_robots_up():
    for n in (4, 8, 16, 32, 64):
        assert n / tour_side_m(n) ** 2 == pytest.approx(1 / TOUR_AREA_PER_ROBOT_M2)
    assert tour_side_m(2) == TOUR_MIN_SIDE_M


def test_tours_are_seeded_named_and_listed():
    name = "random-tour-8"
    assert is_random_scenario(name) and not is_random_scenario(f"{name}-s3")
    a, b = load_scenario(name, seed=3), load_scenario(seeded_name(name, 3))
    for x, y in zip(a.robots, b.robots, strict=True):
        np.testing.assert_array_equal(x.start_xy, y.start_xy)
        np.testing.assert_array_equal(x.final_goal, y.final_goal)
    assert b.name == "random-tour-8-s3" and b.seed == 3
    c = load_scenario(name, seed=4)
    assert not np.allclose([x.start_xy for x in a.robots], [x.start_xy for x in c.robots])
    np.testing.assert_array_equal(
        [x.start_xy for x in load_scenario(name).robots],
        [x.start_xy for x in load_scenario(name, seed=0).robots],
    )
    assert "random-tour-N" in [n for n, _ in list_scenarios()]
    with pytest.raises(ScenarioError, match="N: expected at least 2 robots"):
        load_scenario("random-tour-1")


@pytest.mark.parametrize("n", (4, 8, 16, 32))
def test_the_bench_sizes_pass_the_goal_check(n):
    assert sealed_goals(load_scenario(f"random-tour-{n}", seed=0)) == []
