"""One plan cycle, orchestrated (pure: no threads, no I/O; docs/planner.md).

``Planner.plan`` runs the feedback phase: align the static regions (built by the preparation
phase along the last plan) with this cycle's sample times, predict every neighbour track at them
(held where it would first touch this robot: ``hold_at_contact``), contract the regions, turn
the waypoints into equalities and goal terms, build the QP and solve it with PIQP. It always
returns a trajectory:

1. the QP solved -> ``fallback="none"``; if its plan still goes more than
   ``neighbours.yield_intrusion_m`` inside the neighbour rows within
   ``neighbours.yield_horizon_s`` (it cannot keep its share of some gap),
   a QP of the same kind that aims to come to rest, with the neighbour rows around the current
   position (``Planner._yield``) -> ``"yield"``;
2. hull mode only: else the paper's form (regions and limits at the samples) -> ``"samples"``;
   the hull rows of consecutive segments can be jointly infeasible for a fast robot on a bend
   while the sampled problem is not, and the sampled plan keeps the limits where the relaxed one
   below does not;
3. else the same problem with dynamic limits only at the knots (the paper's relaxed re-solve;
   regions at the samples) -> ``"knots"``;
4. else the previous plan, if it still covers ``now + fallback.prev_margin_s``, starts near the
   current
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
from dataclasses import dataclass, field

import numpy as np

from drho_agent.planning.bspline import gram, sample_matrix
from drho_agent.planning.config import PlannerConfig
from drho_agent.planning.qp import PlanProblem, QPBuildError, build_qp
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

    def __init__(
        self,
        waypoints: Sequence = (),
        tol_m: float = 0.1,
        pass_radius_m: float | None = None,
        ahead_radius_m: float = 1.0,
    ) -> None:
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
            passed = v is not None and dist <= self.pass_radius_m and float(v @ off) < 0.0
            if not passed and dist <= self.ahead_radius_m:
                leg = np.asarray(self._wps[self.index + 1].p, float) - this
                passed = float(leg @ off) < 0.0  # p - this has a positive part along the leg
            if dist <= self.tol_m or passed:
                self.index += 1
            else:
                break
        return self.index

    def remaining(self) -> list:
        return self._wps[self.index :]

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


def _held_goal(
    out: GoalTerms,
    point,
    t_first: float,
    t_end: float,
    cfg: PlannerConfig,
    stay: bool = True,
    at_end: bool = True,
) -> None:
    """``point`` as a goal at ``t_first``, again every ``arrival.stay_step_s`` after (``stay``), and
    at the horizon end ``t_end`` (``at_end``): staying there is part of the cost."""
    out.goals.append((t_first, point, cfg.cost.w_final))
    step = cfg.arrival.stay_step_s
    if stay and step > 0:
        t_g = t_first + step
        while t_g < t_end - 1e-9:
            out.goals.append((t_g, point, cfg.cost.w_final))
            t_g += step
    if at_end:
        out.goals.append((t_end, point, cfg.cost.w_final))


def arrival_time(
    dist_m: float,
    v_toward_mps: float,
    cfg: PlannerConfig,
    v_final_mps: float = 0.0,
    reach: float = 1.0,
) -> float:
    """Time to cover ``dist_m`` and arrive at ``v_final_mps`` within the limits, s.

    The paper's Newton's-law estimate made consistent with the limits: a trapezoidal speed
    profile (accelerate at ``a_max`` to at most ``v_max``, cruise, brake), each change of
    acceleration taking ``a_max/j_max`` longer when jerk is limited (order >= 3). Already too fast
    to stop in time: the stop, plus coming back over the overshoot. Times ``arrival.eta_slack``
    for what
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
        back = arrival_time(stop_d - d, 0.0, cfg, vf, reach) / cfg.arrival.eta_slack
        return (ramp(u0, 0.0) + back) * cfg.arrival.eta_slack
    d_acc = (vm**2 - u0**2) / (2 * am)
    d_dec = (vm**2 - vf**2) / (2 * am)
    if d_acc + d_dec <= d:
        t = ramp(u0, vm) + ramp(vm, vf) + (d - d_acc - d_dec) / vm
    else:
        peak = math.sqrt(max(0.0, (2 * am * d + u0**2 + vf**2) / 2))
        t = ramp(u0, peak) + ramp(peak, vf)
    return t * cfg.arrival.eta_slack


