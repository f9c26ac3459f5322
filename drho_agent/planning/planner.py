"""One plan cycle, orchestrated (pure: no threads, no I/O; DESIGN.md §5 steps 4-8).

``Planner.plan`` runs the feedback phase: align the static regions (built by the preparation
phase along the last plan) with this cycle's sample times, predict every neighbour track at them
(held where it would first touch this robot: ``hold_at_contact``), contract the regions, turn
the waypoints into equalities and goal terms, build the QP and solve it with PIQP. It always
returns a trajectory:

1. the QP solved -> ``fallback="none"``; if its plan still goes more than ``yield_intrusion_m``
   inside the neighbour rows within ``yield_horizon_s`` (it cannot keep its share of some gap),
   a QP of the same kind that aims to come to rest, with the neighbour rows around the current
   position (``Planner._yield``) -> ``"yield"``;
2. hull mode only: else the paper's form (regions and limits at the samples) -> ``"samples"``;
   the hull rows of consecutive segments can be jointly infeasible for a fast robot on a bend
   while the sampled problem is not, and the sampled plan keeps the limits where the relaxed one
   below does not;
3. else the same problem with dynamic limits only at the knots (the paper's relaxed re-solve;
   regions at the samples) -> ``"knots"``;
4. else the previous plan, if it still covers ``now + prev_margin_s``, starts near the current
   state and keeps out of this cycle's regions (a new neighbour may stand on it); it is
   time-parameterised, so reusing it as is *is* the time shift -> ``"previous"``;
5. else a braking trajectory within the limits -> ``"brake"``.

The paper states "apply the previous solution, then re-solve relaxed"; in a receding horizon both
can happen in one cycle, and a relaxed plan from the current state and the latest regions is better
information than the previous plan, so it is tried first.

Sample times are on an absolute grid ``t_k = ceil(t/tau)*tau + k*tau``, ``k = 0..K``, so regions
that the preparation thread builds for the next cycle line up with the cycle that uses them.

No end time given for a waypoint: the arrival time is estimated from distance, current speed
towards it and the limits (a trapezoidal speed profile: the paper's Newton's-law rule), re-estimated
every cycle; goals beyond the horizon are replaced by the point on the way to them that the profile
reaches at the horizon end (a well-scaled pull instead of ``Q_final * (distance)^2``).

Units: m, s, m/s, m/s^2, m/s^3.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, fields

import numpy as np

from drho_agent.planning.bspline import SplineSpec, gram, sample_matrix
from drho_agent.planning.qp import PlanProblem, QPBuildError, build_qp, limit_reach
from drho_agent.planning.regions import (
    SRC_NEIGHBOUR,
    Region,
    RegionSet,
    brake_starts,
    build_corridor_regions,
    build_static_regions,
    contract,
    hold_at_contact,
    range_regions,
)
from drho_agent.planning.roundabout import roundabout_direction
from drho_agent.planning.solver import QPSolver
from drho_agent.tracking.association import predict_centres
from drho_agent.tracking.robot_size import Footprint
from protocol import Trajectory, evaluate


@dataclass(frozen=True)
class PlannerConfig:
    """Planner parameters; ``from_model`` fills the robot-specific ones from a ModelSpec."""

    order: int = 2
    radius_m: float = 0.2
    v_max_mps: float = 1.0
    a_max_mps2: float = 2.0
    j_max_mps3: float | None = None
    horizon_s: float = 4.0
    segment_s: float = 1.0
    tau_s: float = 0.1
    safety: str = "samples"  # "samples" (the paper) | "hull" (continuous-time safe)
    hull_samples: int = 1  # hull mode: map regions of this many samples per segment (0 = all)
    # Hull mode's dynamic limits: at the samples (every dyn_stride-th), or "hull" (on the
    # derivative control points: limits everywhere, but with 1 s knot spans a jerk-limited robot
    # then cannot brake within a second: measured, a firefly at 1.36 m/s ran its plan into a
    # robot standing 1.4 m ahead; with the limits at the samples it slowed to 0.6 m/s).
    hull_dyn: str = "samples"
    # Static regions: "corridor" (seeded by the last plan over each segment in hull mode, over
    # each sample and the next two in samples mode) or "point" (the paper: around each sample).
    regions: str = "corridor"
    sensing_range_m: float = 3.5
    # 2: per-axis box limits (paper); 4: octagon inside the norm limit; 8: 16-gon (98 % of the
    # limit along every direction instead of 92 %, twice the limit rows). Octagon: with the
    # 16-gon, headless circle-16 took 18.6 s instead of 13.4 and two robots touched (every
    # robot of it heads along a face normal of the 16-gon, so all arrive in the middle at once;
    # the octagon's mix of faces and vertices staggers them).
    limit_dirs: int = 4
    # Turn the octagon each cycle so that one of its vertices (where it touches the norm limit)
    # points at the plan's next target: a fixed octagon lets a robot heading along one of its
    # face normals (0, 45, 90, 135 deg) reach only cos(22.5 deg) = 92 % of v_max and a_max. Off:
    # in crowds it gained nothing measurable (headless, random-swap-10 seeds 0-5: mean makespan
    # 12.65 s vs 12.91, mean arrival 9.59 vs 9.41; circle-8 16.9 vs 19.4 s; circle-16 left 2 of
    # 16 short in the scenario's time, against 21.6 s), and near a vertex any sideways speed
    # costs forward speed faster than on a face.
    limit_align: bool = False
    dyn_stride: int = 2  # dynamic limits at every 2nd sample (0.2 s): half the rows
    w_lower: float = 0.05  # Q_{n-1}
    w_upper: float = 0.5  # Q_n
    w_final: float = 10.0
    w_end_vel: float = 2.0
    w_obs: float = 1.0
    obs_kp: float = 10.0  # 1/m
    obs_rho_m: float = 0.1
    max_region_obstacles: int = 16
    map_margin_m: float = 0.05  # kept from map obstacles beyond the radius (perception error)
    # Neighbour contraction (measured on circle-8/16, cross-8, empty-swap-2 in lockstep; the
    # paper's settings 0 / 0.05 / 1.0 / hard collided in all three crossing scenes): a tilt of
    # every row breaks head-on symmetry (both robots veer left), a 0.1 m margin covers prediction
    # error, each robot closes half the free gap (reciprocal, BVC-style) and neighbour rows are
    # soft (exact penalty). Rows only within neighbour_horizon_s: the paper contracts every region
    # of the horizon by the predicted neighbours, but a polynomial fitted to a neighbour's past
    # states and extrapolated 2-4 s is wrong in a crowd where everyone reacts, and its rows block
    # ways that will be free (headless circle-16, ideal tracking: makespan 30.3 s with rows over
    # all 4 s and tilt 0.2; 26.8 s with 1.5 s; 17.9 s with 2 s and tilt 0.5). 2 s is over twice
    # the longest stop of any model (firefly: v/a + a/j = 0.9 s), so a plan within its rows for
    # 2 s can always still stop short of what the next cycle's rows show.
    neighbour_tilt_rad: float = 0.5
    neighbour_horizon_s: float = 2.0  # <= 0: rows over the whole horizon (the paper)
    # (from_model shortens it for fast 2nd-order models: the disc's is 1.5 s, see there)
    # The tilt only toward neighbours closing in faster than this (head-on and crossing, where
    # symmetry needs breaking): tilted rows against a slow robot crossing ahead kept a firefly
    # beside it, at its speed, for ~20 s in 3 of 3 default runs (arrival 43-59 s); gated, 22-27 s
    # in 3 of 4 and 43 s once, and fleet circle-16 took 20.9 s (19.4-21.8 ungated; headless
    # 21.9 vs 17.9).
    tilt_min_closing_mps: float = 0.1
    neighbour_margin_m: float = 0.1  # added to each neighbour's footprint: prediction error
    jerk_margin_factor: float = 1.0  # jerk-limited robots add this x |v| a_max / j_max (m)
    neighbour_share: float = 0.5  # fraction of the free gap to a neighbour this robot may close
    neighbour_slack_w: float = 1000.0  # > 0: neighbour rows soft with this weight (see qp.py)
    share_by_speed: bool = True  # split the gap by closing speed (see gap_shares), else evenly
    map_slack_w: float = 10000.0  # > 0: map rows soft too, weighing more (see qp._slack_layout)
    # A plan more than yield_intrusion_m inside its neighbour rows within yield_horizon_s (it
    # cannot keep its share of some gap) is re-planned to come to rest instead of pressing on
    # to the goal (see Planner.plan); 0: off.
    yield_intrusion_m: float = 0.05
    yield_horizon_s: float = 1.0
    # Hold each neighbour's prediction where it would first touch this robot's reference point
    # (regions.hold_at_contact) instead of extrapolating it through the robot: the neighbour plans
    # too, and keeps its share of the gap. Extrapolated through, a fast robot's prediction pushed
    # slow ones ahead of it (in intersection-aerial-13 robots were driven down the wrong arms),
    # and crowds circled: headless, circle-16 took 14.0 s instead of 21.6 (min separation 0.069 m
    # against 0.094), circle-8 12.8 vs 19.4, cross-8 18.4 vs 23.8, random-swap-10 seeds 0-2
    # 11.0-11.4 vs 11.9-13.5, intersection-aerial-13 9 of 13 reached vs 5. False: the paper.
    hold_at_contact: bool = True
    # Rows against each neighbour swept back along its predicted path to where it would be had
    # it braked at this deceleration (regions.brake_starts: the fleet's largest, the firefly's),
    # over the first neighbour_brake_window_s of the horizon (about a disc's stop from 1 m/s);
    # 0: against the prediction alone (the paper). The prediction extrapolates past states, and
    # a neighbour that brakes lags it: in a circle-16 fleet two discs on converging paths, each
    # passing behind the other's predicted place, met by 0.7 mm. Fleets of circle-16 with it:
    # 14.1, 16.4, 14.6 s, min clearance 0.093, 0.111, 0.078 m; without, the same day: 15.6,
    # 17.5 s, 0.068, 0.084 m (benches: 16.4 and 17.9 s, 0.000 and -0.001 m). It costs time
    # where robots follow or cross closely: headless cross-8 19.1 s (17.4), circle-16 14.6 s
    # (13.0), intersection-aerial-13 10 of 13 (12); random-swap-10 and circle-8 no slower. A 2 s
    # window cost far more (headless circle-16 22.3 s), 1 s more outside circle-16 (circle-8
    # 15.0 s against 11.4, both with a 0.02 m margin); the margin cut to 0.02 m gained time in
    # circles but left intersection-aerial-13 6 of 13.
    neighbour_brake_mps2: float = 2.5
    neighbour_brake_window_s: float = 0.5
    # Roundabouts (planning.roundabout): when at least roundabout_min_conflicts neighbours
    # would come within roundabout_clear_m of this robot's straight run to its next waypoint
    # within roundabout_horizon_s, the plan is pulled (a soft goal of roundabout_weight,
    # roundabout_lead_s ahead at top speed) along the clockwise tangent of a ring around their
    # meeting point, with room for all of them roundabout_gap_m apart; not within
    # roundabout_min_dist_m of the waypoint. Headless, with the first 0.3 m count, against
    # none: the twelve layouts of bench-crowd --jitter 0.03, mean makespan circle-16 13.5 s
    # against 14.6, circle-8 11.2 against 11.8, cross-8 18.4 against 19.6; exact starts:
    # circle-8 10.9 against 14.3, circle-32-r4 19.0 against 21.2, cross-8 17.5 against 19.5,
    # intersection-aerial-13 32.4 against 45.6, random-swap-10 9.6 against 9.8,
    # unstructured-7 51.3 against 49.8; the free and turtlebot-intersection scenes unchanged.
    # Off for diff-drive and jerk-limited robots (from_model): in use, the disc scenes only.
    # Fleets: circle-16 13.4 and 13.6 s with the first 0.3 m count, 13.1 s with 2 m (the last
    # bench before roundabouts: 14.1); eleven fleets with 2 m: 11.7-13.4 s, mean 12.5 (the
    # jittered layouts' spread). False: none (the paper).
    # roundabout_clear_m 2 m rather than the first 0.3: a neighbour counts while its run comes
    # anywhere near this one's, so the whole crowd keeps the pull until it leaves the ring (with
    # 0.3, robots bent off their straight runs stopped counting the others and cut across the
    # middle). Headless circle-16 over twelve --jitter 0.03 layouts: 12.60 s mean against 13.50;
    # the cost, random-swap-10 seeds 0-5: 11.41 s against 10.70. README, "A crowd-wide count".
    roundabout: bool = True
    roundabout_horizon_s: float = 3.0
    roundabout_clear_m: float = 2.0
    roundabout_gap_m: float = 0.4
    roundabout_min_conflicts: int = 2
    roundabout_lead_s: float = 1.0
    roundabout_weight: float = 10.0
    roundabout_min_dist_m: float = 1.0
    # Parked (see Planner.plan): at rest on the final waypoint, its last plan a hold there, and
    # no neighbour predicted within park_clearance_m over the horizon: the plan is that hold
    # again, without a QP. The QP's own plan there is the hold (nothing pulls elsewhere and every
    # row leaves the point inside), so the result differs by at most the tolerances; a parked
    # robot's cycle then costs its prediction alone. In the default scene robots stand at their
    # goals for ~40 % of the run. False: the QP every cycle (the paper).
    park: bool = True
    park_tol_m: float = 0.01
    park_speed_mps: float = 0.01
    park_clearance_m: float = 0.2
    goal_tol_m: float = 0.1
    # Aim at a guide point around mapped obstacles instead of the next waypoint while the straight
    # line to it is blocked (planning.guide; the runtime's preparation thread computes it).
    guide: bool = True
    # Arrival-time estimate = trapezoid time * eta_slack. With the goal only at the estimated
    # arrival and at the horizon end, an estimate the plan can just meet runs past the goal (a
    # lone disc, 8 m: 0.11 m past its 0.1 m tolerance with 1.0); the goal again every
    # goal_stay_step_s after the arrival makes staying there part of the cost, and then the
    # estimate can be tighter. Headless, against 1.25 and the goal twice: 1.1 with 0.5 s gave
    # makespan / mean arrival circle-16 13.0 / 12.0 s (13.4 / 12.5), at two rotations of it
    # 16.0 / 13.4 (16.0 / 13.5) and 15.4 / 13.8 (15.8 / 14.0), circle-8 12.9 / 12.2 (13.2 /
    # 12.7), cross-8 17.4 / 17.0 (17.8 / 17.4), random-swap-10 seeds 0-1 11.0 / 7.8 and
    # 10.8 / 7.9 (11.3 / 8.2, 11.0 / 8.4), the same minimum separations; the lone disc stays
    # inside its tolerance at 9.4 s (9.6). 1.0 was faster alone (8.8 s with w_final 100 and
    # the 16-gon) but closed gaps to 0.03 m in circle-16 and took longer there.
    eta_slack: float = 1.1
    goal_stay_step_s: float = 0.5  # 0: the goal at the arrival and the horizon end only
    # Estimates under the limit polygon along the way (qp.limit_reach: cos(22.5 deg) of the
    # limits on an octagon face) instead of the norm limits. Off: it is the truer estimate and
    # faster alone, but with eta_slack 1.0 it made circle-16 slower (15.3 s against 13.4).
    eta_by_direction: bool = False
    min_lead_s: float = 0.3  # timed waypoints closer than this in time are treated as untimed
    prev_margin_s: float = 1.0
    prev_tol_m: float = 0.15
    prev_tol_mps: float = 0.3
    guard_s: float = 0.25
    pad_to: int = 1  # QP inequality rows padded to a multiple of this (1: re-setup on change)
    precond_iter: int = 0  # PIQP's Ruiz equilibration passes per setup/update

    def __post_init__(self) -> None:
        if self.order < 1 or self.order > 7:
            raise ValueError(f"order: expected 1..7, got {self.order}")
        if self.safety not in ("samples", "hull"):
            raise ValueError(f"safety: expected 'samples' or 'hull', got {self.safety!r}")
        if self.regions not in ("corridor", "point"):
            raise ValueError(f"regions: expected 'corridor' or 'point', got {self.regions!r}")
        if self.hull_dyn not in ("samples", "hull"):
            raise ValueError(f"hull_dyn: expected 'samples' or 'hull', got {self.hull_dyn!r}")
        if not 0.0 <= self.goal_stay_step_s < math.inf:
            raise ValueError(f"goal_stay_step_s: expected >= 0, got {self.goal_stay_step_s}")
        if self.limit_dirs not in (2, 4, 8):
            raise ValueError(f"limit_dirs: expected 2, 4 or 8, got {self.limit_dirs}")
        n_seg = self.horizon_s / self.segment_s
        if self.segment_s <= 0 or abs(n_seg - round(n_seg)) > 1e-9 or round(n_seg) < 1:
            raise ValueError("horizon_s must be a positive multiple of segment_s")
        for name in ("roundabout_horizon_s", "roundabout_lead_s"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")
        for name in ("roundabout_clear_m", "roundabout_gap_m", "roundabout_weight",
                     "roundabout_min_dist_m"):
            if not 0.0 <= getattr(self, name) < math.inf:
                raise ValueError(f"{name}: expected >= 0, got {getattr(self, name)}")
        if self.roundabout_min_conflicts < 1:
            raise ValueError("roundabout_min_conflicts: expected >= 1, got "
                             f"{self.roundabout_min_conflicts}")
        for name in ("radius_m", "v_max_mps", "a_max_mps2", "tau_s", "sensing_range_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: expected > 0, got {getattr(self, name)}")

    @classmethod
    def from_model(cls, model=None, **overrides) -> PlannerConfig:
        """From a ``drho_world.models.ModelSpec`` (or anything with its field names) + overrides.

        Reads ``order, radius_m, v_max_mps, a_max_mps2, j_max_mps3, goal_tol_m`` and the LiDAR
        range (``lidar.range_max_m``) as the sensing range.
        """
        kw: dict = {}
        if model is not None:
            for name in ("order", "radius_m", "v_max_mps", "a_max_mps2", "j_max_mps3",
                         "goal_tol_m"):
                if hasattr(model, name):
                    kw[name] = getattr(model, name)
            lidar = getattr(model, "lidar", None)
            if lidar is not None and hasattr(lidar, "range_max_m"):
                kw["sensing_range_m"] = float(lidar.range_max_m)
        known = {f.name for f in fields(cls)}
        fig = {**kw, **{k: v for k, v in overrides.items() if k in known}}  # the robot's figures
        if fig.get("order", 2) < 3:
            kw["j_max_mps3"] = None
            # Rows over the time to cover 1.5 m at top speed, but at least three of its own
            # stops (v/a) and at most the default 2 s: the disc (1 m/s, stops in 0.5 s) then
            # gets 1.5 s, the turtlebots (0.22-0.26 m/s) keep 2. 2 s of a neighbour's
            # extrapolated past is 2 m of its way at 1 m/s, and rows that far out held discs off
            # ways that cleared. Headless, the disc scenes with 1.5 s against 2: circle-16 12.8 s
            # against 16.0 (four jittered starts of it: mean 14.8 against 15.6), cross-8 18.8
            # against 20.3, random-swap-10 9.8 against 10.9, circle-8 12.1 against 12.4,
            # circle-32-r4 19.4 against 23.6, with as much room or more. The turtlebots gained
            # nothing from 1.5 s (intersection-10 42.4 s against 40.4, unstructured-7 51.3
            # against 49.8, free-10 and free-dense-10 within 0.3 s); the jerk-limited robots keep
            # 2 s (with 1.5, two touched in intersection-aerial-13).
            v_top = fig.get("v_max_mps", cls.v_max_mps)
            a_top = fig.get("a_max_mps2", cls.a_max_mps2)
            kw["neighbour_horizon_s"] = min(cls.neighbour_horizon_s,
                                            max(3.0 * v_top / a_top, 1.5 / v_top))
            if getattr(model, "kind", None) == "diff":
                # No roundabout pull for diff-drive robots: the turtlebots gained nothing from
                # it and lost in places. Headless, free-dense-10 seed 2 took 30.2 s against
                # 26.3, unstructured-7 51.3 against 49.8, intersection-10 and free-10 the
                # same; in the bench of 391e1f0 a free-dense-10 fleet (seed 2) left one short
                # in its 60 s. (A guess at why: at 0.22 m/s, 1 s of pull is 0.22 m, which a
                # diff-drive robot meets by turning in place.)
                kw["roundabout"] = False
        else:
            # Measured (lockstep, default and unstructured-firefly scenes): jerk-limited aerial
            # robots stalled or grazed obstacles with map rows at the samples only, and were clean
            # with each segment's control points in its region (continuous-time safe). For the
            # agile 2nd-order robots the hull's tighter rows left less room to evade neighbours
            # (circle-8, cross-8 collided in hull mode, not in samples mode).
            kw["safety"] = "hull"
            # Half the tilt: tilted rows make a crowd circulate (each pair passes on its right),
            # and in intersection-aerial-13 that was a vortex holding the crowd in the junction
            # for 15-20 s (fitted there, as the disc's horizon was fitted to the disc). Headless,
            # six starts jittered by +-3 cm reached 13, 12, 8, 11, 13, 12 of 13 in the 35 s with
            # 0.25 rad, against 8, 7, 9, 5, 10, 8 with 0.5; no tilt touched (-0.14 m), 0.8 was
            # worse still. (The exact starts, one draw of that spread: 4 against 12.)
            kw["neighbour_tilt_rad"] = 0.25
            # No roundabout pull: headless it sped intersection-aerial-13 up (32.4 s against
            # 45.6), but its first fleet run had two robots touch (2.6 mm), where the fleets
            # without it kept 0.05 m (and did again: 35.2 s, 0.054 m). Why is not yet known;
            # these robots' margins and tilt were fitted without the pull.
            kw["roundabout"] = False
        kw.update({k: v for k, v in overrides.items() if k in known})
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"unknown planner parameters: {sorted(unknown)}")
        return cls(**kw)

    @property
    def spec(self) -> SplineSpec:
        return SplineSpec(self.order + 1, int(round(self.horizon_s / self.segment_s)),
                          self.segment_s)

    @property
    def limits(self) -> tuple:
        """Limits of derivatives 1, 2, ...: velocity, acceleration, and jerk for n >= 3."""
        lims = (self.v_max_mps, self.a_max_mps2)
        return lims + ((self.j_max_mps3,) if self.order >= 3 else ())

    @property
    def n_init(self) -> int:
        """Orders fixed by the current state: up to n-1, and at most p, v, a (all we have)."""
        return min(self.order, 3)


def sample_times(t_now_s: float, cfg: PlannerConfig) -> np.ndarray:
    """Absolute sample grid ``ceil(t/tau)*tau + k*tau``, ``k = 0..horizon/tau`` (s)."""
    tau = cfg.tau_s
    first = math.ceil(t_now_s / tau - 1e-9) * tau
    k = int(round(cfg.horizon_s / tau))
    return first + tau * np.arange(k + 1)


# ---- waypoints -----------------------------------------------------------------------------

class WaypointQueue:
    """The current waypoint list and which one is next. ``advance(p, v)`` moves past every
    waypoint reached within ``tol_m``, past an intermediate one the robot went by within
    ``pass_radius_m`` and is now moving away from, and past an intermediate one within
    ``ahead_radius_m`` that the robot is already beyond along the leg to the next waypoint; the
    final waypoint stays (the robot holds it).

    Why the last two rules: an untimed intermediate waypoint is a soft goal that the plan trades
    against the next one, so at speed the robot cuts the corner by a few tenths of a metre; with
    only the tolerance it then turned back for the missed point and orbited it (measured: a firefly
    circled 0.25-0.5 m off its second waypoint for 45 s). The pass radius alone did not hold when
    the corner is sharp: the firefly of unstructured-firefly, turning ~100 deg at 1.3 m/s, cut
    its second waypoint by 0.6 m and then orbited it 0.6-0.9 m off for 50 s, every point of the
    orbit beyond the waypoint along the next leg."""

    def __init__(self, waypoints: Sequence = (), tol_m: float = 0.1,
                 pass_radius_m: float | None = None, ahead_radius_m: float = 1.0) -> None:
        self.tol_m = float(tol_m)
        self.pass_radius_m = 3.0 * self.tol_m if pass_radius_m is None else float(pass_radius_m)
        self.ahead_radius_m = float(ahead_radius_m)
        self._wps: list = list(waypoints)
        self.index = 0

    def replace(self, waypoints: Sequence) -> None:
        self._wps = list(waypoints)
        self.index = 0

    def advance(self, p, v=None) -> int:
        """Skip reached (or passed) waypoints; returns the index of the current one."""
        p = np.asarray(p, float).reshape(2)
        v = None if v is None else np.asarray(v, float).reshape(2)
        while self.index < len(self._wps) - 1:
            this = np.asarray(self._wps[self.index].p, float)
            off = this - p
            dist = float(np.hypot(*off))
            passed = (v is not None and dist <= self.pass_radius_m and float(v @ off) < 0.0)
            if not passed and dist <= self.ahead_radius_m:
                leg = np.asarray(self._wps[self.index + 1].p, float) - this
                passed = float(leg @ off) < 0.0  # p - this has a positive part along the leg
            if dist <= self.tol_m or passed:
                self.index += 1
            else:
                break
        return self.index

    def remaining(self) -> list:
        return self._wps[self.index:]

    @property
    def reached_final(self) -> bool:
        return bool(self._wps) and self.index == len(self._wps) - 1

    def at_final(self, p) -> bool:
        """At the final waypoint: it is the current one and ``p`` is within the tolerance."""
        if not self.reached_final:
            return False
        off = np.asarray(self._wps[-1].p, float) - np.asarray(p, float).reshape(2)
        return float(np.hypot(*off)) <= self.tol_m

    def __len__(self) -> int:
        return len(self._wps) - self.index


def speed_change_time(dv_mps: float, a_mps2: float, cfg: PlannerConfig) -> float:
    """Time to change speed by ``dv_mps`` at ``a_mps2``, s: plus ``a/j_max`` when jerk is limited
    (order >= 3), the acceleration's own ramp up and down."""
    if dv_mps <= 1e-9:
        return 0.0
    jerk_t = a_mps2 / cfg.j_max_mps3 if (cfg.order >= 3 and cfg.j_max_mps3) else 0.0
    return dv_mps / a_mps2 + jerk_t


