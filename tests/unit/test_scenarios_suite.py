"""The paper's and the literature's scenarios, the seeded generators, suites and lower bounds."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_world.bench.suites import (
    LITERATURE,
    PAPER,
    SUITES,
    expand,
    lower_bound_s,
    makespan_ratio,
    robot_lower_bound_s,
)
from protocol.geometry import obstacle_distance
from protocol.scenario import (
    START_CLEARANCE_M,
    ScenarioError,
    cross_walls,
    is_random_scenario,
    list_scenarios,
    load_scenario,
    parse_scenario,
    seeded_name,
)
from tests.helpers import clearances_needed

NEW_FILES = ["intersection-10", "intersection-aerial-13", "unstructured-7", "unstructured-aerial-8"]
GENERATED = [
    "free-2",
    "free-6",
    "free-10",
    "free-dense-10",
    "free-mixed-10",
    "random-swap-10",
    "cross-8",
    "cross-12",
]
SEEDS = range(5)


def _layout(sc):
    return (np.array([r.start_xy for r in sc.robots]), np.array([r.final_goal for r in sc.robots]))


def _gaps(points: np.ndarray, radii: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(len(points), 1)
    return np.hypot(*(points[i] - points[j]).T) - radii[i] - radii[j]


@pytest.mark.parametrize("name", sorted(set(NEW_FILES + GENERATED + list(SUITES["all"]))))
@pytest.mark.parametrize("seed", SEEDS)
def test_every_scenario_loads_clear_for_every_seed(name, seed):
    sc = load_scenario(name, seed=seed)
    assert sc.robots and sc.duration_s > 0 and sc.description and sc.seed == seed
    starts, goals = _layout(sc)
    radii = np.array([r.model.radius_m for r in sc.robots])
    # Starts keep the built-in clearance (the 4 m circle of 32 is the literature's: only clear).
    need = 0.0 if name == "circle-32-r4" else START_CLEARANCE_M
    assert _gaps(starts, radii).min() >= need - 1e-9
    assert _gaps(goals, radii).min() > 0.0  # every robot can be at its goal at once
    for r in sc.robots:
        assert r.goal_tol_m > 0 and r.waypoints
        for p, need in clearances_needed(r):
            for obs in sc.obstacles:
                assert obstacle_distance(obs, p) - r.model.radius_m >= need - 1e-9, (r.name, p)
    # Long enough to finish, not so long that a stuck run wastes the bench's time.
    lb = lower_bound_s(sc)
    assert 2.0 * lb <= sc.duration_s <= 6.0 * lb + 20.0, (lb, sc.duration_s)


@pytest.mark.parametrize("name", ["free-6", "free-dense-10", "free-mixed-10", "random-swap-10"])
def test_random_scenarios_are_deterministic_per_seed_and_differ_across_seeds(name):
    assert is_random_scenario(name) and not is_random_scenario(f"{name}-s3")
    layouts = {}
    for seed in SEEDS:
        a, b = load_scenario(name, seed=seed), load_scenario(name, seed=seed)
        sa, ga = _layout(a)
        sb, gb = _layout(b)
        np.testing.assert_array_equal(sa, sb)
        np.testing.assert_array_equal(ga, gb)
        assert [r.start_yaw_rad for r in a.robots] == [r.start_yaw_rad for r in b.robots]
        # The name suffix is the same layout: what every process of a run is handed.
        c = load_scenario(seeded_name(name, seed))
        np.testing.assert_array_equal(_layout(c)[0], sa)
        assert c.seed == seed and c.name == f"{name}-s{seed}"
        layouts[seed] = (sa, ga)
    for s in SEEDS:
        for t in SEEDS:
            if s < t:
                assert not np.allclose(layouts[s][0], layouts[t][0])
                assert not np.allclose(layouts[s][1], layouts[t][1])
    # No seed is seed 0 (so processes that are not told a seed agree).
    np.testing.assert_array_equal(_layout(load_scenario(name))[0], layouts[0][0])


def test_seed_argument_and_names():
    assert load_scenario("free-4-s2", seed=7).seed == 7  # the suffix fixes the layout ...
    np.testing.assert_array_equal(
        _layout(load_scenario("free-4-s2", seed=7))[0], _layout(load_scenario("free-4", seed=2))[0]
    )
    assert load_scenario("empty-swap-2", seed=5).seed == 5  # ... the seed the noise
    assert load_scenario("empty-swap-2").seed == 0
    assert seeded_name("circle-8", 3) == "circle-8" and not is_random_scenario("cross-8")
    for bad in (-1, 1.5, "2", True):
        with pytest.raises(ScenarioError, match="seed: expected an integer >= 0"):
            load_scenario("free-4", seed=bad)
    with pytest.raises(ScenarioError, match="N: expected 2 to"):
        load_scenario("free-1")
    with pytest.raises(ScenarioError, match="N: expected a multiple of 4"):
        load_scenario("cross-6")
    with pytest.raises(ScenarioError, match="fit in"):
        load_scenario("random-swap-200")
    names = [n for n, _ in list_scenarios()]
    for n in ["cross-N", "free-N", "free-dense-N", "free-mixed-N", "random-swap-N"] + NEW_FILES:
        assert n in names


@pytest.mark.parametrize(
    "name,n,radius",
    [("circle-8", 8, 4.0), ("circle-16", 16, 4.0), ("circle-32-r4", 32, 4.0), ("circle-7", 7, 4.0)],
)
def test_circle_is_exactly_symmetric(name, n, radius):
    sc = load_scenario(name)
    starts, goals = _layout(sc)
    assert len(sc.robots) == n
    assert all(
        r.model.name == "disc" and r.model.radius_m == 0.2 and r.model.v_max_mps == 1.0
        for r in sc.robots
    )
    np.testing.assert_array_equal(goals, -starts)  # antipodes, bit for bit
    np.testing.assert_allclose(np.hypot(*starts.T), radius, rtol=0, atol=1e-12)
    # Equal spacing: every neighbour chord the same, angles stepping by 2 pi / n.
    chords = np.hypot(*(np.roll(starts, -1, axis=0) - starts).T)
    assert np.ptp(chords) < 1e-12
    steps = np.diff(np.unwrap(np.arctan2(starts[:, 1], starts[:, 0])))
    np.testing.assert_allclose(steps, 2 * math.pi / n, atol=1e-12)
    if n % 2 == 0:
        # The opposite robot starts exactly at this one's goal: no rounding asymmetry.
        np.testing.assert_array_equal(starts[n // 2 :], -starts[: n // 2])
    if n % 4 == 0:
        q = n // 4
        np.testing.assert_array_equal(starts[q : 2 * q], np.c_[-starts[:q, 1], starts[:q, 0]])
    for r in sc.robots:  # each faces the centre
        assert math.cos(r.start_yaw_rad) == pytest.approx(-r.start_xy[0] / radius, abs=1e-12)


def test_cross_8_two_per_arm_to_the_opposite_arm():
    sc = load_scenario("cross-8")
    starts, goals = _layout(sc)
    assert len(sc.robots) == 8 and all(r.model.name == "disc" for r in sc.robots)
    np.testing.assert_array_equal(goals, -starts)

    def arm(p):
        return ("E" if p[0] > 0 else "W") if abs(p[0]) > abs(p[1]) else ("N" if p[1] > 0 else "S")

    opposite = {"E": "W", "W": "E", "N": "S", "S": "N"}
    arms = [arm(p) for p in starts]
    assert sorted(arms) == sorted("EENNSSWW")
    assert [arm(g) for g in goals] == [opposite[a] for a in arms]
    for p in np.vstack([starts, goals]):  # inside the corridor of its arm
        assert min(abs(p[0]), abs(p[1])) + 0.2 <= 1.5 - 0.5 + 1e-9
        assert max(abs(p[0]), abs(p[1])) <= 10.0
    # The walls: faces at +-1.5 m, from the junction to 10 m, mirror images of each other.
    walls = sc.obstacles
    assert len(walls) == 8 and all(o.kind == "box" for o in walls)
    lo = np.array([o.c - o.half for o in walls])
    hi = np.array([o.c + o.half for o in walls])
    inner = np.minimum(np.abs(lo), np.abs(hi))
    assert np.isclose(inner.min(axis=1), 1.5).all()  # each wall's face towards its corridor
    assert np.isclose(np.maximum(np.abs(lo), np.abs(hi)).max(), 10.0)
    # The corner at (1.5, 1.5) is closed: a point just outside both corridors is inside a wall.
    assert min(obstacle_distance(o, np.array([1.55, 1.55])) for o in walls) < 0
    assert min(obstacle_distance(o, np.array([1.45, 5.0])) for o in walls) > 0
    with pytest.raises(ValueError):
        cross_walls(1.5, 1.0)


@pytest.mark.parametrize("seed", SEEDS)
def test_free_variants(seed):
    for name, half, (d0, d1), models in [
        ("free-10", 10.0, (4, 8), {"burger"}),
        ("free-dense-10", 3.0, (3, 5), {"burger"}),
        ("free-mixed-10", 10.0, (4, 8), {"burger", "waffle"}),
    ]:
        sc = load_scenario(name, seed=seed)
        assert {r.model.name for r in sc.robots} == models and len(sc.robots) == 10
        assert not sc.obstacles
        starts, goals = _layout(sc)
        radii = np.array([r.model.radius_m for r in sc.robots])[:, None]
        assert np.all(np.abs(starts) + radii <= half + 1e-9)
        assert np.all(np.abs(goals) + radii <= half + 1e-9)
        d = np.hypot(*(goals - starts).T)
        assert d.min() >= d0 - 1e-9 and d.max() <= d1 + 1e-9
        # Whole-degree yaws, as the paper drew them.
        deg = np.degrees([r.start_yaw_rad for r in sc.robots])
        np.testing.assert_allclose(deg, np.round(deg), atol=1e-9)
    swap = load_scenario("random-swap-10", seed=seed)
    starts, goals = _layout(swap)
    assert np.all(np.abs(np.vstack([starts, goals])) + 0.2 <= 5.0 + 1e-9)
    assert np.hypot(*(goals - starts).T).min() >= 3.0


def test_paper_scenarios_match_the_paper():
    def models(sc):
        names = [r.model.name for r in sc.robots]
        return {m: names.count(m) for m in set(names)}

    i10 = load_scenario("intersection-10")
    assert models(i10) == {"burger": 6, "waffle": 4}
    moving = [r for r in i10.robots if any(w.v is not None and np.any(w.v) for w in r.waypoints)]
    assert 2 <= len(moving) < 10
    # Everything inside the cross: a point is in the corridor of at least one axis.
    for r in i10.robots:
        for p in [r.start_xy] + [w.p for w in r.waypoints]:
            assert min(abs(p[0]), abs(p[1])) < 1.5
    i13 = load_scenario("intersection-aerial-13")
    assert models(i13) == {"firefly": 7, "neo": 6}
    starts, goals = _layout(i13)
    assert np.hypot(*starts.T).max() <= 4.5  # near the centre
    assert np.hypot(*goals.T).min() >= 4.0  # out in the arms
    assert any(w.v is not None and np.any(w.v) for r in i13.robots for w in r.waypoints)
    u7 = load_scenario("unstructured-7")
    assert models(u7) == {"waffle": 4, "burger": 3}
    assert {o.kind for o in u7.obstacles} == {"circle", "box", "polygon"}
    assert len(u7.obstacles) >= 10
    # Spawned close to obstacles (the paper): within 1.2 m of one, clear by the checks above.
    for r in u7.robots:
        assert min(obstacle_distance(o, r.start_xy) for o in u7.obstacles) < 1.2
    u8 = load_scenario("unstructured-aerial-8")
    assert models(u8) == {"firefly": 2, "neo": 6}
    assert all(len(r.waypoints) >= 3 for r in u8.robots)
    assert all(r.start_yaw_rad == 0.0 for r in u8.robots)  # the paper spawned them at yaw 0
    # Turtlebot runs: ~2.5x the straight-line time.
    for sc in (i10, u7, load_scenario("free-6", seed=1)):
        assert 2.2 <= sc.duration_s / lower_bound_s(sc) <= 3.2


def test_lower_bound_on_a_tiny_scenario():
    sc = parse_scenario("""
