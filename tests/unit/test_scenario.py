"""Scenario loading: built-ins, the circle generator, and one clear error per kind of bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol import Obstacle
from protocol.geometry import obstacle_distance
from protocol.scenario import (
    ScenarioError,
    circle_scenario,
    jitter_starts,
    list_scenarios,
    load_scenario,
    parse_scenario,
    polygon_problem,
)
from tests.helpers import clearances_needed

BUILTINS = ["default", "empty-swap-2", "circle-8", "intersection-4", "unstructured-firefly"]

ROBOT_A = """
[[robots]]
name = "a"
model = "disc"
start = [0.0, 0.0]
goal = [3.0, 0.0]
"""


def test_builtins_are_listed_and_load():
    names = [n for n, _ in list_scenarios()]
    for n in BUILTINS:
        if not n.startswith("circle-"):
            assert n in names
        sc = load_scenario(n)
        assert sc.name == n and sc.robots and sc.duration_s > 0 and sc.description
        assert sc.source == "builtin"
    assert "circle-N" in names
    assert all(d and not d.startswith("(invalid") for _, d in list_scenarios())


@pytest.mark.parametrize("name", BUILTINS)
def test_builtin_starts_keep_half_a_metre_clear(name):
    sc = load_scenario(name)
    for i, r in enumerate(sc.robots):
        for obs in sc.obstacles:
            for p, need in clearances_needed(r):
                assert obstacle_distance(obs, p) - r.model.radius_m >= need - 1e-9, (r.name, p)
        for q in sc.robots[:i]:
            gap = np.hypot(*(r.start_xy - q.start_xy)) - r.model.radius_m - q.model.radius_m
            assert gap >= 0.5 - 1e-9, (r.name, q.name)


def test_default_demo_is_mixed_and_short():
    sc = load_scenario("default")
    assert 6 <= len(sc.robots) <= 8
    assert {r.model.name for r in sc.robots} == {"burger", "waffle", "disc", "firefly", "neo"}
    kinds = {o.kind for o in sc.obstacles}
    assert {"box", "circle", "polygon"} <= kinds
    for r in sc.robots:
        straight_s = np.hypot(*(r.final_goal - r.start_xy)) / r.model.v_max_mps
        assert straight_s <= 30.0, r.name  # leaves room for detours within ~40 s


def test_intersection_and_unstructured_shapes():
    sc = load_scenario("intersection-4")
    assert len(sc.robots) == 4 and {r.model.kind for r in sc.robots} == {"diff"}
    # A corridor: at the origin's row, walls bound y to about +-1.5 m.
    walls_y = [o for o in sc.obstacles if o.kind == "box" and abs(math.sin(o.yaw)) < 1e-9]
    inner = min(abs(o.c[1]) - o.half[1] for o in walls_y)
    assert inner == pytest.approx(1.5, abs=1e-9)
    uf = load_scenario("unstructured-firefly")
    assert [r.model.name for r in uf.robots] == ["firefly"] and len(uf.robots[0].waypoints) == 3


@pytest.mark.parametrize("n", [2, 3, 8, 17, 32])
def test_circle_generator_is_exactly_symmetric(n):
    sc = load_scenario(f"circle-{n}")
    starts = np.array([r.start_xy for r in sc.robots])
    goals = np.array([r.final_goal for r in sc.robots])
    assert len(sc.robots) == n
    np.testing.assert_array_equal(goals, -starts)  # each to its antipode, bit for bit
    radii = np.hypot(*starts.T)
    assert np.ptp(radii) < 1e-12
    assert radii[0] >= 4.0 - 1e-12
    # Neighbours keep the built-in clearance even when N forces a bigger circle.
    chord = np.hypot(*(starts[0] - starts[1]))
    assert chord - 2 * sc.robots[0].model.radius_m >= 0.5 - 1e-9
    assert all(r.model.name == "disc" for r in sc.robots)


def test_circle_radius_and_model_are_parameters():
    sc = load_scenario("circle-6-r2.5-burger")
    assert np.hypot(*sc.robots[0].start_xy) == pytest.approx(2.5)
    assert sc.robots[0].model.name == "burger"
    assert np.hypot(*circle_scenario(4, radius_m=7.0).robots[0].start_xy) == pytest.approx(7.0)
    with pytest.raises(ScenarioError, match="circle-1: N: expected at least 2"):
        load_scenario("circle-1")
    with pytest.raises(ScenarioError, match="overlapping"):
        load_scenario("circle-40-r1")
    with pytest.raises(ScenarioError, match="model"):
        load_scenario("circle-4-tank")


def test_full_file_round_trip(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text("""
description = "two robots"
duration_s = 12.5
seed = 7
lidar_noise_m = 0.01
odom_noise_m = 0.002