def reach_distance(
    time_s: float, v_toward_mps: float, cfg: PlannerConfig, reach: float = 1.0
) -> float:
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
    wf = cfg.cost.w_final
    if not waypoints:
        # Nothing to do (or yielding): come to rest where braking would stop, by the time braking
        # takes, and stay there. With the stop point only at the horizon end, the plan spread its
        # stop over the whole horizon and, re-planned each cycle from where it then was, never
        # braked: a disc from 0.6 m/s was still moving 3 s and 0.58 m on (0.09 m at a_max).
        sp = float(np.hypot(*v))
        stop = p + v * (sp / (2 * cfg.a_max_mps2)) if sp > 1e-9 else p
        t_stop = min(t_now + max(cfg.tau_s, speed_change_time(sp, cfg.a_max_mps2, cfg)), t_end)
        _held_goal(out, stop, t_stop, t_end, cfg, at_end=t_stop < t_end - 1e-9)
        out.end_velocity = (np.zeros(2), cfg.cost.w_end_vel)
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
            timed = lead > cfg.arrival.min_lead_s and d <= 0.9 * cfg.v_max_mps * lead
        if timed:
            if t_w <= t_end:
                out.equalities.append((t_w, wp_p, wp_v))
                last_eq_t = t_w
                cur_t, cur_p = t_w, wp_p
                cur_v = wp_v if wp_v is not None else np.zeros(2)
                if last:
                    out.goals.append((t_end, wp_p, wf))
                    out.end_velocity = (
                        wp_v if wp_v is not None else np.zeros(2),
                        cfg.cost.w_end_vel,
                    )
                    return out
                continue
            frac = (t_end - cur_t) / (t_w - cur_t)
            out.goals.append((t_end, cur_p + frac * (wp_p - cur_p), wf))
            return out
        u = (wp_p - cur_p) / d if d > 1e-9 else np.zeros(2)
        toward = float(cur_v @ u)
        reach = 1.0
        v_fin = 0.0 if last else cfg.v_max_mps
        if wp_v is not None:
            v_fin = float(np.hypot(*wp_v))
        t_arr = cur_t + arrival_time(d, toward, cfg, v_fin, reach)
        if t_arr <= t_end:
            t_goal = min(max(t_arr, last_eq_t + cfg.tau_s, t_now + cfg.tau_s), t_end)
            if not last:
                out.goals.append((t_goal, wp_p, wf))
            else:
                # To stop there: the goal again every arrival.stay_step_s after the arrival, and at
                # the horizon end (a final waypoint to pass at speed: the end alone, as before).
                _held_goal(
                    out,
                    wp_p,
                    t_goal,
                    t_end,
                    cfg,
                    stay=wp_v is None or not np.any(wp_v),
                    at_end=t_arr < t_end - 1e-9,
                )
                out.end_velocity = (wp_v if wp_v is not None else np.zeros(2), cfg.cost.w_end_vel)
                return out
            cur_t, cur_p = t_arr, wp_p
            cur_v = u * v_fin if wp_v is None else wp_v
            continue
        ahead = reach_distance(t_end - cur_t, toward, cfg, reach)
        out.goals.append((t_end, cur_p + u * min(d, ahead), wf))
        return out
    return out


