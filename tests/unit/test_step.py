"""The one plan step: the agent runtime's feedback cycle and bench-crowd plan alike."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drho_agent.bench.crowd import run_crowd
from drho_agent.inbox import Stamped
from drho_agent.planning.config import planner_config_for
from drho_agent.planning.step import PlanStep, goal_refusal
from drho_agent.runtime import AgentRuntime, RuntimeOptions
from protocol import Keys, Odom, Trajectory, Waypoint, decode, evaluate
from protocol.scenario import load_scenario


class _Capture:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def put(self, payload: bytes) -> None:
        self.sent.append(payload)


@pytest.mark.parametrize("scenario", ["circle-4", "empty-swap-2"])
def test_runtime_cycle_and_bench_crowd_plan_the_same_trajectories(scenario):
    sc = load_scenario(scenario)
    robot = sc.robots[0]
    seen = []  # robot 0's cycles in the bench: (t, state, states heard, plan)

    def on_plan(i, t, heard, result):
        if i == 0:
            seen.append((t, heard, result.traj))

    run_crowd(sc, duration_s=3.0, on_plan=on_plan)
    assert len(seen) > 50

    # The same inputs through the runtime's feedback cycle: the robot's state is where its own
    # previous plan put it (the bench's ideal tracking), the neighbours' states as heard.
    rt = AgentRuntime(
        None,
        Keys("step-test"),
        robot,
        planner_config_for(robot),
        RuntimeOptions(regions_wait_s=0.0),
    )
    rt._pubs = {k: _Capture() for k in ("traj", "state", "diag", "regions", "goal_ack")}
    prev = None
    for k, (t, heard, want) in enumerate(seen):
        if prev is None:
            p, v, a = np.asarray(robot.start_xy, float), np.zeros(2), np.zeros(2)
        else:
            p, v, a = (evaluate(prev, t, d) for d in (0, 1, 2))
        for s in heard:
            rt.inbox.push_state(s)
        odom = Stamped(Odom(stamp=t, p=p, v=v, a=a, yaw=0.0, yaw_rate=0.0), time.perf_counter(), k)
        rt._cycle(odom)
        got = decode(Trajectory, rt._pubs["traj"].sent[-1])
        assert got.stamp == pytest.approx(want.stamp)
        np.testing.assert_allclose(got.ctrl, want.ctrl, atol=1e-9, err_msg=f"cycle {k}")
        prev = want
    assert rt.cycles == len(seen)


def test_a_new_goal_resets_the_guide_and_the_stall():
    sc = load_scenario("empty-swap-2")
    robot = sc.robots[0]
    step = PlanStep(planner_config_for(robot), robot.waypoints, robot.goal_tol_m)
    p, v = np.asarray(robot.start_xy, float), np.zeros(2)
    for t in np.arange(0.0, 1.2, 0.04):
        step.advance(float(t), p, v)  # standing still off the goal: the stall engages
    assert step.stall.engaged
    step.via = (1.2, np.array([9.0, 9.0]))
    assert np.allclose(step.targets(1.2)[0].p, [9.0, 9.0])  # the guide point, while fresh
    assert not np.allclose(step.targets(1.2 + 1.0)[0].p, [9.0, 9.0])  # stale: the waypoints
    goal = Waypoint(p=p + np.array([1.0, 0.0]))
    step.set_goal([goal])
    assert not step.stall.engaged and step.via[1] is None
    assert np.allclose(step.targets(1.3)[0].p, goal.p)


def test_goals_out_of_range_or_inside_a_mapped_obstacle_are_refused():
    from protocol.geometry import Box

    here = np.zeros(2)
    wall = Box([3.0, 0.0], [0.5, 2.0])
    assert goal_refusal([Waypoint(p=np.array([5.0, 0.0]))], here, [wall]) is None
    inside = goal_refusal(
        [Waypoint(p=np.array([1.0, 0.0])), Waypoint(p=np.array([3.2, 0.5]))], here, [wall]
    )
    assert inside.startswith("waypoint 1 (3.20, 0.50) lies inside a mapped obstacle")
    far = goal_refusal([Waypoint(p=np.array([0.0, 2500.0]))], here)
    assert far == "waypoint 0 is 2500 m away (at most 1000 m)"


def test_each_cycle_says_its_mode_and_a_guided_one_its_guide_point():
    from drho_agent.planning.step import mode_of

    assert mode_of("hold", True, True) == "holding"
    assert mode_of("brake", True, False) == "fallback"
    assert mode_of("previous", False, False) == "fallback"
    assert mode_of("yield", True, False) == "yielding"
    assert mode_of("none", True, True) == "guided"
    assert mode_of("knots", False, True) == "roundabout"
    assert mode_of("none", False, False) == "free"
    sc = load_scenario("empty-swap-2")
    robot = sc.robots[0]
    step = PlanStep(planner_config_for(robot), robot.waypoints, robot.goal_tol_m)
    p, v, a = np.asarray(robot.start_xy, float), np.zeros(2), np.zeros(2)
    res = step.cycle(0.0, p, v, a, [])
    assert res.mode == "free" and res.guide_point is None and res.stall[0] is False
    for t in np.arange(0.04, 1.3, 0.04):
        step.advance(float(t), p, v)  # standing still: the stall trigger engages
    step.via = (1.3, p + np.array([0.0, 1.0]))
    res = step.cycle(1.3, p, v, a, [])
    assert res.mode == "guided" and np.allclose(res.guide_point, p + [0.0, 1.0])
    engaged, slow_s, _ = res.stall
    assert engaged and slow_s >= 1.0