def _held_goal(out: GoalTerms, point, t_first: float, t_end: float, cfg: PlannerConfig,
               stay: bool = True, at_end: bool = True) -> None:
    """``point`` as a goal at ``t_first``, again every ``goal_stay_step_s`` after (``stay``), and
    at the horizon end ``t_end`` (``at_end``): staying there is part of the cost."""
    out.goals.append((t_first, point, cfg.w_final))
    step = cfg.goal_stay_step_s
    if stay and step > 0:
        t_g = t_first + step
        while t_g < t_end - 1e-9:
            out.goals.append((t_g, point, cfg.w_final))
            t_g += step
    if at_end:
        out.goals.append((t_end, point, cfg.w_final))


def arrival_time(dist_m: float, v_toward_mps: float, cfg: PlannerConfig,
                 v_final_mps: float = 0.0, reach: float = 1.0) -> float:
    """Time to cover ``dist_m`` and arrive at ``v_final_mps`` within the limits, s.

    The paper's Newton's-law estimate made consistent with the limits: a trapezoidal speed
    profile (accelerate at ``a_max`` to at most ``v_max``, cruise, brake), each change of
    acceleration taking ``a_max/j_max`` longer when jerk is limited (order >= 3). Already too fast
    to stop in time: the stop, plus coming back over the overshoot. Times ``eta_slack`` for what
    the smoothness cost takes away. ``reach``: the fraction of the limits the per-direction limit
    rows leave along the way (``qp.limit_reach``).
    """
    d = max(0.0, float(dist_m))
    vm, am = cfg.v_max_mps * reach, cfg.a_max_mps2 * reach
    u0 = min(max(0.0, float(v_toward_mps)), vm)
    vf = min(max(0.0, float(v_final_mps)), vm)

    def ramp(v_from: float, v_to: float) -> float:
        return speed_change_time(abs(v_to - v_from), am, cfg)

    if d < 1e-9 and u0 < 1e-9:
        return 0.0
    stop_d = (u0**2 - vf**2) / (2 * am) if u0 > vf else 0.0
    if stop_d > d:  # overshoot: brake, then come back from rest over the excess
        back = arrival_time(stop_d - d, 0.0, cfg, vf, reach) / cfg.eta_slack
        return (ramp(u0, 0.0) + back) * cfg.eta_slack
    d_acc = (vm**2 - u0**2) / (2 * am)
    d_dec = (vm**2 - vf**2) / (2 * am)
    if d_acc + d_dec <= d:
        t = ramp(u0, vm) + ramp(vm, vf) + (d - d_acc - d_dec) / vm
    else:
        peak = math.sqrt(max(0.0, (2 * am * d + u0**2 + vf**2) / 2))
        t = ramp(u0, peak) + ramp(peak, vf)
    return t * cfg.eta_slack


