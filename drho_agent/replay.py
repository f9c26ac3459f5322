"""Re-run one robot's planner on what it heard, cycle by cycle (``drho-agent replay``).

The agent's two threads interleave freely, so a recording of its inputs alone does not say what
each phase saw. Each feedback cycle's ``Diag`` names the neighbour states it took (by the CRC-32
of their payloads) and the preparation build whose regions it used; each build's ``PrepTrace``
names the scan it mapped, the poses it placed it with, the plan it followed and the cycle whose
neighbour tracks it read. ``Replay`` steps an ``AgentCore`` through the same sequence, so on a
recording of the same code and planner config it plans the same trajectories; with another
config it answers "what would this robot have done".

Pure: it is handed decoded messages (``ReplayInputs``) and returns per-cycle comparisons.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drho_agent.core import AgentCore, frozen_tracks
from drho_agent.perception.pose_history import PoseHistory
from protocol import Diag, Goal, GoalAck, Odom, PrepTrace, Scan, State, Trajectory, evaluate

# Samples per second of horizon at which two plans are compared.
COMPARE_HZ = 50.0


class ReplayError(ValueError):
    """The recording lacks what a replay needs (no cycles of the robot, no trace)."""


@dataclass
class ReplayInputs:
    """One robot's recorded messages, decoded. ``states``: every ``fleet/state`` payload's
    message by the CRC-32 of the payload."""

    odoms: list[Odom]
    scans: list[Scan]
    diags: list[Diag]
    preps: list[PrepTrace]
    trajs: list[Trajectory]
    states: dict[int, State]
    goals: list[Goal] = field(default_factory=list)
    acks: list[GoalAck] = field(default_factory=list)


@dataclass
class CycleDiff:
    """One replayed cycle against the recorded one. ``diff_m``: the largest distance between
    the two plans over the replayed plan's horizon (None: no recorded plan to compare)."""

    cycle: int
    stamp: float
    diff_m: float | None
    fallback: str
    recorded_fallback: str
    missing_states: int

    def as_dict(self) -> dict:
        return {
            "cycle": self.cycle,
            "stamp": round(self.stamp, 6),
            "diff_m": self.diff_m,
            "fallback": self.fallback,
            "recorded_fallback": self.recorded_fallback,
            "missing_states": self.missing_states,
        }


def plan_difference_m(a: Trajectory, b: Trajectory, t_from_s: float) -> float:
    """Largest distance (m) between plans ``a`` and ``b`` from ``t_from_s`` to ``a``'s end."""
    t_end = max(a.t_end, t_from_s)
    n = max(2, int(math.ceil((t_end - t_from_s) * COMPARE_HZ)) + 1)
    t = np.linspace(t_from_s, t_end, n)
    return float(np.max(np.hypot(*(evaluate(a, t) - evaluate(b, t)).T)))


