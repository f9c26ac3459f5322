"""Run metrics on hand-built message lists (no files, no network)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_world.recording import metrics
from drho_world.recording.metrics import RunMetrics, compute, obstacle_signed_distance
from protocol.messages import Diag, Event, Map, Obstacle, RobotInfo, Truth

DT = 0.02  # truth period, s


def robot(name, start, radius=0.2, tol=0.1):
    return RobotInfo(
        name=name,
        model="disc",
        radius=radius,
        goal_tol=tol,
        v_max=1.0,
        start=np.asarray(start, float),
    )


def world_map(robots, obstacles=(), scenario="synthetic"):
    return Map(stamp=0.0, scenario=scenario, obstacles=tuple(obstacles), robots=tuple(robots))


def truth(t, names, p, goal, reached=None):
    p = np.asarray(p, float).reshape(-1, 2)
    goal = np.asarray(goal, float).reshape(-1, 2)
    n = len(names)
    if reached is None:
        reached = np.zeros(n, np.uint8)
    return Truth(
        stamp=t,
        names=tuple(names),
        p=p,
        v=np.zeros((n, 2)),
        yaw=np.zeros(n),
        goal=goal,
        reached=np.asarray(reached, np.uint8),
    )


def track(names, positions, goals, t0=0.0, dt=DT):
    """Truth items for positions (T, n, 2) and goals (n, 2) or (T, n, 2)."""
    positions = np.asarray(positions, float)
    goals = np.asarray(goals, float)
    if goals.ndim == 2:
        goals = np.broadcast_to(goals, positions.shape)
    return [
        ("world/truth", truth(t0 + k * dt, names, positions[k], goals[k]))
        for k in range(len(positions))
    ]


def event(t, kind, a, b=None, depth=None):
    return ("world/events", Event(stamp=t, kind=kind, a=a, b=b, depth=depth))


def diag(t, feedback=1.0, solve=0.5, latency=2.0, status=1, fallback="none"):
    return Diag(
        stamp=t,
        feedback_ms=feedback,
        preparation_ms=1.0,
        solve_ms=solve,
        latency_ms=latency,
        qp_status=status,
        iterations=5,
        fallback=fallback,
        tracks=0,
        obstacles=0,
        dropped=0,
    )


def line(p0, p1, n):
    """n points from p0 to p1 inclusive, shape (n, 2)."""
    s = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - s) * np.asarray(p0, float) + s * np.asarray(p1, float)


# -- clearance -----------------------------------------------------------------------------


def test_clearance_of_two_discs_is_centre_distance_minus_radii():
    ra, rb = 0.2, 0.3
    m = world_map([robot("a", (0, 0), ra), robot("b", (2, 0), rb)])
    gaps = [1.5, 1.1, 1.3]  # centre distances over three samples
    items = [("world/map", m)]
    for k, d in enumerate(gaps):
        items.append(("world/truth", truth(k * DT, "ab", [[0, 0], [d, 0]], [[5, 5], [6, 6]])))
    out = compute(items)
    assert out["min_clearance_m"] == pytest.approx(min(gaps) - ra - rb)


def test_overlapping_discs_give_negative_clearance():
    m = world_map([robot("a", (0, 0), 0.2), robot("b", (1, 0), 0.2)])
    items = [
        ("world/map", m),
        ("world/truth", truth(0.0, "ab", [[0, 0], [1, 0]], [[5, 5], [6, 6]])),
        ("world/truth", truth(DT, "ab", [[0, 0], [0.3, 0.0]], [[5, 5], [6, 6]])),
    ]
    out = compute(items)
    assert out["min_clearance_m"] == pytest.approx(0.3 - 0.4)
    assert out["min_clearance_m"] < 0


def test_obstacle_signed_distances_circle_box_polygon():
    pts = np.array([[3.0, 0.0], [0.0, 0.0], [0.5, 0.0]])
    circle = Obstacle(kind="circle", c=np.array([0.0, 0.0]), r=1.0)
    np.testing.assert_allclose(obstacle_signed_distance(circle, pts), [2.0, -1.0, -0.5])
    # A square of side 2 turned by 45 deg: its corner points along +x at distance sqrt(2).
    box = Obstacle(kind="box", c=np.array([0.0, 0.0]), half=np.array([1.0, 1.0]), yaw=math.pi / 4)
    d = obstacle_signed_distance(box, pts)
    assert d[0] == pytest.approx(3.0 - math.sqrt(2))
    assert d[1] == pytest.approx(-1.0)  # centre: 1 from every face
    assert d[2] < 0
    # A clockwise-listed triangle is accepted too.
    tri = Obstacle(kind="polygon", pts=np.array([[0.0, 1.0], [1.0, -1.0], [-1.0, -1.0]]))
    dt = obstacle_signed_distance(tri, np.array([[0.0, -2.0], [0.0, 0.0]]))
    assert dt[0] == pytest.approx(1.0)
    assert dt[1] < 0


def test_clearance_to_an_obstacle_subtracts_the_radius():
    ob = Obstacle(kind="box", c=np.array([3.0, 0.0]), half=np.array([0.5, 1.0]), yaw=0.0)
    m = world_map([robot("a", (0, 0), 0.25)], [ob])
    pos = line((0, 0), (2.0, 0), 11)[:, None, :]  # closest at x = 2: 0.5 from the face
    out = compute([("world/map", m), *track("a", pos, [[0, 5]])])
    assert out["min_clearance_m"] == pytest.approx(0.5 - 0.25)


def test_map_after_truth_still_gives_clearance():
    m = world_map([robot("a", (0, 0), 0.2), robot("b", (1, 0), 0.2)])
    items = [
        ("world/truth", truth(0.0, "ab", [[0, 0], [1, 0]], [[5, 5], [6, 6]])),
        ("world/map", m),
    ]
    assert compute(items)["min_clearance_m"] == pytest.approx(0.6)


# -- collisions ----------------------------------------------------------------------------


def test_collisions_counted_once_per_pair_episode_and_depth_is_the_max():
    m = world_map([robot("a", (0, 0)), robot("b", (1, 0))])
    items = [
        ("world/map", m),
        event(1.0, "collision_begin", "a", "b", 0.01),
        event(1.0, "collision_begin", "b", "a", 0.01),  # the same contact, reported by b
        event(1.2, "collision_end", "b", "a", 0.03),
        event(2.0, "collision_begin", "a", "b", 0.02),  # a second episode
        event(2.1, "collision_end", "a", "b", 0.02),
        event(3.0, "collision_begin", "a", "obstacle:0", 0.05),
        event(3.5, "collision_end", "a", "obstacle:0", 0.07),
        event(4.0, "collision_begin", "a", "obstacle:0", 0.01),
        event(4.0, "collision_begin", "b", "obstacle:0", 0.01),
        event(5.0, "goal_reached", "a"),
    ]
    out = compute(items)
    assert out["collisions"] == {"robot_robot": 2, "robot_obstacle": 3}
    assert out["max_penetration_m"] == pytest.approx(0.07)


def test_no_collision_events_means_zero_not_null_when_the_world_was_recorded():
    m = world_map([robot("a", (0, 0))])
    out = compute([("world/map", m), *track("a", line((0, 0), (1, 0), 5)[:, None], [[1, 0]])])
    assert out["collisions"] == {"robot_robot": 0, "robot_obstacle": 0}
    assert out["max_penetration_m"] is None
    assert out["success"] is True


# -- reaching, makespan, path ratio --------------------------------------------------------


def test_makespan_uses_the_final_stay_at_the_goal():
    ga, gb = (2.0, 0.0), (0.0, 2.0)
    m = world_map([robot("a", (0, 0), tol=0.1), robot("b", (0, 0.5), tol=0.1)])
    n = 201  # 4 s at 50 Hz
    pa = np.vstack([line((0, 0), ga, 101), np.tile(ga, (n - 101, 1))])  # there at k=100
    # b reaches its goal at k=50, leaves, and comes back to stay from k=150.
    pb = np.vstack(
        [
            line((0, 0.5), gb, 51),
            line(gb, (0, 1.0), 50),
            line((0, 1.0), gb, 50),
            np.tile(gb, (n - 151, 1)),
        ]
    )
    pos = np.stack([pa, pb], axis=1)
    t0 = 1.0  # the recording starts late: times stay the world's sim times
    out = compute([("world/map", m), *track("ab", pos, [ga, gb], t0=t0)])
    # The final stay begins right after the last sample farther than the tolerance.
    ka = int(np.flatnonzero(np.linalg.norm(pa - ga, axis=1) > 0.1)[-1]) + 1
    kb = int(np.flatnonzero(np.linalg.norm(pb - gb, axis=1) > 0.1)[-1]) + 1
    assert kb > 101 > ka  # b's first pass (k <= 50) does not count
    assert out["reached"] == 2
    assert out["per_robot"]["a"]["time_to_goal_s"] == pytest.approx(t0 + ka * DT)
    assert out["per_robot"]["b"]["time_to_goal_s"] == pytest.approx(t0 + kb * DT)
    assert out["makespan_s"] == pytest.approx(t0 + kb * DT)
    assert out["mean_time_to_goal_s"] == pytest.approx(t0 + (ka + kb) * DT / 2)
    assert out["duration_s"] == pytest.approx(t0 + (n - 1) * DT)


def test_goal_change_judges_the_latest_goal():
    g1, g2 = np.array([1.0, 0.0]), np.array([1.0, 1.0])
    m = world_map([robot("a", (0, 0), tol=0.05)])
    p = np.vstack([line((0, 0), g1, 51), np.tile(g1, (50, 1)), line(g1, g2, 51)])
    goals = np.vstack([np.tile(g1, (101, 1)), np.tile(g2, (51, 1))])[:, None, :]
    out = compute([("world/map", m), *track("a", p[:, None, :], goals)])
    k = 101 + int(np.argmax(np.linalg.norm(p[101:] - g2, axis=1) <= 0.05))
    assert out["per_robot"]["a"]["reached"] is True
    assert out["per_robot"]["a"]["time_to_goal_s"] == pytest.approx(k * DT)
    # Straight line is start -> final goal.
    assert out["per_robot"]["a"]["straight_m"] == pytest.approx(float(np.linalg.norm(g2)))


def test_not_reached_gives_null_makespan_and_no_success():
    m = world_map([robot("a", (0, 0)), robot("b", (0, 1))])
    pos = np.stack([line((0, 0), (1, 0), 20), line((0, 1), (0.5, 1), 20)], axis=1)
    out = compute([("world/map", m), *track("ab", pos, [[1, 0], [1, 1]])])
    assert out["reached"] == 1
    assert out["success"] is False
    assert out["makespan_s"] is None
    assert out["per_robot"]["b"]["time_to_goal_s"] is None
    assert out["mean_time_to_goal_s"] == pytest.approx(out["per_robot"]["a"]["time_to_goal_s"])


def test_collision_spoils_success():
    m = world_map([robot("a", (0, 0))])
    items = [
        ("world/map", m),
        *track("a", line((0, 0), (1, 0), 5)[:, None], [[1, 0]]),
        event(0.05, "collision_begin", "a", "obstacle:3", 0.0),
    ]
    out = compute(items)
    assert out["reached"] == 1 and out["success"] is False


def test_path_length_ratio_fleet_total():
    m = world_map([robot("a", (0, 0)), robot("b", (5, 0))])
    # a goes the L-shaped way (2 m) to a goal sqrt(2) away; b goes straight 3 m.
    pa = np.vstack([line((0, 0), (1, 0), 50), line((1, 0), (1, 1), 51)[1:]])
    pb = line((5, 0), (8, 0), 100)
    out = compute([("world/map", m), *track("ab", np.stack([pa, pb], 1), [[1, 1], [8, 0]])])
    assert out["per_robot"]["a"]["path_length_m"] == pytest.approx(2.0)
    assert out["path_length_ratio"] == pytest.approx((2.0 + 3.0) / (math.sqrt(2) + 3.0))


def test_streamed_blocks_match_a_direct_computation():
    rng = np.random.default_rng(3)
    n = 3 * metrics.BLOCK_SAMPLES + 17
    pos = np.cumsum(rng.normal(0, 0.01, (n, 3, 2)), axis=0) + np.array([[0, 0], [1, 0], [0, 1]])
    r = 0.1
    m = world_map([robot(nm, pos[0, i], r) for i, nm in enumerate("abc")])
    out = compute([("world/map", m), *track("abc", pos, [[9, 9]] * 3)])
    direct_path = np.linalg.norm(np.diff(pos, axis=0), axis=2).sum(axis=0)
    for i, nm in enumerate("abc"):
        assert out["per_robot"][nm]["path_length_m"] == pytest.approx(direct_path[i], abs=1e-6)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None, :], axis=-1)
    iu = np.triu_indices(3, 1)
    assert out["min_clearance_m"] == pytest.approx(d[:, iu[0], iu[1]].min() - 2 * r, abs=1e-6)


# -- stalls --------------------------------------------------------------------------------


def _stall_run(hold_s, at_goal=False, jitter=0.0):
    """Robot a moves 1 m, holds still for hold_s, moves 1 m more; b always moves."""
    k_hold = round(hold_s / DT)
    p_hold = (1.0, 0.0)
    goal = p_hold if at_goal else (2.0, 0.0)
    rng = np.random.default_rng(0)
    hold = np.tile(p_hold, (k_hold, 1)) + rng.uniform(-jitter, jitter, (k_hold, 2))
    pa = np.vstack([line((0, 0), p_hold, 100), hold, line(p_hold, (2, 0), 100)])
    if at_goal:
        pa = np.vstack([line((0, 0), p_hold, 100), hold])
    pb = line((0, 5), (20, 5), len(pa))
    m = world_map([robot("a", (0, 0)), robot("b", (0, 5))])
    return compute([("world/map", m), *track("ab", np.stack([pa, pb], 1), [goal, (20, 5)])])


def test_standing_still_for_more_than_the_window_is_a_stall():
    out = _stall_run(metrics.STALL_WINDOW_S + 1.0)
    assert out["stalled"] == ["a"]


def test_jitter_in_place_is_still_a_stall():
    out = _stall_run(metrics.STALL_WINDOW_S + 2.0, jitter=0.01)
    assert out["stalled"] == ["a"]


def test_a_short_pause_is_not_a_stall():
    out = _stall_run(metrics.STALL_WINDOW_S - 1.0)
    assert out["stalled"] == []


def test_waiting_at_the_goal_is_not_a_stall():
    out = _stall_run(metrics.STALL_WINDOW_S + 3.0, at_goal=True)
    assert out["stalled"] == []
    assert out["per_robot"]["a"]["reached"] is True


# -- plan, messages, nulls -----------------------------------------------------------------


def test_plan_figures_from_diag():
    rng = np.random.default_rng(1)
    items = []
    fb_all, solve_all, lat_all = [], [], []
    rate = {"a": 25.0, "b": 20.0}
    for name, hz in rate.items():
        for k in range(101):
            fb, sv, lat = rng.uniform(0.5, 5.0, 3)
            status = -2 if k % 25 == 0 else 0 if k % 10 == 7 else 1
            fallback = (
                "brake"
                if k % 50 == 0
                else "yield"
                if k % 10 == 5
                else "hold"
                if k % 10 == 7
                else "none"
            )
            items.append((f"robot/{name}/diag", diag(k / hz, fb, sv, lat, status, fallback)))
            fb_all.append(fb)
            solve_all.append(sv)
            lat_all.append(lat)
    out = compute(items)
    plan = out["plan"]
    assert plan["cycles"] == 202
    assert plan["rate_hz"] == pytest.approx(np.mean(list(rate.values())))
    assert plan["infeasible"] == 2 * 5
    assert plan["fallbacks"] == 2 * 3  # yields are not fallbacks: counted on their own
    assert plan["yields"] == 2 * 10
    assert plan["holds"] == 2 * 10  # parked cycles ran no QP (status 0): not infeasible either
    assert plan["feedback_ms"]["p95"] == pytest.approx(np.percentile(fb_all, 95), abs=1e-6)
    assert plan["solve_ms"]["max"] == pytest.approx(max(solve_all), abs=1e-6)
    assert out["latency_ms"]["p50"] == pytest.approx(np.median(lat_all), abs=1e-6)
    assert out["per_robot"]["a"]["rate_hz"] == pytest.approx(25.0)
    assert out["messages"] == {"robot/a/diag": 101, "robot/b/diag": 101}


def test_malformed_and_message_counts():
    acc = RunMetrics()
    acc.add("robot/a/traj", None)
    acc.add("robot/a/traj", None)
    acc.add_undecoded("robot/a/odom")
    acc.add("world/events", Event(stamp=0.0, kind="goal_reached", a="a"))
    out = acc.result()
    assert out["malformed_dropped"] == 2
    assert out["messages"] == {"robot/a/odom": 1, "robot/a/traj": 2, "world/events": 1}
    acc2 = RunMetrics()
    acc2.malformed_override = 7
    assert acc2.result()["malformed_dropped"] == 7


EXPECTED_KEYS = {
    "scenario",
    "duration_s",
    "robots",
    "reached",
    "success",
    "collisions",
    "max_penetration_m",
    "min_clearance_m",
    "makespan_s",
    "mean_time_to_goal_s",
    "path_length_ratio",
    "plan",
    "messages",
    "malformed_dropped",
    "stalled",
    "latency_ms",
    "per_robot",
}


def test_nulls_without_data():
    out = compute([])
    assert set(out) == EXPECTED_KEYS
    for k in EXPECTED_KEYS - {"plan", "messages", "malformed_dropped", "per_robot", "latency_ms"}:
        assert out[k] is None, k
    assert out["plan"]["cycles"] == 0
    assert out["plan"]["rate_hz"] is None
    assert out["plan"]["feedback_ms"] == {"p50": None, "p95": None, "p99": None, "max": None}
    assert out["latency_ms"] == {"p50": None, "p95": None, "max": None}
    assert out["messages"] == {} and out["per_robot"] == {}


def test_truth_without_map_uses_the_reached_flag_and_skips_clearance():
    items = [
        ("world/truth", truth(0.0, "a", [[0, 0]], [[1, 0]], [0])),
        ("world/truth", truth(0.5, "a", [[0.98, 0]], [[1, 0]], [1])),
        ("world/truth", truth(1.0, "a", [[1, 0]], [[1, 0]], [1])),
    ]
    out = compute(items)
    assert out["reached"] == 1
    assert out["per_robot"]["a"]["time_to_goal_s"] == pytest.approx(0.5)
    assert out["min_clearance_m"] is None
    assert out["scenario"] is None


def test_time_in_each_planner_mode_and_where_a_robot_that_did_not_reach_was_left():
    m = world_map([robot("a", (0, 0)), robot("b", (0, 1))])
    pos = np.stack([line((0, 0), (1, 0), 20), line((0, 1), (0.5, 1), 20)], axis=1)
    modes = ["free"] * 10 + ["guided"] * 5 + ["yielding"] * 3 + ["holding"] * 2
    diags = []
    for k, mode in enumerate(modes):
        d = diag(0.04 * k)
        d.mode, d.no_progress_s = mode, 0.04 * k
        diags.append(("robot/b/diag", d))
    out = compute([("world/map", m), *track("ab", pos, [[1, 0], [1, 1]]), *diags])
    b = out["per_robot"]["b"]
    # Each cycle lasts until the next; the last one has no end yet.
    assert b["modes_s"] == pytest.approx(
        {"free": 0.4, "guided": 0.2, "yielding": 0.12, "holding": 0.04}
    )
    assert b["last_mode"] == "holding" and b["no_progress_s"] == pytest.approx(0.76)
    assert b["last_position_m"] == pytest.approx([0.5, 1.0])
    assert "last_position_m" not in out["per_robot"]["a"]  # it reached
    text = metrics.format_summary(out)
    assert "not reached: b at (0.50, 1.00), last mode holding, no progress for 0.8 s" in text
