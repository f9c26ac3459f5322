"""Headless closed loop: planner + ideal integrator (the robot follows its plan exactly).

No processes, no network: the map is built from the true obstacles (every obstacle within range
of the sample point is a candidate, as the local map would give), and neighbours are known only
through the anonymous States they broadcast, fed through a ``Tracker``.
"""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.planning.planner import Planner, PlannerConfig, WaypointQueue, sample_times
from drho_agent.planning.regions import build_static_regions
from drho_agent.tracking.association import Tracker
from protocol import State, Waypoint, evaluate
from protocol.geometry import Box

PERIOD = 0.04
MODELS = {
    2: dict(order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0),
    4: dict(
        order=4, radius_m=0.3, v_max_mps=1.5, a_max_mps2=2.5, j_max_mps3=8.0, sensing_range_m=5.0
    ),
}


def static_regions(planner: Planner, t: float, p: np.ndarray, obstacles: list):
    cfg = planner.cfg
    times = sample_times(t, cfg)
    pts = evaluate(planner.last, times) if planner.last is not None else np.tile(p, (len(times), 1))
    near = [
        o
        for o in obstacles
        if np.min(np.hypot(*(pts - o.centre).T)) - o.bounding_radius < cfg.sensing_range_m
    ]
    return times, build_static_regions(
        pts, [near] * len(times), cfg.sensing_range_m, cfg.safety.max_obstacles, times_s=times
    )


@pytest.mark.parametrize("order,safety", [(2, "samples"), (4, "hull")])
def test_reaches_a_goal_behind_a_wall_without_touching_it(order, safety):
    cfg = PlannerConfig(**MODELS[order]).updated(safety={"mode": safety})
    wall = Box([2.5, 0.6], [0.1, 1.2])  # spans y in [-0.6, 1.8]; the straight line is blocked
    goal = np.array([5.0, -0.9])
    assert wall.signed_distance(np.array([2.5, -0.54])) < 0  # the line start->goal hits it
    planner = Planner(cfg)
    queue = WaypointQueue([Waypoint(p=goal)], tol_m=0.1)
    p, v, a = np.zeros(2), np.zeros(2), np.zeros(2)
    t = 0.0
    clearance = np.inf
    fallbacks = {}
    for _ in range(int(25.0 / PERIOD)):
        times, regions = static_regions(planner, t, p, [wall])
        res = planner.plan(t, p, v, a, queue, regions, [], static_times=times)
        fallbacks[res.fallback] = fallbacks.get(res.fallback, 0) + 1
        executed = evaluate(res.traj, t + np.linspace(0.0, PERIOD, 9))
        clearance = min(clearance, float(wall.signed_distance_many(executed).min()))
        t += PERIOD
        p, v, a = (evaluate(res.traj, t, r) for r in range(3))
        if np.hypot(*(p - goal)) < 0.05 and np.hypot(*v) < 0.05:
            break
    assert np.hypot(*(p - goal)) < 0.1, f"stuck at {p} after {t:.1f} s ({fallbacks})"
    assert clearance >= cfg.radius_m - 1e-3, f"came within {clearance:.3f} m of the wall"
    assert fallbacks.get("brake", 0) == 0


@pytest.mark.parametrize("order,offset", [(2, 0.0), (4, 0.05)])
def test_two_planners_swapping_head_on_do_not_collide(order, offset):
    cfg = PlannerConfig(**MODELS[order])
    starts = [np.array([0.0, 0.0]), np.array([4.0, offset])]
    goals = [starts[1].copy(), starts[0].copy()]
    robots = [
        dict(
            planner=Planner(cfg),
            queue=WaypointQueue([Waypoint(p=g)], tol_m=0.1),
            tracker=Tracker(),
            p=s.copy(),
            v=np.zeros(2),
            a=np.zeros(2),
        )
        for s, g in zip(starts, goals, strict=True)
    ]
    size = np.array([cfg.radius_m])
    t = 0.0
    closest = np.inf
    for _ in range(int(20.0 / PERIOD)):
        states = [
            State(stamp=t, p=r["p"].copy(), v=r["v"].copy(), a=r["a"].copy(), size=size)
            for r in robots
        ]
        trajs = []
        for i, r in enumerate(robots):
            r["tracker"].update([states[1 - i]], t)  # each hears only the other's State
            times, regions = static_regions(r["planner"], t, r["p"], [])
            res = r["planner"].plan(
                t,
                r["p"],
                r["v"],
                r["a"],
                r["queue"],
                regions,
                r["tracker"].tracks,
                static_times=times,
            )
            trajs.append(res.traj)
        dense = t + np.linspace(0.0, PERIOD, 9)
        gap = np.linalg.norm(evaluate(trajs[0], dense) - evaluate(trajs[1], dense), axis=1)
        closest = min(closest, float(gap.min()))
        t += PERIOD
        for r, traj in zip(robots, trajs, strict=True):
            r["p"], r["v"], r["a"] = (evaluate(traj, t, k) for k in range(3))
        if all(np.hypot(*(r["p"] - g)) < 0.1 for r, g in zip(robots, goals, strict=True)):
            break
    assert closest >= 2 * cfg.radius_m - 1e-3, f"centres came within {closest:.3f} m"
    for r, g in zip(robots, goals, strict=True):
        assert np.hypot(*(r["p"] - g)) < 0.15, f"a robot did not get through: {r['p']}"


@pytest.mark.parametrize("stay_step_s,overshoots", [(0.0, True), (0.5, False)])
def test_holding_the_goal_after_the_arrival_keeps_a_fast_approach_from_overshooting(
    stay_step_s, overshoots
):
    # A disc 8 m from rest to rest along the x axis with an unpadded arrival estimate
    # (eta_slack 1): with the goal only at the estimated arrival and the horizon end it runs
    # past the goal tolerance and comes back (measured: 0.11 m past a 0.1 m tolerance); with the
    # goal again every 0.5 s after the arrival it stops on it.
    cfg = PlannerConfig(**MODELS[2]).updated(arrival={"eta_slack": 1.0, "stay_step_s": stay_step_s})
    planner = Planner(cfg)
    goal = np.array([4.0, 0.0])
    queue = WaypointQueue([Waypoint(p=goal)], tol_m=0.1)
    p, v, a = np.array([-4.0, 0.0]), np.zeros(2), np.zeros(2)
    t, furthest, arrived = 0.0, -np.inf, None
    for _ in range(int(14.0 / PERIOD)):
        res = planner.plan(t, p, v, a, queue, None, [])
        t += PERIOD
        p, v, a = (evaluate(res.traj, t, r) for r in range(3))
        furthest = max(furthest, float(p[0]))
        if arrived is None and np.hypot(*(p - goal)) < 0.1:
            arrived = t
    assert arrived is not None and arrived < 11.0
    assert np.hypot(*(p - goal)) < 0.02 and np.hypot(*v) < 0.02
    assert (furthest > goal[0] + 0.1) == overshoots, furthest