def _add_roundabout(
    terms: GoalTerms,
    t_now: float,
    p: np.ndarray,
    target,
    newest: Sequence,
    radii: np.ndarray,
    cfg: PlannerConfig,
) -> bool:
    """Append the roundabout pull (see ``PlannerConfig.roundabout``) to ``terms`` when the run
    to ``target`` (a waypoint) meets a crowd; True if it did. ``newest``: each neighbour's
    newest ``(t, p, v, a)`` (carried to ``t_now`` at constant velocity), ``radii`` theirs (m)."""
    goal = np.asarray(target.p, float).reshape(2)
    if (
        len(newest) < cfg.roundabout.min_conflicts
        or float(np.hypot(*(goal - p))) < cfg.roundabout.min_dist_m
    ):
        return False
    t_j = np.array([st[0] for st in newest], float)
    v_j = np.array([st[2] for st in newest], float).reshape(-1, 2)
    p_j = (
        np.array([st[1] for st in newest], float).reshape(-1, 2)
        + v_j * np.maximum(0.0, t_now - t_j)[:, None]
    )
    ok = np.all(np.isfinite(p_j), axis=1) & np.all(np.isfinite(v_j), axis=1)
    u = roundabout_direction(
        p,
        goal,
        cfg.v_max_mps,
        cfg.radius_m,
        p_j[ok],
        v_j[ok],
        np.asarray(radii, float)[ok],
        cfg.roundabout.horizon_s,
        cfg.roundabout.clear_m,
        cfg.roundabout.gap_m,
        cfg.roundabout.min_conflicts,
    )
    if u is None:
        return False
    lead = cfg.roundabout.lead_s
    terms.goals.append((t_now + lead, p + u * (lead * cfg.v_max_mps), cfg.roundabout.weight))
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
    roundabout: bool = False  # the roundabout pull was part of the cost
    # Set by ``PlanStep.cycle``: the mode (``step.MODES``), the guide point aimed at, and the
    # stall trigger's (engaged, slow for s, without progress for s).
    mode: str = "free"
    guide_point: np.ndarray | None = None
    stall: tuple = (False, 0.0, 0.0)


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
    E = np.vstack(
        [sample_matrix(spec, [0.0], r) for r in range(len(init))]
        + [sample_matrix(spec, [H], r) for r in range(1, d)]
    )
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


def _previous_ok(
    prev: Trajectory | None,
    t_now: float,
    p,
    v,
    cfg: PlannerConfig,
    regions: RegionSet | None = None,
) -> bool:
    """The previous plan still covers ``now + fallback.prev_margin_s``, starts near the current
    state and
    keeps out of this cycle's regions (new neighbours included) after the guard time."""
    if prev is None or prev.t_end < t_now + cfg.fallback.prev_margin_s or prev.t0 > t_now + 1e-9:
        return False
    if prev.degree != cfg.order + 1:
        return False
    pos = evaluate(prev, t_now, 0)
    vel = evaluate(prev, t_now, 1)
    if (
        float(np.hypot(*(pos - p))) > cfg.fallback.prev_tol_m
        or float(np.hypot(*(vel - v))) > cfg.fallback.prev_tol_mps
    ):
        return False
    if regions is not None and len(regions):
        late = regions.t >= t_now + cfg.fallback.guard_s
        if np.any(row_excess(prev, regions, late) > 1e-3):
            return False
    return True


def row_excess(
    traj: Trajectory, regions: RegionSet, keep: np.ndarray, src: int | None = None
) -> np.ndarray:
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
    return Trajectory(
        stamp=t_now, t0=t_now, dt_knot=cfg.segment_s, degree=cfg.order + 1, ctrl=qp.ctrl(x)
    )


def hold_trajectory(t_now: float, p, cfg: PlannerConfig) -> Trajectory:
    """Rest at ``p`` over the whole horizon: every control point there."""
    n_ctrl = cfg.spec.n_ctrl
    return Trajectory(
        stamp=t_now,
        t0=t_now,
        dt_knot=cfg.segment_s,
        degree=cfg.order + 1,
        ctrl=np.tile(np.asarray(p, float).reshape(1, 2), (n_ctrl, 1)),
    )


def _footprint_of(track, margin_m: float = 0.0) -> Footprint:
    fp = getattr(track, "footprint", None)
    if not isinstance(fp, Footprint):
        fp = Footprint("circle", float(track.radius_m))
    return Footprint(fp.kind, fp.half_m + margin_m) if margin_m else fp


def neighbour_margin(v, cfg: PlannerConfig) -> float:
    """Margin (m) added to every neighbour's footprint: ``neighbours.margin_m``, plus, for a
    jerk-limited robot, ``neighbours.jerk_margin_factor`` times the distance it covers while its
    deceleration
    ramps up (``|v| a_max / j_max``). Rows only ask for a stop within the robot's share of the gap,
    and a jerk-limited stop needs about half that ramp distance more than the rows assume; with
    exactly that (factor 0.5) a neo at 0.6-0.8 m/s still touched a waiting burger by 1-2 mm in 2
    of 6 default runs, and with twice it (1.0) 3 of 3 default runs, unstructured-aerial-8 and
    unstructured-firefly were clean. Robots without a jerk limit brake at once: nothing added."""
    extra = 0.0
    if cfg.j_max_mps3 and cfg.order >= 3:
        speed = float(np.hypot(*np.asarray(v, float).reshape(2)))
        extra = cfg.neighbours.jerk_margin_factor * speed * cfg.a_max_mps2 / cfg.j_max_mps3
    return cfg.neighbours.margin_m + extra