def reach_distance(time_s: float, v_toward_mps: float, cfg: PlannerConfig,
                   reach: float = 1.0) -> float:
    """Distance covered in ``time_s`` accelerating from ``v_toward`` to v_max (no braking), m;
    ``reach`` as in ``arrival_time``.

    No slack here: a goal point the plan can barely reach makes it go as fast as the limits allow.
    """
    vm, am = cfg.v_max_mps * reach, cfg.a_max_mps2 * reach
    u0 = min(max(0.0, v_toward_mps), vm)
    t_acc = (vm - u0) / am
    t = max(0.0, time_s)
    if t <= t_acc:
        return u0 * t + 0.5 * am * t * t
    return u0 * t_acc + 0.5 * am * t_acc**2 + vm * (t - t_acc)


@dataclass
class GoalTerms:
    equalities: list = field(default_factory=list)  # (t, p, v|None)
    goals: list = field(default_factory=list)  # (t, p, weight)
    end_velocity: tuple | None = None


def goal_terms(t_now: float, p, v, waypoints: Sequence, cfg: PlannerConfig) -> GoalTerms:
    """Waypoints -> QP equalities (timed, inside the horizon, reachable) and soft goal terms."""
    p = np.asarray(p, float).reshape(2)
    v = np.asarray(v, float).reshape(2)
    out = GoalTerms()
    t_end = t_now + cfg.horizon_s
    wf = cfg.w_final
    if not waypoints:
        # Nothing to do (or yielding): come to rest where braking would stop, by the time braking
        # takes, and stay there. With the stop point only at the horizon end, the plan spread its
        # stop over the whole horizon and, re-planned each cycle from where it then was, never
        # braked: a disc from 0.6 m/s was still moving 3 s and 0.58 m on (0.09 m at a_max).
        sp = float(np.hypot(*v))
        stop = p + v * (sp / (2 * cfg.a_max_mps2)) if sp > 1e-9 else p
        t_stop = min(t_now + max(cfg.tau_s, speed_change_time(sp, cfg.a_max_mps2, cfg)), t_end)
        _held_goal(out, stop, t_stop, t_end, cfg, at_end=t_stop < t_end - 1e-9)
        out.end_velocity = (np.zeros(2), cfg.w_end_vel)
        return out
    cur_t, cur_p, cur_v = t_now, p, v
    last_eq_t = t_now
    for i, wp in enumerate(waypoints):
        last = i == len(waypoints) - 1
        wp_p = np.asarray(wp.p, float).reshape(2)
        wp_v = None if getattr(wp, "v", None) is None else np.asarray(wp.v, float).reshape(2)
        d = float(np.hypot(*(wp_p - cur_p)))
        timed = getattr(wp, "t", None) is not None
        if timed:
            t_w = float(wp.t)
            lead = t_w - cur_t
            # A timed waypoint we can still make (average speed well inside the limit).
            timed = lead > cfg.min_lead_s and d <= 0.9 * cfg.v_max_mps * lead
        if timed:
            if t_w <= t_end:
                out.equalities.append((t_w, wp_p, wp_v))
                last_eq_t = t_w
                cur_t, cur_p = t_w, wp_p
                cur_v = wp_v if wp_v is not None else np.zeros(2)
                if last:
                    out.goals.append((t_end, wp_p, wf))
                    out.end_velocity = (wp_v if wp_v is not None else np.zeros(2), cfg.w_end_vel)
                    return out
                continue
            frac = (t_end - cur_t) / (t_w - cur_t)
            out.goals.append((t_end, cur_p + frac * (wp_p - cur_p), wf))
            return out
        u = (wp_p - cur_p) / d if d > 1e-9 else np.zeros(2)
        toward = float(cur_v @ u)
        reach = limit_reach(cfg.limit_dirs, u) if cfg.eta_by_direction and d > 1e-9 else 1.0
        v_fin = 0.0 if last else cfg.v_max_mps
        if wp_v is not None:
            v_fin = float(np.hypot(*wp_v))
        t_arr = cur_t + arrival_time(d, toward, cfg, v_fin, reach)
        if t_arr <= t_end:
            t_goal = min(max(t_arr, last_eq_t + cfg.tau_s, t_now + cfg.tau_s), t_end)
            if not last:
                out.goals.append((t_goal, wp_p, wf))
            else:
                # To stop there: the goal again every goal_stay_step_s after the arrival, and at
                # the horizon end (a final waypoint to pass at speed: the end alone, as before).
                _held_goal(out, wp_p, t_goal, t_end, cfg,
                           stay=wp_v is None or not np.any(wp_v), at_end=t_arr < t_end - 1e-9)
                out.end_velocity = (wp_v if wp_v is not None else np.zeros(2), cfg.w_end_vel)
                return out
            cur_t, cur_p = t_arr, wp_p
            cur_v = u * v_fin if wp_v is None else wp_v
            continue
        ahead = reach_distance(t_end - cur_t, toward, cfg, reach)
        out.goals.append((t_end, cur_p + u * min(d, ahead), wf))
        return out
    return out