[[robots]]
name = "a"
model = "disc"
start = [0.0, 0.0]
waypoints = [{ p = [3.0, 0.0] }, { p = [3.0, 4.0] }]

[[robots]]
name = "b"
model = "burger"
start = [0.0, 2.0]
goal = [2.2, 2.0]

[[robots]]
name = "c"
model = "disc"
start = [-2.0, 0.0]
waypoints = [{ p = [-2.0, 1.0], t = 6.0 }, { p = [-2.0, 3.0] }]
""")
    a, b, c = sc.robots
    assert robot_lower_bound_s(a) == pytest.approx(7.0)  # 3 + 4 m through the waypoint at 1 m/s
    assert robot_lower_bound_s(b) == pytest.approx(10.0)  # 2.2 m at 0.22 m/s
    assert robot_lower_bound_s(c) == pytest.approx(8.0)  # waits for t = 6 s, then 2 m
    assert lower_bound_s(sc) == pytest.approx(10.0)
    assert makespan_ratio(12.5, 10.0) == pytest.approx(1.25)
    assert makespan_ratio(None, 10.0) is None and makespan_ratio(3.0, 0.0) is None
    # The circle's bound is its diameter over v_max.
    assert lower_bound_s(load_scenario("circle-16")) == pytest.approx(8.0)


def test_suites():
    assert SUITES["all"] == PAPER + LITERATURE
    assert expand(["literature", "circle-8", "smoke"]) == list(LITERATURE) + list(SUITES["smoke"])
    assert expand(["cross-8"]) == ["cross-8"]
    for name in SUITES["all"]:
        load_scenario(name)
