"""The one plan step a robot runs each cycle: waypoint advance, stall trigger, guide, plan.

The agent runtime and ``bench-crowd`` both drive a robot through ``PlanStep``, so the bench the
planner is tuned with runs the code the fleet runs. Pure: no threads, no I/O. The runtime calls
``guide`` from its preparation thread (the guide's grid search is too slow for every 40 ms
cycle) and ``cycle`` from its feedback thread; the bench calls both in turn.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from drho_agent.planning.config import PlannerConfig
from drho_agent.planning.guide import StallTrigger, guide_point, standing_discs
from drho_agent.planning.planner import Planner, WaypointQueue
from protocol import Waypoint
from protocol.geometry import signed_distance

# Stalled: slower than this fraction of the robot's top speed (0.022-0.15 m/s by model).
STALL_SPEED_FRACTION = 0.1
# A waypoint farther than this from the robot is refused: no run of a local planner gets there.
MAX_GOAL_RANGE_M = 1000.0
# What a cycle's plan did, for Diag (docs/planner.md, "Modes").
MODES = ("free", "guided", "yielding", "roundabout", "holding", "fallback")


def mode_of(fallback: str, guided: bool, roundabout: bool) -> str:
    """The planner's mode in one cycle: holding (parked at the goal), fallback (the QP gave no
    plan: the previous one or a brake), yielding, guided (aiming at the guide point), roundabout
    (pulled round a crowd), else free."""
    if fallback == "hold":
        return "holding"
    if fallback in ("previous", "brake"):
        return "fallback"
    if fallback == "yield":
        return "yielding"
    if guided:
        return "guided"
    return "roundabout" if roundabout else "free"


def goal_refusal(
    waypoints: Sequence[Waypoint], p, shapes: Sequence = (), max_range_m: float = MAX_GOAL_RANGE_M
) -> str | None:
    """Why a new goal cannot be planned to, or None: a waypoint out of range of the robot at
    ``p`` (m), or one inside a shape of its local map (``shapes``). Only what the robot knows
    counts: a goal inside an obstacle it has not seen yet is found out on the way."""
    p = np.asarray(p, float)
    for i, wp in enumerate(waypoints):
        q = np.asarray(wp.p, float)
        d = float(np.hypot(*(q - p)))
        if d > max_range_m:
            return f"waypoint {i} is {d:.0f} m away (at most {max_range_m:g} m)"
        for s in shapes:
            if signed_distance(s, q) < 0.0:
                return f"waypoint {i} ({q[0]:.2f}, {q[1]:.2f}) lies inside a mapped obstacle"
    return None


class PlanStep:
    """One robot's planner with its waypoints, stall trigger and guide point."""

    def __init__(
        self,
        cfg: PlannerConfig,
        waypoints: Sequence[Waypoint] = (),
        goal_tol_m: float | None = None,
    ) -> None:
        self.cfg = cfg
        self.planner = Planner(cfg)
        tol = cfg.goal_tol_m if goal_tol_m is None else goal_tol_m
        self.waypoints = WaypointQueue(list(waypoints), tol_m=tol)
        self.stall = StallTrigger(
            STALL_SPEED_FRACTION * cfg.v_max_mps, cfg.guide.after_s, cfg.guide.progress_s
        )
        # (sim s it was computed, guide point or None); replaced whole, so another thread may
        # read it while the guide runs.
        self.via: tuple[float, np.ndarray | None] = (-1e9, None)

    @property
    def last(self):
        """The newest plan (a ``Trajectory``), or None before the first."""
        return self.planner.last

    def set_goal(self, waypoints: Sequence[Waypoint]) -> None:
        """Replace the whole waypoint list: the guide point and the stall were for the old one."""
        self.waypoints.replace(list(waypoints))
        self.via = (-1e9, None)
        self.stall.release()

    def guide(self, t_s: float, p, query: Callable[..., list], neighbours: Sequence) -> None:
        """While the stall trigger is engaged, the guide point toward the next waypoint round
        the map shapes ``query(p, radius_m)`` returns and the standing ``neighbours``; none
        releases the trigger (the straight line is clear again). The map is not asked
        otherwise: this runs every cycle in bench-crowd."""
        if not (self.cfg.guide.enabled and self.stall.engaged):
            return
        wps = self.waypoints.remaining()
        if not wps:
            return
        shapes = list(query(p, self.cfg.guide.window_m * 1.5))
        shapes += standing_discs(neighbours, self.cfg.guide)
        via = guide_point(p, wps[0].p, shapes, self.cfg.radius_m, self.cfg.guide)
        if via is None:
            self.stall.release()
        self.via = (float(t_s), via)

    def advance(self, t_s: float, p, v) -> bool:
        """Advance the waypoints past those reached and update the stall trigger with this
        state; returns whether the guide is engaged."""
        self.waypoints.advance(p, v)
        wps = self.waypoints.remaining()
        target = wps[0].p if wps else None
        dist = float(np.hypot(*(np.asarray(target) - p))) if wps else None
        return self.stall.update(
            t_s, float(np.hypot(*v)), self.waypoints.at_final(p) or not wps, target, dist
        )

    def targets(self, t_s: float) -> list[Waypoint]:
        """What this cycle plans for: the remaining waypoints, or a fresh guide point in their
        place while the guide is engaged."""
        wps = self.waypoints.remaining()
        t_via, via = self.via
        if (
            self.stall.engaged
            and wps
            and via is not None
            and t_s - t_via <= self.cfg.guide.max_age_s
        ):
            return [Waypoint(p=via)]
        return wps

    def cycle(self, t_s: float, p, v, a, tracks: Sequence, static=None, previous=None):
        """One cycle from the robot's state (m, m/s, m/s^2 at ``t_s``): advance, targets, plan.

        ``static``: the preparation phase's ``(times, regions)`` along the last plan, or a
        function returning them, called once the targets are set (the runtime waits there for
        a region rebuild it asked for); None before the first."""
        self.advance(t_s, p, v)
        wps = self.targets(t_s)
        guided = self.guided_by(wps)
        if callable(static):
            static = static()
        times, regions = static if static is not None else (None, None)
        result = self.planner.plan(
            t_s, p, v, a, wps, regions, tracks, static_times=times, previous=previous
        )
        result.mode = mode_of(result.fallback, guided, result.roundabout)
        result.guide_point = self.via[1] if guided else None
        result.stall = (
            self.stall.engaged,
            self.stall.slow_for_s(t_s),
            self.stall.no_progress_for_s(t_s),
        )
        return result

    def guided_by(self, targets: list[Waypoint]) -> bool:
        """Whether ``targets`` (what ``targets`` returned) is the guide point."""
        via = self.via[1]
        return bool(via is not None and len(targets) == 1 and np.array_equal(targets[0].p, via))