def _add_roundabout(terms: GoalTerms, t_now: float, p: np.ndarray, target,
                    newest: Sequence, radii: np.ndarray, cfg: PlannerConfig) -> bool:
    """Append the roundabout pull (see ``PlannerConfig.roundabout``) to ``terms`` when the run
    to ``target`` (a waypoint) meets a crowd; True if it did. ``newest``: each neighbour's
    newest ``(t, p, v, a)`` (carried to ``t_now`` at constant velocity), ``radii`` theirs (m)."""
    goal = np.asarray(target.p, float).reshape(2)
    if (len(newest) < cfg.roundabout_min_conflicts
            or float(np.hypot(*(goal - p))) < cfg.roundabout_min_dist_m):
        return False
    t_j = np.array([st[0] for st in newest], float)
    v_j = np.array([st[2] for st in newest], float).reshape(-1, 2)
    p_j = (np.array([st[1] for st in newest], float).reshape(-1, 2)
           + v_j * np.maximum(0.0, t_now - t_j)[:, None])
    ok = np.all(np.isfinite(p_j), axis=1) & np.all(np.isfinite(v_j), axis=1)
    u = roundabout_direction(p, goal, cfg.v_max_mps, cfg.radius_m, p_j[ok], v_j[ok],
                             np.asarray(radii, float)[ok], cfg.roundabout_horizon_s,
                             cfg.roundabout_clear_m, cfg.roundabout_gap_m,
                             cfg.roundabout_min_conflicts)
    if u is None:
        return False
    lead = cfg.roundabout_lead_s
    terms.goals.append((t_now + lead, p + u * (lead * cfg.v_max_mps), cfg.roundabout_weight))
    return True


