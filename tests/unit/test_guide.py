"""The guide point around mapped obstacles (planning.guide), alone and in the closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_agent.planning.guide import (
    GuideConfig,
    StallTrigger,
    guide_point,
    line_blocked,
    standing_discs,
)
from drho_agent.planning.planner import (
    Planner,
    PlannerConfig,
    WaypointQueue,
    prepare_regions,
    sample_times,
)
from drho_agent.tracking.association import Track, TrackerConfig
from protocol import State, Waypoint, evaluate
from protocol.geometry import Box, Circle
from tests.unit.test_closed_loop import MODELS, PERIOD

R = 0.2


def test_no_obstacle_or_a_clear_line_gives_no_guide():
    c = Circle(np.array([2.0, 0.0]), 0.5)
    assert guide_point(np.zeros(2), np.array([5.0, 0.0]), [], R) is None
    assert guide_point(np.zeros(2), np.array([0.0, 5.0]), [c], R) is None
    assert not line_blocked(np.zeros(2), np.array([0.0, 5.0]), [c], R)


def test_a_circle_square_across_the_line_is_passed_on_the_right_with_clearance():
    c = Circle(np.array([2.0, 0.0]), 0.5)
    p, goal = np.zeros(2), np.array([5.0, 0.0])
    assert line_blocked(p, goal, [c], R)
    q = guide_point(p, goal, [c], R)
    assert q is not None
    assert q[1] < -0.3  # right of the line heading +x: the fixed tie-break
    assert c.signed_distance(q) >= R + GuideConfig().clearance_m - 1e-9
    # The segment to it is clear (it is a point the robot can aim at directly).
    seg = p + np.linspace(0, 1, 50)[:, None] * (q - p)
    assert c.signed_distance_many(seg).min() >= R + GuideConfig().clearance_m - 0.1
    # It is on the way: going there shortens the remaining straight distance to the goal.
    assert np.hypot(*(goal - q)) < np.hypot(*(goal - p))


def test_a_wall_is_rounded_at_its_nearer_end():
    wall = Box(np.array([2.5, 0.6]), np.array([0.1, 1.2]))  # y in [-0.6, 1.8]
    q = guide_point(np.zeros(2), np.array([5.0, -0.9]), [wall], R)
    assert q is not None and q[1] < -0.6 - R  # below the wall's lower end
    assert wall.signed_distance(q) >= R


def test_a_robot_passing_along_a_wall_is_not_blocked_by_it():
    wall = Box(np.array([2.0, 0.45]), np.array([2.0, 0.1]))  # a long wall 0.35 m to the left
    assert not line_blocked(np.zeros(2), np.array([5.0, 0.0]), [wall], R)


def test_a_robot_standing_inside_the_margin_of_a_wall_still_gets_a_guide_point_ahead():
    # intersection-aerial-13's north-east corner, a firefly (r 0.3) 0.38 m from the arm's wall
    # face (inside radius + clearance, 0.4) with its goal in the east arm: its way goes down
    # past the corner. Judged by the full margin, every cell between it and the way was blocked
    # and the guide point came out one cell away (measured in a fleet: it stood there 15 s).
    walls = [
        Box(np.array([4.75, 1.55]), np.array([3.25, 0.05])),  # y face 1.5, x from 1.5
        Box(np.array([1.55, 4.8]), np.array([0.05, 3.2])),
    ]  # x face 1.5, y from 1.6
    r = 0.3
    p, goal = np.array([1.12, 1.92]), np.array([4.6, 1.0])
    q = guide_point(p, goal, walls, r)
    assert q is not None and np.hypot(*(q - p)) > 0.5, q
    assert q[1] < 1.5  # down out of the north arm, toward where the way east begins
    assert min(w.signed_distance(q) for w in walls) >= r


def test_round_a_corner_the_guide_point_is_a_metre_along_the_way_not_a_cell_ahead():
    # intersection-aerial-13's south-east corner, a neo (r 0.4) on the margin's arc round it,
    # its goal up the east arm: the farthest node visible in a straight line was 0.14 m ahead.
    walls = [
        Box(np.array([4.75, -1.55]), np.array([3.25, 0.05])),
        Box(np.array([1.55, -4.8]), np.array([0.05, 3.2])),
    ]
    r = 0.4
    p, goal = np.array([0.98, -1.23]), np.array([7.6, 0.0])
    q = guide_point(p, goal, walls, r)
    assert q is not None and np.hypot(*(q - p)) > 0.8, q
    assert q[0] > 1.5  # past the corner, into the arm
    assert min(w.signed_distance(q) for w in walls) >= r + GuideConfig().clearance_m - 0.05
    near = guide_point(p, goal, walls, r, GuideConfig(min_ahead_m=0.0))
    assert np.hypot(*(near - p)) < 0.5  # the visible node alone: what it was


def test_an_enclosed_robot_gets_no_guide():
    walls = [
        Box(np.array([0.0, 1.0]), np.array([1.2, 0.1])),
        Box(np.array([0.0, -1.0]), np.array([1.2, 0.1])),
        Box(np.array([1.0, 0.0]), np.array([0.1, 1.2])),
        Box(np.array([-1.0, 0.0]), np.array([0.1, 1.2])),
    ]
    assert guide_point(np.zeros(2), np.array([5.0, 0.0]), walls, R) is None


def _track(p0, v, t0: float, t1: float, radius_m: float = 0.3, v_before=None, t_switch=None):
    """A neighbour's track: states every 0.1 s from t0 to t1 moving at ``v`` (m/s), or at
    ``v_before`` until ``t_switch``."""
    tr, p = None, np.asarray(p0, float)
    for t in np.arange(t0, t1 + 1e-9, 0.1):
        vel = np.asarray(v_before if t_switch is not None and t < t_switch else v, float)
        st = State(stamp=float(t), p=p.copy(), v=vel, a=np.zeros(2), size=np.array([radius_m]))
        if tr is None:
            tr = Track(st, TrackerConfig())
        else:
            tr.add(st)
        p = p + 0.1 * vel
    return tr


def test_standing_discs_are_the_neighbours_slow_through_their_last_second():
    parked = _track([1.0, 2.0], [0.01, 0.0], 0.0, 1.4, radius_m=0.4)
    moving = _track([3.0, 0.0], [0.5, 0.0], 0.0, 1.4)
    stopped_just_now = _track([0.0, 3.0], [0.0, 0.0], 0.0, 1.4, v_before=[0.6, 0.0], t_switch=0.9)
    just_seen = _track([0.0, -3.0], [0.0, 0.0], 0.9, 1.4)  # standing, but only for 0.5 s
    discs = standing_discs([parked, moving, stopped_just_now, just_seen])
    assert len(discs) == 1
    assert discs[0].radius == pytest.approx(0.4)
    assert discs[0].centre == pytest.approx(parked.newest_state()[1])
    # Slow, but not slower than the threshold:
    assert standing_discs([parked], GuideConfig(standing_mps=0.005)) == []


def test_a_standing_neighbour_on_the_line_beside_a_wall_is_rounded_on_the_free_side():
    # The map alone (a wall on the robot's left) leaves the line clear, so there is no guide;
    # with the neighbour standing on the line, the way is round its free (right) side.
    wall = Box(np.array([-1.6, 3.0]), np.array([0.05, 4.0]))  # x = -1.55 .. -1.65
    p, goal = np.array([-1.0, 3.0]), np.array([0.0, 7.6])
    assert guide_point(p, goal, [wall], 0.4) is None
    parked = _track([-0.7, 4.6], [0.0, 0.0], 0.0, 1.5)
    discs = standing_discs([parked])
    q = guide_point(p, goal, [wall, *discs], 0.4)
    assert q is not None
    u = goal - p
    # Right of the line, not into the wall:
    assert u[0] * (q[1] - p[1]) - u[1] * (q[0] - p[0]) < -0.3
    assert discs[0].signed_distance(q) >= 0.4 + GuideConfig().clearance_m - 1e-9


SCENES = {
    "wall across the line": [Box(np.array([2.0, 0.0]), np.array([0.15, 0.6]))],
    "box across the line": [Box(np.array([2.0, 0.0]), np.array([0.4, 0.4]))],
    "long wall, off centre": [Box(np.array([2.5, 0.3]), np.array([0.1, 1.5]))],
    "two boxes": [
        Box(np.array([1.8, 0.5]), np.array([0.3, 0.3])),
        Box(np.array([3.2, -0.5]), np.array([0.3, 0.3])),
    ],
    "circle": [Circle(np.array([2.0, 0.0]), 0.6)],
}
GOAL = np.array([5.0, 0.0])


def _run(order: int, obstacles: list, use_guide: bool, seconds: float = 20.0):
    """Planner + ideal integrator from the origin to GOAL, as the runtime drives it: corridor
    regions along the last plan, and the guide point (when there is one) as the only waypoint."""
    cfg = PlannerConfig(**MODELS[order]).updated(
        safety={"mode": "samples" if order == 2 else "hull"}
    )
    planner = Planner(cfg)
    queue = WaypointQueue([Waypoint(p=GOAL)], tol_m=0.1)
    p, v, a = np.zeros(2), np.zeros(2), np.zeros(2)
    t, clearance = 0.0, np.inf
    for _ in range(int(seconds / PERIOD)):
        times = sample_times(t, cfg)
        pts = (
            evaluate(planner.last, times)
            if planner.last is not None
            else np.tile(p, (len(times), 1))
        )
        regions = prepare_regions(times, pts, obstacles, t, cfg)
        queue.advance(p, v)
        wps = queue.remaining()
        via = guide_point(p, wps[0].p, obstacles, cfg.radius_m) if use_guide else None
        if via is not None:
            wps = [Waypoint(p=via)]
        res = planner.plan(t, p, v, a, wps, regions, [], static_times=times)
        executed = evaluate(res.traj, t + np.linspace(0.0, PERIOD, 9))
        clearance = min(
            clearance,
            min(float(o.signed_distance_many(executed).min()) for o in obstacles) - cfg.radius_m,
        )
        t += PERIOD
        p, v, a = (evaluate(res.traj, t, r) for r in range(3))
        if np.hypot(*(p - GOAL)) < 0.1 and np.hypot(*v) < 0.05:
            break
    return p, t, clearance


@pytest.mark.parametrize("order", [2, 4])
@pytest.mark.parametrize("scene", sorted(SCENES))
def test_a_goal_behind_obstacles_is_reached_with_the_guide(order, scene):
    p, t, clearance = _run(order, SCENES[scene], use_guide=True)
    assert np.hypot(*(p - GOAL)) < 0.1, f"stuck at {p} after {t:.1f} s"
    assert clearance > 0.0


def test_without_the_guide_the_planner_waits_in_front_of_a_wall():
    # Why the guide exists: the local planner alone, pulled straight at the goal, stops facing a
    # wall square across its way (if this ever reaches, measure whether the guide is still needed).
    p, t, _ = _run(2, SCENES["wall across the line"], use_guide=False, seconds=10.0)
    assert p[0] < 1.7 and abs(p[1]) < 0.3  # still in front of the wall's face (x = 1.85)


def test_the_stall_trigger_engages_after_standing_still_and_holds_until_released():
    st = StallTrigger(speed_mps=0.1, after_s=1.0)
    assert not st.update(0.0, 0.5, at_goal=False)
    assert not st.update(0.5, 0.05, at_goal=False)  # slow since 0.5
    assert not st.update(1.4, 0.05, at_goal=False)
    assert st.update(1.5, 0.05, at_goal=False)  # 1 s slow: engaged
    assert st.update(2.0, 0.8, at_goal=False)  # moving again does not disengage by itself
    st.release()
    assert not st.update(2.1, 0.05, at_goal=False)
    assert not st.update(3.0, 0.05, at_goal=False)
    assert st.update(3.1, 0.05, at_goal=False)


def test_the_stall_trigger_never_engages_at_the_goal_or_when_moving():
    st = StallTrigger(speed_mps=0.1, after_s=1.0)
    for k in range(100):
        assert not st.update(0.1 * k, 0.0, at_goal=True)
    st2 = StallTrigger(speed_mps=0.1, after_s=1.0)
    for k in range(100):  # slow moments shorter than after_s, in between fast ones
        assert not st2.update(0.1 * k, 0.05 if k % 5 else 0.5, at_goal=False)


def test_the_stall_trigger_engages_when_a_moving_robot_comes_no_closer():
    # Pushed about in a crowd: never slow, but no nearer its waypoint for 2 s.
    st = StallTrigger(speed_mps=0.1, after_s=1.0, progress_after_s=2.0, gain_m=0.25)
    goal = (5.0, 0.0)
    for k in range(20):  # 1.9 s of sideways wandering at 0.5 m/s, 5 m from the goal
        assert not st.update(0.1 * k, 0.5, False, goal, 5.0 + 0.05 * math.sin(k))
    assert st.update(2.0, 0.5, False, goal, 5.0)


def test_the_stall_trigger_progress_rule_restarts_on_gains_and_new_targets():
    st = StallTrigger(speed_mps=0.1, after_s=1.0, progress_after_s=2.0, gain_m=0.25)
    for k in range(100):  # steady approach at 0.3 m/s: a 0.25 m gain every < 1 s
        assert not st.update(0.1 * k, 0.3, False, (9.0, 0.0), 9.0 - 0.03 * k)
    st2 = StallTrigger(speed_mps=0.1, after_s=1.0, progress_after_s=2.0, gain_m=0.25)
    assert not st2.update(0.0, 0.5, False, (1.0, 0.0), 3.0)
    assert not st2.update(1.9, 0.5, False, (1.0, 0.0), 3.0)
    assert not st2.update(2.0, 0.5, False, (2.0, 0.0), 3.0)  # the next waypoint: a new start
    assert not st2.update(3.9, 0.5, False, (2.0, 0.0), 3.0)
    assert st2.update(4.0, 0.5, False, (2.0, 0.0), 3.0)
    st2.release()
    assert not st2.update(4.1, 0.5, False, (2.0, 0.0), 3.0)
    assert not st2.update(5.0, 0.5, True, (2.0, 0.0), 3.0)  # at the goal: never