[[obstacles]]
kind = "wall"
from = [0.0, 2.0]
to = [4.0, 2.0]
thickness = 0.2

[[obstacles]]
kind = "box"
center = [5.0, 5.0]
size = [1.0, 2.0]
yaw_deg = 90

[[robots]]
name = "w"
model = "waffle"
start = [0.0, 0.0]
yaw_deg = 90
goal_tol_m = 0.3
waypoints = [{ p = [1.0, 0.0] }, { p = [3.0, 0.0], t = 20.0, v = [0.1, 0.0] }]
[robots.overrides]
v_max_mps = 0.2
lidar = { n_rays = 180 }

[[robots]]
name = "f"
model = "firefly"
start = [3.0, -2.0]
""")
    sc = load_scenario(str(path))
    assert (sc.name, sc.duration_s, sc.seed, sc.lidar_noise_m, sc.odom_noise_m) == (
        "mine",
        12.5,
        7,
        0.01,
        0.002,
    )
    assert sc.source == str(path)
    wall, box = sc.obstacles
    assert wall.kind == "box" and wall.half == pytest.approx([2.0, 0.1])
    np.testing.assert_allclose(wall.c, [2.0, 2.0])
    assert box.half == pytest.approx([0.5, 1.0]) and box.yaw == pytest.approx(math.pi / 2)
    w = sc.robot("w")
    assert w.start_yaw_rad == pytest.approx(math.pi / 2) and w.goal_tol_m == 0.3
    assert w.model.v_max_mps == 0.2 and w.model.lidar.n_rays == 180
    assert w.waypoints[1].t == 20.0 and list(w.waypoints[1].v) == [0.1, 0.0]
    np.testing.assert_array_equal(w.final_goal, [3.0, 0.0])
    f = sc.robot("f")
    assert f.waypoints == () and list(f.final_goal) == [3.0, -2.0]  # no goal: stay
    assert f.goal_tol_m == pytest.approx(0.15)
    with pytest.raises(KeyError):
        sc.robot("nobody")


def test_error_message_is_one_line_naming_file_field_and_expectation(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "scenarios").mkdir()
    robots = "".join(
        f"""