# ---- results, fallbacks --------------------------------------------------------------------

@dataclass
class PlanResult:
    traj: Trajectory
    status: int
    iterations: int
    # "none" | "samples" | "knots" | "previous" | "brake" | "yield" | "hold" (parked, no QP)
    fallback: str
    timings_ms: dict
    regions: list  # contracted regions (b before the radius shrink), for Diag
    region_times: np.ndarray
    qp_rows: int = 0
    qp_vars: int = 0


def brake_trajectory(t_now: float, p, v, a, cfg: PlannerConfig) -> Trajectory:
    """A stop from the current state, within the limits where the state allows (never fails).

    Equality-constrained least squares (one small linear solve, no QP solver): the planner's
    spline starts at the current state, ends at rest (derivatives 1..d-1 zero at the horizon
    end), and follows a straight stop at a deceleration that starts at half the limit and is
    halved until the velocity and acceleration stay within the limits (or the state's own
    values) on a dense grid. Past its end a trajectory holds its last point.
    """
    spec = cfg.spec
    d = spec.degree
    p = np.asarray(p, float).reshape(2)
    v = np.asarray(v, float).reshape(2)
    a = np.asarray(a, float).reshape(2)
    init = [np.zeros(2), v, a][: cfg.n_init]
    speed = float(np.hypot(*v))
    H = spec.horizon_s
    tt = np.linspace(0.0, H, 81)
    B = sample_matrix(spec, tt, 0)
    E = np.vstack([sample_matrix(spec, [0.0], r) for r in range(len(init))]
                  + [sample_matrix(spec, [H], r) for r in range(1, d)])
    e_rhs = np.vstack(init + [np.zeros(2)] * (d - 1))
    smooth = 1e-3 * (gram(spec, cfg.order) + gram(spec, max(1, cfg.order - 1)))
    H_ls = B.T @ B + smooth
    kkt = np.block([[2 * H_ls, E.T], [E, np.zeros((E.shape[0], E.shape[0]))]])
    tgrid = t_now + np.linspace(0.0, H, 161)
    v_lim = max(cfg.v_max_mps, speed) * 1.05 + 1e-6
    a_lim = max(cfg.a_max_mps2, float(np.hypot(*a))) * 1.05 + 1e-6
    dirv = v / speed if speed > 1e-9 else np.zeros(2)
    dec = 0.5 * cfg.a_max_mps2
    traj = None
    for _ in range(8):
        t_stop = min(speed / dec, 0.9 * H) if speed > 1e-9 else 0.0
        dec_eff = speed / t_stop if t_stop > 0 else dec
        tc = np.minimum(tt, t_stop)[:, None]
        target = v * tc - 0.5 * dec_eff * dirv * tc**2
        rhs = np.vstack([2 * B.T @ target, e_rhs])
        sol = np.linalg.lstsq(kkt, rhs, rcond=None)[0][: spec.n_ctrl]
        traj = Trajectory(stamp=t_now, t0=t_now, dt_knot=spec.dt_s, degree=d, ctrl=sol + p)
        vel = np.linalg.norm(evaluate(traj, tgrid, 1), axis=1)
        acc = np.linalg.norm(evaluate(traj, tgrid, 2), axis=1)
        if vel.max() <= v_lim and acc.max() <= a_lim:
            break
        dec *= 0.6
    return traj