def stale_margin(age_s: float, cfg: PlannerConfig) -> float:
    """Margin (m) for a neighbour whose newest state is ``age_s`` old: how far it can have
    drifted from its extrapolated past by braking or speeding up at ``neighbours.brake_mps2``
    (the fleet's hardest) since then, counted beyond ``neighbours.fresh_s``. A state delayed or
    lost on the way says less about where the neighbour is now; a fresh one adds nothing."""
    late = max(0.0, float(age_s) - cfg.neighbours.fresh_s)
    return 0.5 * cfg.neighbours.brake_mps2 * late * late


def gap_shares(
    p,
    v,
    neighbour_states,
    base: float = 0.5,
    floor_mps: float = 0.1,
    lo: float = 0.2,
    hi: float = 0.8,
) -> np.ndarray:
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


def _shares(
    speeds: np.ndarray, base: float = 0.5, floor_mps: float = 0.1, lo: float = 0.2, hi: float = 0.8
) -> np.ndarray:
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


def prepare_regions(
    times: np.ndarray, points: np.ndarray, candidates: Sequence, t0_s: float, cfg: PlannerConfig
) -> RegionSet:
    """The preparation phase's static regions along the last plan (``points`` at ``times``) for a
    plan starting at ``t0_s``. ``cfg.safety.regions == "corridor"``: seeded by the last plan (see
    ``build_corridor_regions``) over each segment in hull mode, over each sample and the next two
    in samples mode, so a plan can always get as far as the last one and then some; ``"point"``:
    the paper's region around each sample."""
    cap = cfg.safety.max_obstacles
    if cfg.safety.regions == "point":
        return build_static_regions(
            points, [candidates] * len(times), cfg.sensing_range_m, cap, times_s=times
        )
    if cfg.safety.mode == "hull":
        return build_corridor_regions(
            points, candidates, cfg.sensing_range_m, times, t0_s, cfg.segment_s, cap
        )
    return build_corridor_regions(
        points,
        candidates,
        cfg.sensing_range_m,
        times,
        float(times[0]) if len(times) else t0_s,
        cfg.tau_s,
        cap,
    )


def align_regions(
    regions: Sequence[Region], region_times: np.ndarray | None, times: np.ndarray
) -> RegionSet:
    """The static region for each sample time: the one built for the nearest time (the
    preparation ran for a cycle boundary that may differ from this one by a grid step)."""
    rs = RegionSet.from_regions(regions)
    rt = rs.t if region_times is None else np.asarray(region_times, float).reshape(-1)
    # (np.allclose's test, |rt - times| <= 1e-6 + 1e-5 |times|, without its ~30 us of overhead)
    if len(rt) == len(times) and (
        np.isnan(rt).all() or bool((np.abs(rt - times) <= 1e-6 + 1e-5 * np.abs(times)).all())
    ):
        return rs.take(np.arange(len(times)), times)
    rt = np.nan_to_num(rt, nan=np.inf)
    idx = np.abs(rt[None, :] - times[:, None]).argmin(axis=1)
    return rs.take(idx, times)


