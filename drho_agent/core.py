"""One robot's perception, tracking and planning state, stepped by its two phases.

``AgentCore`` is what the agent's two real-time-iteration threads run, minus the threads and
the network: the runtime (``drho_agent.runtime``) drives it from Zenoh, ``drho-agent replay``
from a recording. Pure: no threads, no I/O, no clocks but the sim times it is given.

- ``prepare`` (the preparation phase): map a scan if there is one, then build the static safe
  regions along the last plan for the next cycle's sample times, and run the guide.
- ``track`` and ``plan`` (the feedback phase): take the neighbours' states into the tracker,
  answer a new goal, and plan from the robot's state.
"""

from __future__ import annotations

import copy
import zlib
from dataclasses import dataclass, field

import numpy as np

from drho_agent.perception.local_map import LocalMap
from drho_agent.perception.pose_history import PoseHistory
from drho_agent.perception.scan import PerceptionParams, update_map
from drho_agent.planning.planner import prepare_regions, sample_times
from drho_agent.planning.step import PlanStep, goal_refusal
from drho_agent.tracking.association import Tracker, ensure_fitted
from protocol import Debug, Goal, Scan, Trajectory, evaluate
from protocol.geometry import to_message
from protocol.messages import MAX_DEBUG_SHAPES

# Goal ids whose answers are kept, to answer a re-sent goal the same way.
MAX_ANSWERS = 64


def config_crc(cfg) -> int:
    """CRC-32 of a planner config's text: a replay tells whether it plans with the same one."""
    return zlib.crc32(repr(cfg).encode())


def frozen_tracks(tracks) -> tuple:
    """Copies of the tracker's tracks that its later updates leave alone: the preparation phase
    reads the neighbours while the next feedback cycle adds states to the live ones. Fitted
    first, all at once: the planner would fit them anyway, and perception, which predicts each
    copy on its own, would otherwise fit each copy one by one."""
    ensure_fitted(tracks)
    out = []
    for tr in tracks:
        c = copy.copy(tr)
        c._buf = tr._buf[: tr._n].copy()
        c._predictor = copy.copy(tr._predictor)
        out.append(c)
    return tuple(out)


@dataclass
class GoalAnswer:
    """The answer to one goal: whether it is planned to now, and why not."""

    id: int
    accepted: bool
    reason: str
    logged: bool = field(default=False)  # False: a new refusal the caller may log


class AgentCore:
    """A robot's local map, tracker, plan step and active goal."""

    def __init__(self, robot, cfg, perception_method: str | None = None) -> None:
        self.robot = robot
        self.cfg = cfg
        self.perception_method = perception_method
        self.local_map = LocalMap()
        self.perception_params = PerceptionParams()
        self.tracker = Tracker()
        self.step = PlanStep(cfg, robot.waypoints, robot.goal_tol_m)
        # The goal planned to (id, waypoints; id 0: the scenario's) and the answers given.
        self.active_goal: tuple[int, tuple] = (0, tuple(robot.waypoints))
        self._answers: dict[int, tuple[bool, str]] = {}
        # The map's shapes for the goal check, replaced whole by ``prepare``.
        self.map_shapes: tuple = ()
        self.config_crc = config_crc(cfg)

    # -- preparation ------------------------------------------------------------------------
    def map_scan(self, scan: Scan, poses: PoseHistory, neighbours, robot_xy) -> None:
        """Put one scan into the local map (poses: the odometry history to place it with)."""
        kwargs = {"method": self.perception_method} if self.perception_method else {}
        update_map(
            self.local_map, scan, poses, neighbours, robot_xy, self.perception_params, **kwargs
        )
        self.map_shapes = tuple(self.local_map.obstacles())

    def prepare(
        self, t_odom_s: float, robot_xy, t_next_s: float, plan: Trajectory | None, neighbours
    ) -> tuple:
        """The static regions ``(times, regions)`` along ``plan`` (at ``robot_xy`` before the
        first) for the cycle at ``t_next_s``; runs the guide from the robot at ``t_odom_s``."""
        cfg = self.cfg
        times = sample_times(t_next_s, cfg)
        if plan is not None:
            points = evaluate(plan, times)
        else:
            points = np.tile(np.asarray(robot_xy, float), (len(times), 1))
        centre = points.mean(axis=0)
        reach = float(np.max(np.linalg.norm(points - centre, axis=1)))
        candidates = self.local_map.query(centre, reach + cfg.sensing_range_m)
        regions = prepare_regions(times, points, candidates, t_next_s, cfg)
        self.step.guide(float(t_odom_s), robot_xy, self.local_map.query, neighbours)
        return times, regions

    # -- feedback ---------------------------------------------------------------------------
    def track(self, states, t_s: float) -> list:
        """Take the neighbours' states heard since the last cycle; returns the tracks."""
        self.tracker.update(states, t_s)
        return self.tracker.tracks

    def answer_goal(self, goal: Goal, p) -> GoalAnswer:
        """Plan to ``goal`` unless it is refused. A re-sent goal gets its first answer again
        and is not re-applied over a newer one."""
        if goal.id and goal.id in self._answers:
            accepted, reason = self._answers[goal.id]
            return GoalAnswer(goal.id, accepted, reason, logged=True)
        reason = goal_refusal(goal.waypoints, p, self.map_shapes) or ""
        accepted = not reason
        if accepted:
            self.set_goal(goal.id, goal.waypoints)
        if goal.id:
            self._answers[goal.id] = (accepted, reason)
            while len(self._answers) > MAX_ANSWERS:
                self._answers.pop(next(iter(self._answers)))
        return GoalAnswer(goal.id, accepted, reason)

    def set_goal(self, goal_id: int, waypoints) -> None:
        self.step.set_goal(waypoints)
        self.active_goal = (goal_id, tuple(waypoints))

    def plan(self, t_s: float, p, v, a, tracks, static=None, previous=None, lead_s: float = 0.0):
        """One plan from the robot's state (m, m/s, m/s^2 at ``t_s``); see ``PlanStep.cycle``.

        ``lead_s`` > 0: the plan starts that much later, from the state the robot will be in
        then (``state_ahead``), so that a plan applied late still starts where the robot is. It
        keeps ``t_s`` as its stamp, the odometry it answers."""
        if lead_s <= 0.0:
            return self.step.cycle(t_s, p, v, a, tracks, static=static, previous=previous)
        t1, p1, v1, a1 = state_ahead(t_s, p, v, a, previous, lead_s)
        result = self.step.cycle(t1, p1, v1, a1, tracks, static=static, previous=previous)
        result.traj.stamp = float(t_s)
        return result