def _previous_ok(prev: Trajectory | None, t_now: float, p, v, cfg: PlannerConfig,
                 regions: RegionSet | None = None) -> bool:
    """The previous plan still covers ``now + prev_margin_s``, starts near the current state and
    keeps out of this cycle's regions (new neighbours included) after the guard time."""
    if prev is None or prev.t_end < t_now + cfg.prev_margin_s or prev.t0 > t_now + 1e-9:
        return False
    if prev.degree != cfg.order + 1:
        return False
    pos = evaluate(prev, t_now, 0)
    vel = evaluate(prev, t_now, 1)
    if (float(np.hypot(*(pos - p))) > cfg.prev_tol_m
            or float(np.hypot(*(vel - v))) > cfg.prev_tol_mps):
        return False
    if regions is not None and len(regions):
        late = regions.t >= t_now + cfg.guard_s
        if np.any(row_excess(prev, regions, late) > 1e-3):
            return False
    return True


def row_excess(traj: Trajectory, regions: RegionSet, keep: np.ndarray,
               src: int | None = None) -> np.ndarray:
    """How far (m) ``traj`` goes past each valid row (of source ``src``, or any) of the regions
    selected by the mask ``keep``, at their times: (kept regions x rows), -inf where no row."""
    rs = RegionSet.from_regions(regions)
    rows = rs.valid[keep] if src is None else rs.valid[keep] & (rs.src[keep] == src)
    lhs = np.einsum("krj,kj->kr", rs.A[keep], evaluate(traj, rs.t[keep]))
    return np.where(rows, lhs - rs.b_safe[keep], -np.inf)


def neighbour_intrusion(traj: Trajectory, regions: RegionSet, until_s: float) -> float:
    """How far (m) ``traj`` goes inside its neighbour rows at the samples up to ``until_s``
    (0 when it keeps out of them)."""
    early = RegionSet.from_regions(regions).t <= until_s + 1e-9
    excess = row_excess(traj, regions, early, SRC_NEIGHBOUR)
    return float(max(0.0, excess.max())) if excess.size else 0.0


def _plan_of(qp, x: np.ndarray, t_now: float, cfg: PlannerConfig) -> Trajectory:
    """The trajectory of a solved plan QP's solution ``x``, starting at ``t_now``."""
    return Trajectory(stamp=t_now, t0=t_now, dt_knot=cfg.segment_s, degree=cfg.order + 1,
                      ctrl=qp.ctrl(x))


def hold_trajectory(t_now: float, p, cfg: PlannerConfig) -> Trajectory:
    """Rest at ``p`` over the whole horizon: every control point there."""
    n_ctrl = cfg.spec.n_ctrl
    return Trajectory(stamp=t_now, t0=t_now, dt_knot=cfg.segment_s, degree=cfg.order + 1,
                      ctrl=np.tile(np.asarray(p, float).reshape(1, 2), (n_ctrl, 1)))


def _footprint_of(track, margin_m: float = 0.0) -> Footprint:
    fp = getattr(track, "footprint", None)
    if not isinstance(fp, Footprint):
        fp = Footprint("circle", float(track.radius_m))
    return Footprint(fp.kind, fp.half_m + margin_m) if margin_m else fp


def neighbour_margin(v, cfg: PlannerConfig) -> float:
    """Margin (m) added to every neighbour's footprint: ``neighbour_margin_m``, plus, for a
    jerk-limited robot, ``jerk_margin_factor`` times the distance it covers while its deceleration
    ramps up (``|v| a_max / j_max``). Rows only ask for a stop within the robot's share of the gap,
    and a jerk-limited stop needs about half that ramp distance more than the rows assume; with
    exactly that (factor 0.5) a neo at 0.6-0.8 m/s still touched a waiting burger by 1-2 mm in 2
    of 6 default runs, and with twice it (1.0) 3 of 3 default runs, unstructured-aerial-8 and
    unstructured-firefly were clean. Robots without a jerk limit brake at once: nothing added."""
    extra = 0.0
    if cfg.j_max_mps3 and cfg.order >= 3:
        speed = float(np.hypot(*np.asarray(v, float).reshape(2)))
        extra = cfg.jerk_margin_factor * speed * cfg.a_max_mps2 / cfg.j_max_mps3
    return cfg.neighbour_margin_m + extra


def gap_shares(p, v, neighbour_states, base: float = 0.5, floor_mps: float = 0.1,
               lo: float = 0.2, hi: float = 0.8) -> np.ndarray:
    """The fraction of the free gap to each neighbour this robot may close, by closing speed.

    An even split (``base`` 0.5, buffered-Voronoi style) asks a fast robot to stop within half
    the gap to a slow one, which it cannot: measured, a neo at 1.1 m/s (jerk-limited) met a
    waffle at 0.15 m/s whose half of the gap it could not brake in, and the soft rows let it in.
    Each robot's share is its closing speed ``u`` toward the other (plus ``floor_mps``) over the
    sum of both: ``(u_i + f) / (u_i + u_j + 2 f)``, clipped to ``[lo, hi]``. The neighbour,
    seeing the same two velocities, takes the complement, so the two shares still add up to the
    whole gap; equal speeds (head-on swaps, the circle) keep the even split. ``neighbour_states``:
    ``(t, p, v, a)`` per neighbour (its newest state)."""
    return _shares(approach_speeds(p, v, neighbour_states), base, floor_mps, lo, hi)


def _shares(speeds: np.ndarray, base: float = 0.5, floor_mps: float = 0.1, lo: float = 0.2,
            hi: float = 0.8) -> np.ndarray:
    """``gap_shares`` from ``approach_speeds`` (the planner computes those once per cycle)."""
    out = np.full(len(speeds), float(base))
    ok = ~np.isnan(speeds[:, 0])  # a neighbour at the same point keeps the even split
    u_i, u_j = np.maximum(0.0, speeds[ok, 0]), np.maximum(0.0, speeds[ok, 1])
    out[ok] = np.clip(2.0 * base * (u_i + floor_mps) / (u_i + u_j + 2.0 * floor_mps), lo, hi)
    return out


def approach_speeds(p, v, neighbour_states) -> np.ndarray:
    """Per neighbour (N x 2, m/s, negative: away): this robot's speed toward it and its speed
    toward this robot, along the line between them, from this robot's ``p, v`` and each
    neighbour's newest ``(t, p, v, a)``; NaN for a neighbour at the same point."""
    p = np.asarray(p, float).reshape(2)
    v = np.asarray(v, float).reshape(2)
    out = np.full((len(neighbour_states), 2), np.nan)
    if not len(neighbour_states):
        return out
    n = np.array([st[1] for st in neighbour_states], float).reshape(-1, 2) - p
    vj = np.array([st[2] for st in neighbour_states], float).reshape(-1, 2)
    d = np.hypot(n[:, 0], n[:, 1])
    ok = d >= 1e-9
    unit = n[ok] / d[ok, None]
    out[ok, 0] = unit @ v
    out[ok, 1] = -np.einsum("ij,ij->i", unit, vj[ok])
    return out