class Replay:
    """Replays ``inputs`` through a fresh ``AgentCore(robot, cfg)``."""

    def __init__(self, robot, cfg, inputs: ReplayInputs, perception_method=None) -> None:
        if not inputs.diags:
            raise ReplayError(f"no plan cycles of {robot.name} in the recording")
        if any(d.prep_seq >= 0 for d in inputs.diags) and not inputs.preps:
            raise ReplayError(
                f"the recording has no preparation trace (robot/{robot.name}/prep) for "
                f"{robot.name}: it was made by an agent too old to be replayed"
            )
        self.core = AgentCore(robot, cfg, perception_method)
        self.inputs = inputs
        self.config_matches = all(p.config_crc == self.core.config_crc for p in inputs.preps)
        self._odoms = {float(o.stamp): o for o in inputs.odoms}
        self._odom_order = sorted(self._odoms)
        self._odom_next = 0
        self._scans = {float(s.stamp): s for s in inputs.scans}
        self._recorded = {}
        for tr in inputs.trajs:  # the cycle's plan is the first one of its stamp (a brake follows)
            self._recorded.setdefault(float(tr.stamp), tr)
        self._goals = {g.id: g for g in inputs.goals}
        self._acks: dict[float, list[GoalAck]] = {}
        for ack in inputs.acks:
            self._acks.setdefault(float(ack.stamp), []).append(ack)
        self.poses = PoseHistory()
        self.plans: dict[float, Trajectory] = {}  # replayed plans by t0
        self.statics: dict[int, tuple] = {}
        self.neighbours: dict[int, tuple] = {-1: ()}
        self.missing_scans = 0
        self.scans_mapped = 0

    def _poses_until(self, t_s: float) -> None:
        while self._odom_next < len(self._odom_order) and (
            self._odom_order[self._odom_next] <= t_s + 1e-12
        ):
            o = self._odoms[self._odom_order[self._odom_next]]
            self.poses.add(o.stamp, o.p, o.yaw)
            self._odom_next += 1

    def _build(self, trace: PrepTrace) -> None:
        odom = self._odoms.get(float(trace.stamp))
        if odom is None:
            return
        nb = self.neighbours.get(trace.neighbours_cycle, ())
        if trace.scan_stamp >= 0.0:
            scan = self._scans.get(float(trace.scan_stamp))
            if scan is None:
                self.missing_scans += 1
            else:
                self._poses_until(trace.pose_stamp)
                self.core.map_scan(scan, self.poses.copy(), nb, odom.p)
                self.scans_mapped += 1
        plan = self.plans.get(float(trace.plan_t0)) if trace.plan_t0 >= 0.0 else None
        self.statics[trace.seq] = self.core.prepare(
            float(trace.stamp), odom.p, float(trace.t_next), plan, nb
        )

    def _run_ready(self, tracked_cycle: int) -> None:
        """Run, in order, the builds whose inputs exist once cycle ``tracked_cycle`` has taken
        its states: the neighbours they read and the plan they followed. (A build reads the
        neighbours when it starts and the plan after mapping its scan, so a cycle may have
        finished in between.)"""
        while self._i_prep < len(self._preps):
            trace = self._preps[self._i_prep]
            if trace.neighbours_cycle > tracked_cycle or (
                trace.plan_t0 >= 0.0 and float(trace.plan_t0) not in self.plans
            ):
                return
            self._build(trace)
            self._i_prep += 1

    def _answer_goals(self, t_s: float, p) -> None:
        """Goals the recorded agent answered in the cycle at ``t_s``, answered the same way."""
        for ack in self._acks.get(t_s, ()):
            if ack.id == 0 or ack.id in self.core._answers:
                continue
            goal = self._goals.get(ack.id)
            if goal is None:  # the goal itself went unrecorded: its accepted waypoints will do
                if ack.accepted:
                    self.core.set_goal(ack.id, ack.waypoints)
                continue
            self.core.answer_goal(goal, p)

    def run(
        self,
        t_from_s: float = -math.inf,
        t_to_s: float = math.inf,
        on_cycle: Callable[[CycleDiff, object], None] | None = None,
    ) -> list[CycleDiff]:
        """Replay every cycle up to ``t_to_s``; compare those from ``t_from_s`` on. ``on_cycle``
        gets each compared cycle's difference and the planner's result."""
        diags = sorted(self.inputs.diags, key=lambda d: d.cycle)
        self._preps = sorted(self.inputs.preps, key=lambda p: p.seq)
        self._i_prep = 0
        out: list[CycleDiff] = []
        previous: Trajectory | None = None
        for diag in diags:
            t = float(diag.stamp)
            if t > t_to_s + 1e-9:
                break
            c = diag.cycle
            self._run_ready(c - 1)
            odom = self._odoms.get(t)
            if odom is None:
                continue
            self._poses_until(t)
            states = [self.inputs.states.get(int(x)) for x in diag.states_crc]
            missing = sum(s is None for s in states)
            tracks = self.core.track([s for s in states if s is not None], t)
            self.neighbours[c] = frozen_tracks(tracks)
            self.neighbours.pop(c - 8, None)
            self._run_ready(c)  # builds that ran while this cycle planned
            self._answer_goals(t, odom.p)
            static = self.statics.get(diag.prep_seq)
            result = self.core.plan(
                t, odom.p, odom.v, odom.a, tracks, static, previous, lead_s=diag.lead_s
            )
            previous = result.traj
            self.plans[float(result.traj.t0)] = result.traj
            for seq in [s for s in self.statics if s < diag.prep_seq - 8]:
                del self.statics[seq]
            if t < t_from_s - 1e-9:
                continue
            recorded = self._recorded.get(t)
            diff = CycleDiff(
                cycle=c,
                stamp=t,
                diff_m=None if recorded is None else plan_difference_m(result.traj, recorded, t),
                fallback=result.fallback,
                recorded_fallback=diag.fallback,
                missing_states=missing,
            )
            out.append(diff)
            if on_cycle is not None:
                on_cycle(diff, result)
        return out


def summary(robot: str, diffs: list[CycleDiff], total_cycles: int) -> dict:
    """The replay's JSON: ``{robot, cycles, compared, max_position_diff_m, per_cycle}``."""
    compared = [d for d in diffs if d.diff_m is not None]
    return {
        "robot": robot,
        "cycles": total_cycles,
        "compared": len(compared),
        "max_position_diff_m": max((d.diff_m for d in compared), default=None),
        "per_cycle": [d.as_dict() for d in diffs],
    }