class Planner:
    """The per-robot planner: one ``QPSolver`` workspace and the last plan."""

    def __init__(self, cfg: PlannerConfig) -> None:
        self.cfg = cfg
        self.solver = QPSolver(
            pad_to=cfg.solver.pad_to, preconditioner_iter=cfg.solver.precond_iter
        )
        self.relaxed_solver = QPSolver(
            pad_to=cfg.solver.pad_to, preconditioner_iter=cfg.solver.precond_iter
        )
        self.samples_solver = QPSolver(
            pad_to=cfg.solver.pad_to, preconditioner_iter=cfg.solver.precond_iter
        )
        self.yield_solver = QPSolver(
            pad_to=cfg.solver.pad_to, preconditioner_iter=cfg.solver.precond_iter
        )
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
        """The last sample time (s) that gets neighbour rows (see ``neighbours.horizon_s``)."""
        h = self.cfg.neighbours.horizon_s
        return t_now + h + 1e-9 if h > 0 else math.inf

    def _starts(self, centres: np.ndarray, times: np.ndarray) -> np.ndarray | None:
        """The braking ends of the neighbours' swept footprints (``neighbours.brake_mps2``)."""
        cfg = self.cfg
        if cfg.neighbours.brake_mps2 <= 0.0 or not len(centres):
            return None
        return brake_starts(
            centres, times, cfg.neighbours.brake_mps2, cfg.neighbours.brake_window_s
        )

    def problem(
        self,
        t_now,
        p,
        v,
        a,
        terms: GoalTerms,
        times,
        regions,
        safety: str,
        dyn_mode: str,
        ref_speed=None,
    ) -> PlanProblem:
        cfg = self.cfg
        init = np.array([p, v, a][: cfg.n_init], float)
        return PlanProblem(
            spec=cfg.spec,
            t0_s=t_now,
            init=init,
            limits=cfg.limits,
            sample_t_s=times,
            regions=regions,
            region_mode=safety,
            dyn_mode=dyn_mode,
            dyn_stride=cfg.safety.dyn_stride,
            limit_dirs=cfg.safety.limit_dirs,
            waypoints=terms.equalities,
            goals=terms.goals,
            end_velocity=terms.end_velocity,
            w_lower=cfg.cost.w_lower,
            w_upper=cfg.cost.w_upper,
            order=cfg.order,
            own_radius_m=cfg.radius_m,
            obs_weight=cfg.cost.w_obs,
            obs_kp=cfg.cost.obs_kp,
            obs_rho_m=cfg.cost.obs_rho_m,
            tau_s=cfg.tau_s,
            guard_s=cfg.fallback.guard_s,
            ref_speed_mps=ref_speed,
            hull_samples=cfg.safety.hull_samples,
            nb_slack_weight=cfg.neighbours.slack_w,
            map_slack_weight=cfg.safety.map_slack_w,
        )

    def _parked(self, p, v, a, wps, prev, centres, fps) -> bool:
        """At rest on the final waypoint (an end velocity of zero; speed within
        ``arrival.park_speed_mps``, acceleration within 5 % of the limit), the last plan a hold
        within ``arrival.park_tol_m`` of here,
        and every neighbour's predicted footprint over the whole horizon more than
        ``arrival.park_clearance_m`` away (see ``ArrivalConfig.park``). Cheap tests first: on the
        25 Hz
        path a moving robot leaves after a few scalar tests."""
        cfg = self.cfg
        if len(wps) != 1 or prev is None:
            return False
        wp = wps[0]
        if wp.v is not None and float(np.hypot(*np.asarray(wp.v, float))) > 0.0:
            return False
        if (
            np.hypot(*(np.asarray(wp.p, float) - p)) > cfg.arrival.park_tol_m
            or np.hypot(*v) > cfg.arrival.park_speed_mps
            or np.hypot(*a) > cfg.a_max_mps2 * 0.05
        ):
            return False
        if float(np.max(np.abs(np.asarray(prev.ctrl, float) - p))) > cfg.arrival.park_tol_m:
            return False
        if len(fps):
            reach = (
                np.array([fp.radius_m for fp in fps]) + cfg.radius_m + cfg.arrival.park_clearance_m
            )
            dist = np.sqrt(np.min(np.sum((centres - p) ** 2, axis=-1), axis=1))
            if np.any(dist <= reach):
                return False
        return True

    def _yield(
        self,
        t_now,
        p,
        v,
        a,
        times,
        static: RegionSet,
        neighbours: tuple,
        modes: tuple,
        ref_speed,
        timings: dict,
    ):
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
        # Rows over the whole horizon here (not only neighbours.horizon_s): the place to rest
        # must stay clear of the neighbours' predicted places after 2 s too. The tilt is not
        # gated by closing speed here (measured that way; resting, the tilt only picks a side).
        regions = contract(
            hold,
            centres,
            fps,
            cfg.radius_m,
            cfg.neighbours.tilt_rad,
            shares,
            cfg.safety.map_margin_m,
            starts=starts,
        )
        try:
            qp = build_qp(
                self.problem(
                    t_now,
                    p,
                    v,
                    a,
                    goal_terms(t_now, p, v, (), cfg),
                    times,
                    regions,
                    modes[0],
                    modes[1],
                    ref_speed,
                )
            )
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

    def plan(
        self,
        t_now: float,
        p,
        v,
        a,
        waypoints,
        regions_static: Sequence[Region] | None,
        tracks: Sequence = (),
        static_times: np.ndarray | None = None,
        previous: Trajectory | None = None,
    ) -> PlanResult:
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
        newest = [tr.newest_state() for tr in tracks]  # also the roundabout's
        margin = neighbour_margin(v, cfg)
        fps = [
            _footprint_of(tr, margin + stale_margin(t_now - s[0], cfg))
            for tr, s in zip(tracks, newest, strict=True)
        ]
        speeds = approach_speeds(p, v, newest)
        shares = (
            _shares(speeds, cfg.neighbours.share)
            if cfg.neighbours.share_by_speed
            else np.full(len(tracks), cfg.neighbours.share)
        )
        if len(fps):
            ok = np.all(np.isfinite(centres), axis=(1, 2))  # a broken prediction is skipped
            if not np.all(ok):
                centres = centres[ok]
                fps = [f for f, keep in zip(fps, ok, strict=True) if keep]
                shares = shares[ok]
                speeds = speeds[ok]
        if cfg.arrival.park and self._parked(p, v, a, wps, prev, centres, fps):
            traj = hold_trajectory(t_now, p, cfg)
            self.last = traj
            timings["prediction"] = (time.perf_counter() - t0) * 1e3
            return PlanResult(traj, 0, 0, "hold", timings, static, times)
        t1 = time.perf_counter()
        if cfg.neighbours.hold_at_contact and len(fps):
            centres = hold_at_contact(centres, fps, static.p, cfg.radius_m)
        tilts = np.where(
            closing_speeds(speeds) > cfg.neighbours.tilt_min_closing_mps,
            cfg.neighbours.tilt_rad,
            0.0,
        )
        starts = self._starts(centres, times)
        regions = contract(
            static,
            centres,
            fps,
            cfg.radius_m,
            tilts,
            shares,
            cfg.safety.map_margin_m,
            self._neighbour_until(t_now),
            starts,
        )
        t2 = time.perf_counter()
        timings["prediction"] = (t1 - t0) * 1e3
        timings["contraction"] = (t2 - t1) * 1e3

        terms = goal_terms(t_now, p, v, wps, cfg)
        ra = False
        if cfg.roundabout.enabled and wps:
            ra = _add_roundabout(
                terms,
                t_now,
                p,
                wps[0],
                newest,
                np.array([tr.radius_m for tr in tracks], float),
                cfg,
            )
        ref_speed = (
            np.linalg.norm(evaluate(prev, times, 1), axis=1)
            if prev is not None
            else np.zeros(len(times))
        )
        if cfg.safety.mode == "hull":
            attempts = [
                ("none", self.solver, "hull", cfg.safety.hull_dyn),
                ("samples", self.samples_solver, "samples", "samples"),
            ]
        else:
            attempts = [("none", self.solver, "samples", "samples")]
        attempts.append(("knots", self.relaxed_solver, "samples", "knots"))
        status, iters, rows, nvars = 0, 0, 0, 0
        for label, solver, reg_mode, dyn_mode in attempts:
            tb = time.perf_counter()
            try:
                qp = build_qp(
                    self.problem(
                        t_now, p, v, a, terms, times, regions, reg_mode, dyn_mode, ref_speed
                    )
                )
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
                if (
                    cfg.neighbours.yield_intrusion_m > 0
                    and terms.goals
                    and neighbour_intrusion(traj, regions, t_now + cfg.neighbours.yield_horizon_s)
                    > cfg.neighbours.yield_intrusion_m
                ):
                    yielded = self._yield(
                        t_now,
                        p,
                        v,
                        a,
                        times,
                        static,
                        (centres, fps, shares, starts),
                        (reg_mode, dyn_mode),
                        ref_speed,
                        timings,
                    )
                    if yielded is not None:
                        traj, qp, regions = yielded
                        label = "yield"
                self.last, self.last_qp = traj, qp
                return PlanResult(
                    traj, status, iters, label, timings, regions, times, rows, nvars, ra
                )
        if _previous_ok(prev, t_now, p, v, cfg, regions):
            traj = Trajectory(
                stamp=t_now, t0=prev.t0, dt_knot=prev.dt_knot, degree=prev.degree, ctrl=prev.ctrl
            )
            self.last = traj
            return PlanResult(
                traj, status, iters, "previous", timings, regions, times, rows, nvars, ra
            )
        traj = brake_trajectory(t_now, p, v, a, cfg)
        self.last = traj
        return PlanResult(traj, status, iters, "brake", timings, regions, times, rows, nvars, ra)