def closing_speeds(speeds: np.ndarray) -> np.ndarray:
    """How fast (m/s) this robot and each neighbour close in on each other, from
    ``approach_speeds`` (negative: moving apart; 0 for a neighbour at the same point)."""
    return np.nan_to_num(speeds[:, 0] + speeds[:, 1], nan=0.0)


def _clamp_norm(x: np.ndarray, limit: float) -> np.ndarray:
    """``x`` scaled down to norm ``limit`` if longer. Used on the measured acceleration (an initial
    condition from order 3 on): a contact impulse shows up in odometry as 10+ m/s^2, from which no
    plan within the jerk and speed limits exists, so every QP failed and the robot braked blind
    into the next contact (measured in intersection-aerial-13). The controller absorbs the gap."""
    n = float(np.hypot(*x))
    return x * (limit / n) if n > limit else x


def prepare_regions(times: np.ndarray, points: np.ndarray, candidates: Sequence, t0_s: float,
                    cfg: PlannerConfig) -> RegionSet:
    """The preparation phase's static regions along the last plan (``points`` at ``times``) for a
    plan starting at ``t0_s``. ``cfg.regions == "corridor"``: seeded by the last plan (see
    ``build_corridor_regions``) over each segment in hull mode, over each sample and the next two
    in samples mode, so a plan can always get as far as the last one and then some; ``"point"``:
    the paper's region around each sample."""
    if cfg.regions == "point":
        return build_static_regions(points, [candidates] * len(times), cfg.sensing_range_m, cfg,
                                    times_s=times)
    if cfg.safety == "hull":
        return build_corridor_regions(points, candidates, cfg.sensing_range_m, times, t0_s,
                                      cfg.segment_s, cfg)
    return build_corridor_regions(points, candidates, cfg.sensing_range_m, times,
                                  float(times[0]) if len(times) else t0_s, cfg.tau_s, cfg)


def align_regions(regions: Sequence[Region], region_times: np.ndarray | None,
                  times: np.ndarray) -> RegionSet:
    """The static region for each sample time: the one built for the nearest time (the
    preparation ran for a cycle boundary that may differ from this one by a grid step)."""
    rs = RegionSet.from_regions(regions)
    rt = rs.t if region_times is None else np.asarray(region_times, float).reshape(-1)
    # (np.allclose's test, |rt - times| <= 1e-6 + 1e-5 |times|, without its ~30 us of overhead)
    if len(rt) == len(times) and (np.isnan(rt).all() or bool(
            (np.abs(rt - times) <= 1e-6 + 1e-5 * np.abs(times)).all())):
        return rs.take(np.arange(len(times)), times)
    rt = np.nan_to_num(rt, nan=np.inf)
    idx = np.abs(rt[None, :] - times[:, None]).argmin(axis=1)
    return rs.take(idx, times)


