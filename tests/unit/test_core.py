"""AgentCore: the state a plan started ahead of its latency starts from."""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.core import AgentCore, state_ahead
from protocol import Trajectory, evaluate
from protocol.scenario import load_scenario


def test_the_state_ahead_moves_along_the_plan_keeping_the_tracking_error():
    plan = Trajectory(
        stamp=0.0, t0=0.0, dt_knot=1.0, degree=2, ctrl=[[0, 0], [0, 0], [1, 0], [3, 1], [6, 3]]
    )
    err = np.array([0.03, -0.02])
    t, lead = 1.2, 0.3
    p, v, a = evaluate(plan, t) + err, evaluate(plan, t, 1), evaluate(plan, t, 2)
    t1, p1, v1, a1 = state_ahead(t, p, v, a, plan, lead)
    assert t1 == pytest.approx(1.5)
    np.testing.assert_allclose(p1, evaluate(plan, 1.5) + err, atol=1e-12)
    np.testing.assert_allclose(v1, evaluate(plan, 1.5, 1), atol=1e-12)
    np.testing.assert_allclose(a1, evaluate(plan, 1.5, 2), atol=1e-12)
    # No plan yet: constant acceleration.
    _, p2, v2, _ = state_ahead(0.0, [0, 0], [1, 0], [0, 2], None, 0.5)
    np.testing.assert_allclose(p2, [0.5, 0.25])
    np.testing.assert_allclose(v2, [1.0, 1.0])


@pytest.mark.parametrize("lead_s", [0.0, 0.04, 0.2])
def test_a_plan_made_ahead_of_its_latency_starts_where_the_robot_will_be(lead_s):
    from drho_agent.planning.config import planner_config_for

    robot = load_scenario("empty-swap-2").robots[0]
    core = AgentCore(robot, planner_config_for(robot))
    p, v, a = np.asarray(robot.start_xy, float), np.zeros(2), np.zeros(2)
    prev = None
    for k in range(40):  # under way, following its own plans with a small tracking error
        t = 0.04 * k
        if prev is not None:
            p = evaluate(prev, t) + np.array([0.004, -0.003])
            v, a = evaluate(prev, t, 1), evaluate(prev, t, 2)
        before = prev
        res = core.plan(t, p, v, a, [], previous=prev, lead_s=lead_s)
        prev = res.traj
    assert res.fallback == "none" and np.hypot(*v) > 0.3
    assert res.traj.stamp == pytest.approx(t) and res.traj.t0 == pytest.approx(t + lead_s)
    # Where following the plan before takes the robot by the time the new one takes effect:
    _, p_then, v_then, _ = state_ahead(t, p, v, a, before, lead_s)
    np.testing.assert_allclose(evaluate(res.traj, t + lead_s), p_then, atol=1e-5)
    np.testing.assert_allclose(evaluate(res.traj, t + lead_s, 1), v_then, atol=1e-4)