[[robots]]
name = "r{i}"
model = "{m}"
start = [{2 * i}.0, 0.0]
"""
        for i, m in enumerate(["disc", "burger", "tank"])
    )
    (tmp_path / "scenarios" / "x.toml").write_text(robots)
    with pytest.raises(ScenarioError) as e:
        load_scenario("scenarios/x.toml")
    assert str(e.value) == (
        "scenarios/x.toml: robots[2].model: expected one of burger, "
        "waffle, firefly, neo, disc; got 'tank'"
    )
    assert (e.value.path, e.value.field) == ("scenarios/x.toml", "robots[2].model")


BAD = [
    # (toml text, field in the message, a phrase of the expectation)
    ("duration_s = \n", "line 1", "valid TOML"),
    ("duraton_s = 5\n" + ROBOT_A, "duraton_s", "known key"),
    ("duration_s = 'ten'\n" + ROBOT_A, "duration_s", "a number"),
    ("duration_s = -1\n" + ROBOT_A, "duration_s", "> 0"),
    ("seed = 1.5\n" + ROBOT_A, "seed", "integer"),
    ("", "robots", "at least one"),
    (ROBOT_A + "colour = 'red'\n", "robots[0].colour", "known key"),
    (ROBOT_A.replace("start = [0.0, 0.0]", "start = [0.0]"), "robots[0].start", "[x, y]"),
    (ROBOT_A.replace("start = [0.0, 0.0]", 'start = "here"'), "robots[0].start", "[x, y]"),
    (ROBOT_A.replace("start = [0.0, 0.0]\n", ""), "robots[0].start", "required"),
    (ROBOT_A.replace('name = "a"', 'name = "a/b"'), "robots[0].name", "characters"),
    (ROBOT_A + ROBOT_A.replace("[0.0, 0.0]", "[5.0, 5.0]"), "robots[1].name", "unique"),
    (
        ROBOT_A + ROBOT_A.replace('"a"', '"b"').replace("[0.0, 0.0]", "[0.3, 0.0]"),
        "robots[1].start",
        "clear of robots[0]",
    ),
    (
        "[[obstacles]]\nkind = 'circle'\ncenter = [0.1, 0.1]\nradius = 0.3\n" + ROBOT_A,
        "robots[0].start",
        "clear of obstacles[0]",
    ),
    # Outside the obstacle, but closer than the robot's radius (inflated check).
    (
        "[[obstacles]]\nkind = 'circle'\ncenter = [0.0, 0.35]\nradius = 0.2\n" + ROBOT_A,
        "robots[0].start",
        "robot radius",
    ),
    (
        "[[obstacles]]\nkind = 'box'\ncenter = [3.0, 0.3]\nsize = [1.0, 0.3]\n" + ROBOT_A,
        "robots[0].goal",
        "clear of obstacles[0]",
    ),
    (
        "[[obstacles]]\nkind = 'box'\ncenter = [3.0, 3.0]\nsize = [1.0, 0.0]\n" + ROBOT_A,
        "obstacles[0].size",
        "> 0",
    ),
    (
        "[[obstacles]]\nkind = 'circle'\ncenter = [3.0, 3.0]\nradius = 0\n" + ROBOT_A,
        "obstacles[0].radius",
        "> 0",
    ),
    ("[[obstacles]]\nkind = 'blob'\n" + ROBOT_A, "obstacles[0].kind", "one of circle"),
    (
        "[[obstacles]]\nkind = 'circle'\ncentre = [3.0, 3.0]\nradius = 1\n" + ROBOT_A,
        "obstacles[0].centre",
        "known key",
    ),
    ("[[obstacles]]\nkind = 'circle'\nradius = 1\n" + ROBOT_A, "obstacles[0].center", "required"),
    (
        "[[obstacles]]\nkind = 'polygon'\npoints = [[5, 5], [7, 5], [6, 5.5], [6, 7]]\n" + ROBOT_A,
        "obstacles[0].points",
        "convex",
    ),
    (
        "[[obstacles]]\nkind = 'polygon'\npoints = [[5, 5], [7, 5], [5, 7], [7, 7]]\n" + ROBOT_A,
        "obstacles[0].points",
        "convex",
    ),
    (
        "[[obstacles]]\nkind = 'polygon'\npoints = [[5, 5], [7, 5]]\n" + ROBOT_A,
        "obstacles[0].points",
        "3 to 64",
    ),
    (
        "[[obstacles]]\nkind = 'wall'\nfrom = [5, 5]\nto = [5, 5]\n" + ROBOT_A,
        "obstacles[0].to",
        "different",
    ),
    (
        ROBOT_A.replace(
            "goal = [3.0, 0.0]",
            "waypoints = [{p = [1.0, 0.0], t = 5.0}, {p = [2.0, 0.0], t = 5.0}]",
        ),
        "robots[0].waypoints[1].t",
        "increasing",
    ),
    (
        ROBOT_A.replace("goal = [3.0, 0.0]", "waypoints = [{q = [1.0, 0.0]}]"),
        "robots[0].waypoints[0].q",
        "known key",
    ),
    (
        ROBOT_A.replace("goal = [3.0, 0.0]", "waypoints = [{p = [1.0, 0.0], t = -1.0}]"),
        "robots[0].waypoints[0].t",
        ">= 0",
    ),
    (
        "[[obstacles]]\nkind = 'circle'\ncenter = [2.0, 2.0]\nradius = 0.5\n"
        + ROBOT_A.replace("goal = [3.0, 0.0]", "waypoints = [{p = [2.0, 2.2]}, {p = [3.0, 0.0]}]"),
        "robots[0].waypoints[0].p",
        "clear of obstacles[0]",
    ),
    (ROBOT_A + "[robots.overrides]\nv_max = 2.0\n", "robots[0].overrides.v_max", "one of"),
    (ROBOT_A + "[robots.overrides]\na_max_mps2 = -2.0\n", "robots[0].overrides.a_max_mps2", "> 0"),
    (
        ROBOT_A + "[robots.overrides.lidar]\nn_rays = 1.5\n",
        "robots[0].overrides.lidar.n_rays",
        "integer",
    ),
    (
        ROBOT_A.replace('"disc"', '"burger"') + "[robots.overrides]\nj_max_mps3 = 2.0\n",
        "robots[0].overrides.j_max_mps3",
        "2nd order",
    ),
]


@pytest.mark.parametrize("text,field,expected", BAD)
def test_bad_input_gives_one_clear_error(tmp_path, text, field, expected):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as e:
        load_scenario(str(path))
    msg = str(e.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: {field}: expected "), msg
    assert expected in msg, msg


def test_missing_file_and_unknown_name():
    with pytest.raises(ScenarioError, match="nope: scenario: expected a TOML file or a built-in"):
        load_scenario("nope")
    with pytest.raises(ScenarioError, match="no such file"):
        load_scenario("/no/such/file.toml")


def test_polygon_checks():
    assert polygon_problem(np.array([[0, 0], [1, 0], [0, 1]], float)) is None
    assert polygon_problem(np.array([[0, 0], [0, 1], [1, 0]], float)) is None  # clockwise ok
    assert "non-convex" in polygon_problem(np.array([[0, 0], [2, 0], [1, 0.5], [1, 2]], float))
    # A pentagram turns the same way at every vertex but winds twice: self-intersecting.
    th = np.pi / 2 + 4 * np.pi / 5 * np.arange(5)
    star = np.c_[np.cos(th), np.sin(th)]
    assert polygon_problem(star) == "self-intersecting"
    assert "collinear" in polygon_problem(np.array([[0, 0], [1, 0], [2, 0]], float))
    assert "repeated" in polygon_problem(np.array([[0, 0], [0, 0], [1, 0], [0, 1]], float))


def test_obstacle_distance_is_signed():
    box = Obstacle("box", c=np.array([0.0, 0.0]), half=np.array([1.0, 0.5]), yaw=math.pi / 2)
    assert obstacle_distance(box, np.array([0.0, 2.0])) == pytest.approx(1.0)
    assert obstacle_distance(box, np.array([1.0, 0.0])) == pytest.approx(0.5)
    assert obstacle_distance(box, np.array([0.0, 0.0])) == pytest.approx(-0.5)
    tri = Obstacle("polygon", pts=np.array([[0.0, 0.0], [0.0, 2.0], [2.0, 0.0]]))  # clockwise
    assert obstacle_distance(tri, np.array([0.5, 0.5])) == pytest.approx(-0.5)
    assert obstacle_distance(tri, np.array([-1.0, 1.0])) == pytest.approx(1.0)


def test_parse_scenario_reports_the_given_path():
    with pytest.raises(ScenarioError, match=r"^inline: line 2: expected valid TOML"):
        parse_scenario("a = 1\nb = = 2\n", "inline")


def test_jittered_starts_move_each_start_within_the_bound_and_keep_everything_else():
    def starts(scenario):
        return np.array([r.start_xy for r in scenario.robots])

    sc = load_scenario("circle-16")
    a, again, b = (jitter_starts(sc, 0.03, k) for k in (0, 0, 1))
    assert (a.name, b.name) == ("circle-16-j0", "circle-16-j1")
    off = starts(a) - starts(sc)
    assert np.all(np.abs(off) <= 0.03) and np.abs(off).max() > 0.015  # moved, within the bound
    assert np.array_equal(starts(a), starts(again))
    assert not np.any(np.all(starts(a) == starts(b), axis=1))
    for r, q in zip(a.robots, sc.robots, strict=True):
        assert np.array_equal(r.final_goal, q.final_goal) and r.start_yaw_rad == q.start_yaw_rad
    assert np.array_equal(sc.robots[0].start_xy, [4.0, 0.0])  # the original is left alone
    assert np.array_equal(starts(jitter_starts(sc, 0.0, 3)), starts(sc))


def test_jitter_that_makes_starts_overlap_is_refused_naming_the_robot():
    sc = parse_scenario(
        "[[robots]]\nname = 'a'\nmodel = 'disc'\nstart = [0.0, 0.0]\ngoal = [3.0, 0.0]\n"
        "[[robots]]\nname = 'b'\nmodel = 'disc'\nstart = [0.41, 0.0]\ngoal = [-3.0, 0.0]\n",
        "two.toml",
    )
    outcomes = []
    for k in range(20):  # 1 cm apart, moved by up to 5 cm: some layouts overlap, some do not
        try:
            jitter_starts(sc, 0.05, k)
            outcomes.append("ok")
        except ScenarioError as e:
            assert "robots[1].start" in str(e) and "overlapping" in str(e)
            outcomes.append("refused")
    assert "ok" in outcomes and "refused" in outcomes
    for bad in (-0.1, float("nan"), "far"):
        with pytest.raises(ScenarioError, match="jitter"):
            jitter_starts(sc, bad, 0)
    for bad_seed in (-1, "3", 1.5):
        with pytest.raises(ScenarioError, match="seed"):
            jitter_starts(sc, 0.01, bad_seed)


# -- random-mixed-<seed> ------------------------------------------------------------------------

MIXED_SEEDS = range(6)


def _mixed_gaps(points: np.ndarray, radii: np.ndarray) -> np.ndarray:
    i, j = np.triu_indices(len(points), 1)
    return np.hypot(*(points[i] - points[j]).T) - radii[i] - radii[j]


def _mixed_fingerprint(sc) -> tuple:
    robots = tuple(
        (r.name, r.model.name, r.start_xy.tobytes(), r.final_goal.tobytes(), r.start_yaw_rad)
        for r in sc.robots
    )
    obstacles = tuple(
        (o.kind, o.c.tobytes(), o.r, None if o.half is None else o.half.tobytes(), o.yaw)
        for o in sc.obstacles
    )
    return sc.name, sc.duration_s, sc.seed, robots, obstacles


def test_random_mixed_is_bit_for_bit_the_same_for_a_name_and_differs_across_seeds():
    a, b = load_scenario("random-mixed-3"), load_scenario("random-mixed-3")
    assert _mixed_fingerprint(a) == _mixed_fingerprint(b)
    assert _mixed_fingerprint(a)[3] != _mixed_fingerprint(load_scenario("random-mixed-4"))[3]
    assert a.seed == 3 and a.source == "builtin"
    # The seed is the name: load_scenario's seed only sets the world's noise seed.
    c = load_scenario("random-mixed-3", seed=9)
    assert c.seed == 9 and _mixed_fingerprint(c)[3:] == _mixed_fingerprint(a)[3:]


@pytest.mark.parametrize("seed", MIXED_SEEDS)
def test_random_mixed_has_every_model_counts_in_bounds_and_clear_layouts(seed):
    from protocol.models import MODELS
    from protocol.scenario import (
        MIXED_GOAL_OBSTACLE_M,
        MIXED_OBSTACLES,
        MIXED_ROBOTS,
        MIXED_START_OBSTACLE_M,
        START_CLEARANCE_M,
    )

    sc = load_scenario(f"random-mixed-{seed}")
    assert MIXED_ROBOTS[0] <= len(sc.robots) <= MIXED_ROBOTS[1]
    assert MIXED_OBSTACLES[0] <= len(sc.obstacles) <= MIXED_OBSTACLES[1]
    assert {r.model.name for r in sc.robots} == set(MODELS)
    assert {o.kind for o in sc.obstacles} <= {"box", "circle"}  # walls are thin boxes
    radii = np.array([r.model.radius_m for r in sc.robots])
    starts = np.array([r.start_xy for r in sc.robots])
    goals = np.array([r.final_goal for r in sc.robots])
    assert _mixed_gaps(starts, radii).min() >= START_CLEARANCE_M - 1e-9
    assert _mixed_gaps(goals, radii).min() >= START_CLEARANCE_M - 1e-9
    for r in sc.robots:
        assert len(r.waypoints) == 1 and np.hypot(*(r.final_goal - r.start_xy)) >= 2.0
        for o in sc.obstacles:
            assert obstacle_distance(o, r.start_xy) >= r.model.radius_m + MIXED_START_OBSTACLE_M
            assert obstacle_distance(o, r.final_goal) >= r.model.radius_m + MIXED_GOAL_OBSTACLE_M
    assert sc.duration_s > 0 and f"seed {seed}" in sc.description


@pytest.mark.parametrize("seed", MIXED_SEEDS)
def test_random_mixed_passes_the_reachability_check(seed):
    from protocol.reachability import sealed_goals

    assert sealed_goals(load_scenario(f"random-mixed-{seed}")) == []


def test_random_mixed_rejects_a_sealed_layout_and_agrees_with_the_check():
    from protocol.reachability import sealed_goals
    from protocol.scenario import mixed_sealed

    sc = parse_scenario(
        """
[[obstacles]]
kind = "wall"
from = [-3.0, 1.0]
to = [3.0, 1.0]
[[obstacles]]
kind = "wall"
from = [-3.0, -1.0]
to = [3.0, -1.0]
[[robots]]
name = "in"
model = "neo"
start = [-2.0, 0.0]
goal = [2.0, 0.0]
[[robots]]
name = "plug"
model = "waffle"
start = [1.5, 0.0]
goal = [0.0, 0.0]
"""
    )
    assert mixed_sealed(sc.robots, sc.obstacles) == ["in"]
    assert [s.robot for s in sealed_goals(sc)] == ["in"]


def test_random_mixed_robot_count_suffix_and_bad_names():
    sc = load_scenario("random-mixed-5-n8")
    assert sc.name == "random-mixed-5-n8" and len(sc.robots) == 8
    assert "random-mixed-N" in [n for n, _ in list_scenarios()]
    for bad, field in (
        ("random-mixed-5-n4", "N"),
        ("random-mixed-5-n25", "N"),
        ("random-mixed-x", "name"),
        ("random-mixed--2", "name"),
    ):
        with pytest.raises(ScenarioError) as exc:
            load_scenario(bad)
        assert exc.value.field == field and "\n" not in str(exc.value)