class Planner:
    """The per-robot planner: one ``QPSolver`` workspace and the last plan."""

    def __init__(self, cfg: PlannerConfig) -> None:
        self.cfg = cfg
        self.solver = QPSolver(pad_to=cfg.pad_to, preconditioner_iter=cfg.precond_iter)
        self.relaxed_solver = QPSolver(pad_to=cfg.pad_to, preconditioner_iter=cfg.precond_iter)
        self.samples_solver = QPSolver(pad_to=cfg.pad_to, preconditioner_iter=cfg.precond_iter)
        self.yield_solver = QPSolver(pad_to=cfg.pad_to, preconditioner_iter=cfg.precond_iter)
        self.last: Trajectory | None = None
        self.last_qp = None

    def reference_points(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Sample times for a cycle at ``t_s`` and the last plan's positions at them (the points
        the preparation phase builds static regions around); no rows before the first plan."""
        times = sample_times(t_s, self.cfg)
        if self.last is None:
            return times, np.zeros((0, 2))
        return times, evaluate(self.last, times)

    def _neighbour_until(self, t_now: float) -> float:
        """The last sample time (s) that gets neighbour rows (see ``neighbour_horizon_s``)."""
        h = self.cfg.neighbour_horizon_s
        return t_now + h + 1e-9 if h > 0 else math.inf

    def _starts(self, centres: np.ndarray, times: np.ndarray) -> np.ndarray | None:
        """The braking ends of the neighbours' swept footprints (``neighbour_brake_mps2``)."""
        cfg = self.cfg
        if cfg.neighbour_brake_mps2 <= 0.0 or not len(centres):
            return None
        return brake_starts(centres, times, cfg.neighbour_brake_mps2,
                            cfg.neighbour_brake_window_s)

    def problem(self, t_now, p, v, a, terms: GoalTerms, times, regions, safety: str,
                dyn_mode: str, ref_speed=None) -> PlanProblem:
        cfg = self.cfg
        init = np.array([p, v, a][: cfg.n_init], float)
        return PlanProblem(
            spec=cfg.spec, t0_s=t_now, init=init, limits=cfg.limits, sample_t_s=times,
            regions=regions, region_mode=safety, dyn_mode=dyn_mode, dyn_stride=cfg.dyn_stride,
            limit_dirs=cfg.limit_dirs, limit_yaw_rad=self._limit_yaw(p, v, terms),
            waypoints=terms.equalities, goals=terms.goals,
            end_velocity=terms.end_velocity, w_lower=cfg.w_lower, w_upper=cfg.w_upper,
            order=cfg.order, own_radius_m=cfg.radius_m, obs_weight=cfg.w_obs,
            obs_kp=cfg.obs_kp, obs_rho_m=cfg.obs_rho_m, tau_s=cfg.tau_s, guard_s=cfg.guard_s,
            ref_speed_mps=ref_speed, hull_samples=cfg.hull_samples,
            nb_slack_weight=cfg.neighbour_slack_w, map_slack_weight=cfg.map_slack_w,
        )

    def _limit_yaw(self, p, v, terms: GoalTerms) -> float:
        """The turn (rad, counter-clockwise) that puts a vertex of the limit octagon on the
        heading to the plan's earliest target (a timed waypoint or goal point), or along the
        velocity when that target is here; 0 with ``limit_align`` off or per-axis limits."""
        cfg = self.cfg
        if not cfg.limit_align or cfg.limit_dirs != 4:
            return 0.0
        targets = [(t, q) for t, q, _ in terms.equalities] + [(t, q) for t, q, _ in terms.goals]
        heading = None
        if targets:
            d = np.asarray(min(targets, key=lambda tq: tq[0])[1], float) - p
            if np.hypot(*d) > 0.05:
                heading = d
        if heading is None:
            if np.hypot(*v) <= 0.05:
                return 0.0
            heading = v
        # Face normals at 0, 45, 90, 135 deg: vertices at 22.5 deg + k 45 deg.
        return (math.atan2(heading[1], heading[0]) - math.pi / 8) % (math.pi / 4)

    def _parked(self, p, v, a, wps, prev, centres, fps) -> bool:
        """At rest on the final waypoint (an end velocity of zero; speed within ``park_speed_mps``,
        acceleration within 5 % of the limit), the last plan a hold within ``park_tol_m`` of here,
        and every neighbour's predicted footprint over the whole horizon more than
        ``park_clearance_m`` away (see ``PlannerConfig.park``). Cheap tests first: on the 25 Hz
        path a moving robot leaves after a few scalar tests."""
        cfg = self.cfg
        if len(wps) != 1 or prev is None:
            return False
        wp = wps[0]
        if wp.v is not None and float(np.hypot(*np.asarray(wp.v, float))) > 0.0:
            return False
        if (np.hypot(*(np.asarray(wp.p, float) - p)) > cfg.park_tol_m
                or np.hypot(*v) > cfg.park_speed_mps or np.hypot(*a) > cfg.a_max_mps2 * 0.05):
            return False
        if float(np.max(np.abs(np.asarray(prev.ctrl, float) - p))) > cfg.park_tol_m:
            return False
        if len(fps):
            reach = np.array([fp.radius_m for fp in fps]) + cfg.radius_m + cfg.park_clearance_m
            dist = np.sqrt(np.min(np.sum((centres - p) ** 2, axis=-1), axis=1))
            if np.any(dist <= reach):
                return False
        return True

    def _yield(self, t_now, p, v, a, times, static: RegionSet, neighbours: tuple, modes: tuple,
               ref_speed, timings: dict):
        """The plan's yield (see the module docstring): ``(traj, qp, regions)``, or None if that
        QP fails too. The plan could not keep its share of some gap; pressing on to the goal, the
        penalties of opposing rows tie and the plan may end anywhere between them (measured: a
        firefly wedged between two turtlebots flew on at 1.3 m/s). This one aims to come to rest
        where braking would stop it, with the neighbour rows rebuilt around where the robot is,
        not along the last plan: there, a neighbour crossing ahead gets rows that ask to pass in
        front of it, and the least-intruding plan sped up to beat it across (a firefly, 0.65 ->
        1.4 m/s into a disc). From here every row points at a neighbour's predicted place and
        holding back meets them all; the map region is the one the robot is in now."""
        cfg = self.cfg
        centres, fps, shares, starts = neighbours
        tb = time.perf_counter()
        hold = static.take(np.zeros(len(times), int), times)
        hold.p = np.tile(p, (len(times), 1))
        # Rows over the whole horizon here (not only neighbour_horizon_s): the place to rest
        # must stay clear of the neighbours' predicted places after 2 s too. The tilt is not
        # gated by closing speed here (measured that way; resting, the tilt only picks a side).
        regions = contract(hold, centres, fps, cfg.radius_m, cfg.neighbour_tilt_rad, shares,
                           cfg.map_margin_m, starts=starts)
        try:
            qp = build_qp(self.problem(t_now, p, v, a, goal_terms(t_now, p, v, (), cfg), times,
                                       regions, modes[0], modes[1], ref_speed))
        except QPBuildError:
            qp = None
        timings["build"] += (time.perf_counter() - tb) * 1e3
        if qp is None:
            return None
        res = self.yield_solver.solve(qp)
        timings["solve"] += res.solve_ms
        if not res.solved:
            return None
        return _plan_of(qp, res.x, t_now, cfg), qp, regions

    def plan(self, t_now: float, p, v, a, waypoints, regions_static: Sequence[Region] | None,
             tracks: Sequence = (), static_times: np.ndarray | None = None,
             previous: Trajectory | None = None) -> PlanResult:
        """One feedback cycle (see the module docstring). ``waypoints``: a ``WaypointQueue``
        (advanced here) or a plain sequence of waypoints still to visit."""
        cfg = self.cfg
        timings = {"prediction": 0.0, "contraction": 0.0, "build": 0.0, "solve": 0.0}
        p = np.asarray(p, float).reshape(2)
        v = np.asarray(v, float).reshape(2)
        a = _clamp_norm(np.asarray(a, float).reshape(2), cfg.a_max_mps2)
        prev = previous if previous is not None else self.last
        if isinstance(waypoints, WaypointQueue):
            waypoints.advance(p, v)
            wps = waypoints.remaining()
        else:
            wps = list(waypoints or ())
        times = sample_times(t_now, cfg)
        if regions_static:
            static = align_regions(regions_static, static_times, times)
        else:
            pts = evaluate(prev, times) if prev is not None else np.tile(p, (len(times), 1))
            static = range_regions(times, pts, cfg.sensing_range_m)

        t0 = time.perf_counter()
        tracks = list(tracks or ())
        centres = predict_centres(tracks, times)
        fps = [_footprint_of(tr, neighbour_margin(v, cfg)) for tr in tracks]
        newest = [tr.newest_state() for tr in tracks]  # also the roundabout's
        speeds = approach_speeds(p, v, newest)
        shares = (_shares(speeds, cfg.neighbour_share)
                  if cfg.share_by_speed else np.full(len(tracks), cfg.neighbour_share))
        if len(fps):
            ok = np.all(np.isfinite(centres), axis=(1, 2))  # a broken prediction is skipped
            if not np.all(ok):
                centres = centres[ok]
                fps = [f for f, keep in zip(fps, ok, strict=True) if keep]
                shares = shares[ok]
                speeds = speeds[ok]
        if cfg.park and self._parked(p, v, a, wps, prev, centres, fps):
            traj = hold_trajectory(t_now, p, cfg)
            self.last = traj
            timings["prediction"] = (time.perf_counter() - t0) * 1e3
            return PlanResult(traj, 0, 0, "hold", timings, static, times)
        t1 = time.perf_counter()
        if cfg.hold_at_contact and len(fps):
            centres = hold_at_contact(centres, fps, static.p, cfg.radius_m)
        tilts = np.where(closing_speeds(speeds) > cfg.tilt_min_closing_mps,
                         cfg.neighbour_tilt_rad, 0.0)
        starts = self._starts(centres, times)
        regions = contract(static, centres, fps, cfg.radius_m, tilts,
                           shares, cfg.map_margin_m, self._neighbour_until(t_now), starts)
        t2 = time.perf_counter()
        timings["prediction"] = (t1 - t0) * 1e3
        timings["contraction"] = (t2 - t1) * 1e3

        terms = goal_terms(t_now, p, v, wps, cfg)
        if cfg.roundabout and wps:
            _add_roundabout(terms, t_now, p, wps[0], newest,
                            np.array([tr.radius_m for tr in tracks], float), cfg)
        ref_speed = (np.linalg.norm(evaluate(prev, times, 1), axis=1) if prev is not None
                     else np.zeros(len(times)))
        if cfg.safety == "hull":
            attempts = [("none", self.solver, "hull", cfg.hull_dyn),
                        ("samples", self.samples_solver, "samples", "samples")]
        else:
            attempts = [("none", self.solver, "samples", "samples")]
        attempts.append(("knots", self.relaxed_solver, "samples", "knots"))
        status, iters, rows, nvars = 0, 0, 0, 0
        for label, solver, reg_mode, dyn_mode in attempts:
            tb = time.perf_counter()
            try:
                qp = build_qp(self.problem(t_now, p, v, a, terms, times, regions, reg_mode,
                                           dyn_mode, ref_speed))
            except QPBuildError:
                qp = None
            timings["build"] += (time.perf_counter() - tb) * 1e3
            if qp is None:
                continue
            res = solver.solve(qp)
            timings["solve"] += res.solve_ms
            if label == "none":
                status, iters = res.status, res.iterations
                rows, nvars = qp.G.shape[0] + qp.A.shape[0], qp.n
            if res.solved:
                traj = _plan_of(qp, res.x, t_now, cfg)
                if (cfg.yield_intrusion_m > 0 and terms.goals
                        and neighbour_intrusion(traj, regions, t_now + cfg.yield_horizon_s)
                        > cfg.yield_intrusion_m):
                    yielded = self._yield(t_now, p, v, a, times, static,
                                          (centres, fps, shares, starts), (reg_mode, dyn_mode),
                                          ref_speed, timings)
                    if yielded is not None:
                        traj, qp, regions = yielded
                        label = "yield"
                self.last, self.last_qp = traj, qp
                return PlanResult(traj, status, iters, label, timings, regions, times, rows,
                                  nvars)
        if _previous_ok(prev, t_now, p, v, cfg, regions):
            traj = Trajectory(stamp=t_now, t0=prev.t0, dt_knot=prev.dt_knot, degree=prev.degree,
                              ctrl=prev.ctrl)
            self.last = traj
            return PlanResult(traj, status, iters, "previous", timings, regions, times, rows,
                              nvars)
        traj = brake_trajectory(t_now, p, v, a, cfg)
        self.last = traj
        return PlanResult(traj, status, iters, "brake", timings, regions, times, rows, nvars)