def state_ahead(t_s: float, p, v, a, plan: Trajectory | None, lead_s: float) -> tuple:
    """``(t, p, v, a)`` of the robot ``lead_s`` after ``t_s``: its state moved on along ``plan``,
    the one it is following (it keeps its tracking error), or at constant acceleration without
    one."""
    p, v, a = (np.asarray(x, float).reshape(2) for x in (p, v, a))
    t1 = t_s + lead_s
    if plan is None:
        return t1, p + v * lead_s + 0.5 * a * lead_s * lead_s, v + a * lead_s, a
    t = np.array([t_s, t1])
    dp, dv, da = (np.diff(evaluate(plan, t, d), axis=0)[0] for d in (0, 1, 2))
    return t1, p + dp, v + dv, a + da


def plan_t0(plan: Trajectory | None) -> float:
    """A plan's start time for a trace (-1: no plan)."""
    return -1.0 if plan is None else float(plan.t0)


def region_fields(result) -> dict:
    """The ``Regions`` fields that carry a plan result's regions (see ``protocol.Regions``)."""
    from drho_agent.planning.regions import RegionSet

    counts, rows, src = RegionSet.from_regions(result.regions).packed()
    return {
        "region_t": np.asarray(result.region_times, float)[: len(counts)],
        "region_counts": counts,
        "region_ab": rows.astype(np.float32),
        "region_src": src.astype(np.uint8),
    }


def mode_fields(result) -> dict:
    """The ``Diag`` fields that say what the planner did (``PlanStep.cycle`` sets them)."""
    engaged, slow_s, no_progress_s = result.stall
    via = result.guide_point
    return {
        "mode": result.mode,
        "guide_p": np.zeros((0, 2)) if via is None else np.asarray(via, float).reshape(1, 2),
        "stall_engaged": bool(engaged),
        "slow_s": float(slow_s),
        "no_progress_s": float(no_progress_s),
    }


def debug_message(stamp_s: float, cycle: int, shapes, neighbours, times_s, robot_xy) -> Debug:
    """A ``Debug`` of what the robot at ``robot_xy`` plans around at ``stamp_s``: the local
    map's ``shapes`` (the ``MAX_DEBUG_SHAPES`` nearest if there are more) and the predicted
    centres of the ``neighbours`` (tracks) at ``times_s``."""
    from drho_agent.tracking.association import predict_centres

    shapes = list(shapes)
    if len(shapes) > MAX_DEBUG_SHAPES:
        here = np.asarray(robot_xy, float).reshape(2)
        dist = [float(np.hypot(*(np.asarray(s.centre, float) - here))) for s in shapes]
        shapes = [shapes[i] for i in np.argsort(dist)[:MAX_DEBUG_SHAPES]]
    t = np.asarray(times_s, float).reshape(-1)
    neighbours = list(neighbours)
    if neighbours and t.size:
        centres = predict_centres(neighbours, t).reshape(-1, 2)
        radii = np.array([float(nb.radius_m) for nb in neighbours])
    else:
        centres, radii, t = np.zeros((0, 2)), np.zeros(0), t[:0]
    return Debug(
        stamp=float(stamp_s),
        cycle=int(cycle),
        obstacles=tuple(to_message(s) for s in shapes),
        pred_t=t,
        pred_p=centres,
        pred_r=radii,
    )
