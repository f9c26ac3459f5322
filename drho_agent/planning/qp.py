"""The planner's QP as one pure function: ``build_qp(PlanProblem) -> QP`` (paper §Trajectory
generation; docs/planner.md).

Decision variables: the control points of a uniform B-spline of degree ``d = n + 1`` per axis,
``x = [Px_0..Px_{m-1}, Py_0..Py_{m-1}]``, in coordinates relative to the current position (keeps
the numbers small whatever the map's origin). PIQP's form::

    min 1/2 x'Px + c'x   s.t.  A x = b,   h_l <= G x <= h_u,   x_l <= x <= x_u

Cost: ``Q_{n-1} integral ||x^(n-1)||^2 + Q_n integral ||x^(n)||^2`` (closed form, cached per
structure), soft goal terms ``w ||x(t_g) - g||^2``, an optional end-velocity term, and the
paper's exponential obstacle cost. That cost, ``phi(s) = w_obs |v_ref| tau exp(-K_p (s - rho))``
of the clearance ``s`` to each nearby obstacle row (the paper's ``integral c(x) v dt``: per unit
path length, so waiting near an obstacle costs nothing and a plan is not rewarded for postponing
its approach), is replaced by its Gauss-Newton quadratic around
the previous plan: ``s`` is linearised (it is exactly linear along the row's normal) and only
``phi''(s) >= 0`` enters the Hessian. The exact Hessian would add ``phi'(s) * grad^2 s`` with
``phi' < 0`` and ``grad^2 s`` PSD for a convex obstacle, i.e. a negative-semidefinite part that
can make the QP non-convex; dropping it keeps ``P`` PSD (a convex QP every time).

Constraints: initial derivatives (orders ``< n_init``) equal the current state; time-stamped
waypoints inside the horizon (position, and velocity where given); ``x(t_k)`` in region k
(``region_mode="samples"``, the paper) or each segment's control points inside the regions of its
samples (``"hull"``: each segment's Bezier control points, so by the convex-hull property the
continuous curve is safe; the first segment, which the robot flies only until the next plan, at
its samples); soft rows (exact penalty, ``_slack_layout``) for neighbours and, on the first
segment and by at most ``map_slack_max_m``, for the map; derivative limits
at sample times (``dyn_mode="samples"``), at the knots only (``"knots"``, the paper's relaxed
re-solve), or on the derivative control points (``"hull"``: limits hold everywhere).

Rows are kept few (the main lever on solve time): a region row is dropped when the robot cannot
reach it by that sample, given its speed limit (samples) or the control-point spread (hull); in
hull mode duplicated and redundant rows of the intersected regions are removed exactly (2D
duality: a row is needed iff its dual point is a vertex of the dual convex hull).

Units: m, s; limits in m/s^r for derivative r.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.spatial import ConvexHull

from drho_agent.planning.bspline import (
    SplineSpec,
    bezier_matrix,
    diff_matrix,
    gram,
    sample_matrix,
    segment_of,
)
from drho_agent.planning.regions import SRC_NEIGHBOUR, SRC_OBSTACLE, Region, RegionSet


class QPBuildError(ValueError):
    """A plan problem that cannot be turned into a QP (inconsistent sizes or values)."""


@dataclass
class PlanProblem:
    """Everything one QP needs. Times absolute (s); positions world frame (m)."""

    spec: SplineSpec
    t0_s: float
    init: np.ndarray  # n_init x 2: derivatives 0..n_init-1 at t0 (p, v, a ...)
    limits: tuple  # limit of derivative r = 1..len(limits), m/s^r (None = not limited)
    sample_t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    regions: Sequence[Region] = ()  # one per sample time (may be empty: no region rows)
    region_mode: str = "samples"  # "samples" | "hull" | "none"
    dyn_mode: str = "samples"  # "samples" | "knots" | "hull"
    dyn_stride: int = 1  # dynamic limits at every dyn_stride-th sample (samples mode)
    limit_dirs: int = 4  # 2: per-axis box (paper); 4 or 8: 8- or 16-gon inside the norm ball
    limit_yaw_rad: float = 0.0  # the limit polygon turned counter-clockwise by this
    waypoints: Sequence = ()  # (t_s, p (2,), v (2,) | None) equalities
    goals: Sequence = ()  # (t_s, p (2,), weight) soft position terms
    end_velocity: tuple | None = None  # (v (2,), weight) at the horizon end
    w_lower: float = 0.1  # Q_{n-1}
    w_upper: float = 1.0  # Q_n
    order: int = 2  # n
    own_radius_m: float = 0.2
    obs_weight: float = 0.0
    obs_kp: float = 10.0  # 1/m
    obs_rho_m: float = 0.1
    obs_span_m: float = 0.5  # the quadratic model pushes outward this far (see _add_obstacle_cost)
    tau_s: float = 0.1
    ref_speed_mps: np.ndarray | None = None  # previous plan's speed at each sample (obstacle cost)
    reach_margin_m: float = 0.1
    guard_s: float = 0.25  # region rows this close to t0 are relaxed to the coasting point
    hull_samples: int = 1  # hull mode: regions of this many samples per segment (0 = all)
    nb_slack_weight: float = 0.0  # > 0: neighbour rows soft (per-segment slack), see build_qp
    map_slack_weight: float = 0.0  # > 0: first-segment map rows soft, see _slack_layout
    map_slack_max_m: float = 0.1  # how far (m) a soft map row may be intruded
    ridge: float = 1e-9


@dataclass
class QP:
    """PIQP-form matrices plus what is needed to read the solution back."""

    P: np.ndarray
    c: np.ndarray
    A: np.ndarray
    b: np.ndarray
    G: np.ndarray
    h_l: np.ndarray
    h_u: np.ndarray
    x_l: np.ndarray | None
    x_u: np.ndarray | None
    spec: SplineSpec
    t0_s: float
    origin: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.P.shape[0]

    def ctrl(self, x: np.ndarray) -> np.ndarray:
        """Solution vector -> control points (m x 2, world frame); slack variables follow."""
        m = self.spec.n_ctrl
        return np.c_[x[:m], x[m : 2 * m]] + self.origin


def _dirs(n: int) -> tuple[np.ndarray, float]:
    """Limit directions and the factor on the limit: 2, the per-axis box (the paper); n >= 4,
    the regular 2n-gon inscribed in the norm ball (faces normal to k pi/n, k = 0..n-1)."""
    if n == 2:
        return np.eye(2), 1.0
    if n in (4, 8):
        ang = np.arange(n) * (np.pi / n)
        return np.c_[np.cos(ang), np.sin(ang)], float(np.cos(np.pi / (2 * n)))
    raise QPBuildError(f"limit_dirs: expected 2, 4 or 8, got {n}")


def _turned(dirs: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Direction rows turned counter-clockwise by ``yaw_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return dirs @ np.array([[c, s], [-s, c]])


def limit_reach(n_dirs: int, u, yaw_rad: float = 0.0) -> float:
    """Fraction of a derivative's limit reachable along the unit direction ``u`` under the
    per-direction limit rows (the polygon turned by ``yaw_rad``): 1 at a vertex of the inscribed
    polygon, cos(pi/2n) on a face normal, sqrt(2) along a diagonal of the box."""
    dirs, fac = _dirs(n_dirs)
    if yaw_rad:
        dirs = _turned(dirs, yaw_rad)
    proj = float(np.max(np.abs(dirs @ np.asarray(u, float).reshape(2))))
    return fac / proj if proj > 1e-12 else 1.0


def _speed_bound(limit: float, n_dirs: int) -> float:
    """Largest norm a vector can have when it meets the per-direction limit."""
    return limit * (np.sqrt(2.0) if n_dirs == 2 else 1.0)


@lru_cache(maxsize=32)
def _cost_base(spec: SplineSpec, order: int, w_lower: float, w_upper: float) -> np.ndarray:
    """Per-axis ``m x m`` Hessian of the derivative cost (the factor 2 of 1/2 x'Px included)."""
    h = 2.0 * (w_lower * gram(spec, order - 1) + w_upper * gram(spec, order))
    h.setflags(write=False)
    return h


@lru_cache(maxsize=32)
def _cost_both(spec: SplineSpec, order: int, w_lower: float, w_upper: float) -> np.ndarray:
    """``_cost_base`` on both axes: the block-diagonal ``2m x 2m`` start of ``P``."""
    m = spec.n_ctrl
    base = _cost_base(spec, order, w_lower, w_upper)
    out = np.zeros((2 * m, 2 * m))
    out[:m, :m] = base
    out[m:, m:] = base
    out.setflags(write=False)
    return out


@lru_cache(maxsize=512)
def _rows_at(spec: SplineSpec, t_ns: bytes, r: int) -> np.ndarray:
    out = sample_matrix(spec, np.frombuffer(t_ns, np.int64).astype(float) * 1e-9, r)
    out.setflags(write=False)
    return out


def _ns_key(t_rel_s) -> bytes:
    """Cache key of a set of relative times: the ns-rounded times (int64 bytes)."""
    return np.round(np.asarray(t_rel_s, float) * 1e9).astype(np.int64).tobytes()


def _samples(spec: SplineSpec, t_rel_s: np.ndarray, r: int = 0) -> np.ndarray:
    """``sample_matrix`` cached on the (ns-rounded) times: the grid's offset from t0 takes only a
    few values (cycle period vs tau), so the same matrices come back cycle after cycle."""
    return _rows_at(spec, _ns_key(t_rel_s), r)


@lru_cache(maxsize=64)
def _exact_row(spec: SplineSpec, t_rel_s: float, r: int) -> np.ndarray:
    """``sample_matrix(spec, [t], r)[0]`` for a time that recurs exactly (the horizon end)."""
    out = sample_matrix(spec, [t_rel_s], r)[0]
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _initial_rows(spec: SplineSpec, n_init: int) -> np.ndarray:
    """Per-axis rows of derivatives 0..n_init-1 at t0."""
    out = np.vstack([sample_matrix(spec, [0.0], r) for r in range(n_init)])
    out.setflags(write=False)
    return out


def _two_axis_rows(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Rows ``[a_x * B, a_y * B]`` (r x 2m) for directions ``a`` (r x 2) and maps ``rows``."""
    m = rows.shape[1]
    out = np.empty((rows.shape[0], 2 * m))
    np.multiply(a[:, :1], rows, out=out[:, :m])
    np.multiply(a[:, 1:2], rows, out=out[:, m:])
    return out


@lru_cache(maxsize=512)
def _dyn_rows(spec: SplineSpec, t_ns: bytes | None, r: int, limit_dirs: int) -> np.ndarray:
    """The limit rows of derivative r along every direction (direction-major): at the sample
    times ``t_ns`` (ns, as ``_samples``), or on the derivative's control points (None, hull)."""
    out = _dyn_rows_along(spec, t_ns, r, _dirs(limit_dirs)[0])
    out.setflags(write=False)
    return out


def _dyn_rows_along(spec: SplineSpec, t_ns: bytes | None, r: int, dirs: np.ndarray) -> np.ndarray:
    """``_dyn_rows`` for any direction rows ``dirs`` (uncached: a turned polygon)."""
    B = diff_matrix(spec, r) if t_ns is None else _rows_at(spec, t_ns, r)
    return np.vstack(
        [_two_axis_rows(np.repeat(dirs[None, i], B.shape[0], 0), B) for i in range(len(dirs))]
    )


def _with_end(t: np.ndarray, end: float) -> np.ndarray:
    """``np.unique(np.append(t, end))``; for strictly increasing ``t`` (the sample grid) by
    inserting ``end`` in place."""
    if len(t) > 1 and not (t[1:] > t[:-1]).all():
        return np.unique(np.append(t, end))
    i = int(np.searchsorted(t, end))
    if i < len(t) and t[i] == end:
        return t.copy()
    if end != end:  # NaN sorts last in np.unique
        i = len(t)
    return np.concatenate([t[:i], [end], t[i:]])


def build_qp(pb: PlanProblem) -> QP:
    """Build the QP matrices for one plan problem (pure; see the module docstring)."""
    spec = pb.spec
    m = spec.n_ctrl
    nv = 2 * m
    init = np.asarray(pb.init, float).reshape(-1, 2)
    if init.shape[0] < 1:
        raise QPBuildError("init: need at least the position")
    if init.shape[0] > spec.degree:
        raise QPBuildError(f"init: {init.shape[0]} orders for a degree-{spec.degree} spline")
    if not np.isfinite(init).all():
        raise QPBuildError("init: non-finite state")
    origin = init[0].copy()
    v0 = init[1] if init.shape[0] > 1 else np.zeros(2)
    t0 = float(pb.t0_s)
    H = spec.horizon_s
    meta: dict = {}

    # ---- cost -------------------------------------------------------------------------------
    Pm = _cost_both(spec, pb.order, float(pb.w_lower), float(pb.w_upper)).copy()
    c = np.zeros(nv)
    for t_g, g, w in pb.goals:
        row = sample_matrix(spec, [t_g - t0], 0)[0]
        gg = np.asarray(g, float) - origin
        blk = 2.0 * w * np.outer(row, row)
        Pm[:m, :m] += blk
        Pm[m:, m:] += blk
        c[:m] -= 2.0 * w * gg[0] * row
        c[m:] -= 2.0 * w * gg[1] * row
    if pb.end_velocity is not None:
        v_end, w = pb.end_velocity
        row = _exact_row(spec, H, 1)
        blk = 2.0 * w * np.outer(row, row)
        Pm[:m, :m] += blk
        Pm[m:, m:] += blk
        c[:m] -= 2.0 * w * v_end[0] * row
        c[m:] -= 2.0 * w * v_end[1] * row

    t_k = np.asarray(pb.sample_t_s, float).reshape(-1)
    regs = pb.regions if pb.region_mode != "none" and len(pb.regions) else []
    if len(regs) and len(regs) != len(t_k):
        raise QPBuildError(f"regions: {len(regs)} for {len(t_k)} sample times")
    dt_k = t_k - t0
    B0 = _samples(spec, dt_k, 0) if len(t_k) else np.zeros((0, m))

    # Stacked region rows (relative coordinates), shared by cost and constraints.
    if regs:
        rset = RegionSet.from_regions(regs)
        k_of, slot = np.nonzero(rset.valid)
        ra = rset.A[k_of, slot]
        shift = ra @ origin
        rb = rset.b[k_of, slot] - shift
        rs = rb - rset.shrink[k_of, slot]
        rsrc = rset.src[k_of, slot]
        rp = rset.p - origin
    else:
        k_of = slot = np.zeros(0, int)
        ra = np.zeros((0, 2))
        rb = rs = np.zeros(0)
        rsrc = np.zeros(0, np.uint8)
        rp = np.zeros((0, 2))

    if pb.obs_weight > 0 and len(rb):
        _add_obstacle_cost(pb, Pm, c, B0, k_of, ra, rb, rsrc, rp)
    if pb.ridge:
        Pm[np.diag_indices(nv)] += pb.ridge

    # ---- equalities (rows; the matrix is laid out below, with the slack columns) -----------
    rows_1 = [_initial_rows(spec, init.shape[0])]  # per-axis rows; both axes stacked below
    rhs_1 = [init - np.vstack([origin, np.zeros((init.shape[0] - 1, 2))])]
    for t_w, p_w, v_w in pb.waypoints:
        tr = float(t_w) - t0
        if not 0.0 < tr <= H + 1e-9:
            raise QPBuildError(f"waypoint at t={t_w}: outside the horizon")
        rows_1.append(sample_matrix(spec, [tr], 0))
        rhs_1.append((np.asarray(p_w, float) - origin)[None])
        if v_w is not None:
            rows_1.append(sample_matrix(spec, [tr], 1))
            rhs_1.append(np.asarray(v_w, float).reshape(1, 2))
    per_axis = np.vstack(rows_1) if len(rows_1) > 1 else rows_1[0]
    b = (np.vstack(rhs_1) if len(rhs_1) > 1 else rhs_1[0]).reshape(-1)

    # ---- inequalities -----------------------------------------------------------------------
    dirs, fac = _dirs(pb.limit_dirs)
    yaw = float(pb.limit_yaw_rad)
    if yaw:
        dirs = _turned(dirs, yaw)

    def dyn_rows(t_ns: bytes | None, r: int) -> np.ndarray:
        return (
            _dyn_rows_along(spec, t_ns, r, dirs) if yaw else _dyn_rows(spec, t_ns, r, pb.limit_dirs)
        )

    lims = [None if lim is None else float(lim) for lim in pb.limits]
    v_lim = lims[0] if lims else None
    v_reach = max(_speed_bound(v_lim, pb.limit_dirs), float(np.hypot(*v0))) if v_lim else None
    g_parts, lo_parts, hi_parts = [], [], []

    # Segment of each region row in G, per slack group (neighbour / map), for the soft variants.
    seg_k = segment_of(spec, np.maximum(dt_k, 0.0)) if len(t_k) else np.zeros(0, int)
    # Neighbour slack groups: one per sample on the first segment, one per segment after. A slack
    # relaxes every row of its group by the same amount, so with one per segment a row the state
    # could not meet late in the first second loosened every neighbour row of that second
    # (measured on circle-8: plans 0.2 m inside neighbour rows at 0.5 s, then a contact).
    nb_group = np.where(seg_k == 0, np.arange(len(seg_k)), len(seg_k) + seg_k)
    nb_rows = map_rows = (np.zeros(0, int), np.zeros(0, int))  # (rows of G, slack groups)
    if len(regs) and pb.region_mode == "samples":
        G_r, h_r, kept = _sample_region_rows(pb, B0, dt_k, k_of, ra, rs, v0, init, v_reach)
        nb_rows, map_rows = _slack_rows(
            0, rsrc[kept] == SRC_NEIGHBOUR, k_of[kept], seg_k, nb_group, slot[kept]
        )
        g_parts.append(G_r)
        hi_parts.append(h_r)
        lo_parts.append(-np.inf)
        meta["rows_region"] = len(h_r)
    elif len(regs) and pb.region_mode == "hull":
        # Map rows on the Bezier points of every segment but the first; neighbour rows at their
        # sample times (a neighbour row holds only at its time: asking a whole 1 s segment to
        # respect the neighbour's rows of all its samples is routinely infeasible when robots
        # cross). The first segment's map rows go at its samples, with the guard: its Bezier
        # points are nearly fixed by the state, so hull rows there made the QP infeasible
        # whenever a fast robot's regions moved (aerial robots beside obstacles), and the robot
        # only ever flies the first plan period of it before the next plan (0.1 s samples: a
        # chord error of a tau^2/8, ~3 mm at 2.5 m/s^2).
        nb = rsrc == SRC_NEIGHBOUR
        at_samples = nb | (seg_k[k_of] == 0)
        off = ~at_samples
        G_r, h_r = _hull_region_rows(pb, dt_k, k_of[off], ra[off], rs[off], v_reach)
        k_s = k_of[at_samples]
        G_n, h_n, kept = _sample_region_rows(
            pb, B0, dt_k, k_s, ra[at_samples], rs[at_samples], v0, init, v_reach
        )
        nb_rows, map_rows = _slack_rows(
            len(h_r), nb[at_samples][kept], k_s[kept], seg_k, nb_group, slot[at_samples][kept]
        )
        g_parts += [G_r, G_n]
        hi_parts += [h_r, h_n]
        lo_parts += [-np.inf, -np.inf]
        meta["rows_region"] = len(h_r) + len(h_n)
    else:
        meta["rows_region"] = 0
    meta["rows_region_total"] = int(len(rs))

    n_dyn = 0
    for r, lim in enumerate(lims, start=1):
        if lim is None or r > spec.degree:
            continue
        s_r = init[r] if r < init.shape[0] else None
        rate = lims[r] if r < len(lims) and lims[r] is not None else None
        if pb.dyn_mode == "hull":
            rows = dyn_rows(None, r)
            cp_count = m - r
            bound = np.full((cp_count, len(dirs)), lim * fac)
            if s_r is not None:
                first = np.abs(dirs @ s_r) * (1 + 1e-6) + 1e-9
                seg0 = min(cp_count, spec.degree - r + 1)
                bound[:seg0] = np.maximum(bound[:seg0], first[None, :])
            bnd = bound.T.reshape(-1)
        else:
            if pb.dyn_mode == "knots":
                tr = spec.knot_times()
            else:
                tr = dt_k[dt_k >= -1e-9][:: max(1, int(pb.dyn_stride))]
                tr = _with_end(tr, H) if len(tr) else spec.knot_times()
            tr = tr[(tr >= 0.0) & (tr <= H + 1e-9)]
            if s_r is not None:
                tr = tr[tr > 1e-9]  # the state fixes this order at t0
            if len(tr) == 0:
                continue
            rows = dyn_rows(_ns_key(tr), r)
            bound = np.full((len(tr), len(dirs)), lim * fac)
            if s_r is not None:
                # The state may exceed the limit (disturbance): allow it to come down at the
                # next order's limit instead of making the QP infeasible.
                decay = 0.5 * (rate if rate is not None else lim) * fac
                first = np.abs(dirs @ s_r)[None, :] - decay * tr[:, None]
                bound = np.maximum(bound, first + 1e-9)
            bnd = bound.T.reshape(-1)
        g_parts.append(rows)
        hi_parts.append(bnd)
        lo_parts.append(-bnd)
        n_dyn += len(bnd)
    meta["rows_dyn"] = n_dyn
    meta["rows_eq"] = 2 * len(per_axis)

    # ---- slack variables and layout ---------------------------------------------------------
    # Soft region rows (see _slack_layout): one slack column per used group after the control
    # points, its bounds as rows after the others. Everything is written into its final place.
    groups = [
        (w, rows, cap)
        for w, rows, cap in (
            (pb.nb_slack_weight, nb_rows, 10.0),
            (pb.map_slack_weight, map_rows, pb.map_slack_max_m),
        )
        if w > 0 and len(rows[0])
    ]
    r_i, c_i, w_s, caps = _slack_layout(groups, nv)
    n_new = len(w_s)
    n_x = nv + n_new
    n_g = sum(len(h) for h in hi_parts)
    G = np.zeros((n_g + n_new, n_x))
    h_l = np.empty(n_g + n_new)
    h_u = np.empty(n_g + n_new)
    at = 0
    for part, lo, hi in zip(g_parts, lo_parts, hi_parts, strict=True):
        k = len(hi)
        G[at : at + k, :nv] = part
        h_l[at : at + k] = lo
        h_u[at : at + k] = hi
        at += k
    A = np.zeros((2 * len(per_axis), n_x))
    A[0::2, :m] = per_axis
    A[1::2, m:nv] = per_axis
    if n_new:
        P2 = np.zeros((n_x, n_x))
        P2[:nv, :nv] = Pm
        idx = nv + np.arange(n_new)
        P2[idx, idx] = 2.0 * w_s
        Pm = P2
        c = np.concatenate([c, 10.0 * w_s])  # linear part: 10 w per m of intrusion
        G[r_i, c_i] = -1.0
        G[n_g + np.arange(n_new), idx] = 1.0  # the bounds as rows (keep PIQP well scaled)
        h_l[n_g:] = 0.0
        h_u[n_g:] = caps
    meta["slack_vars"] = n_new
    return QP(
        P=Pm,
        c=c,
        A=A,
        b=b,
        G=G,
        h_l=h_l,
        h_u=h_u,
        x_l=None,
        x_u=None,
        spec=spec,
        t0_s=t0,
        origin=origin,
        meta=meta,
    )


def _slack_layout(groups, nv: int):
    """Slack columns of the soft rows: (rows of G, their columns, weight and cap per column).

    Soft rows are ``a . x <= b + s_j`` with one slack ``0 <= s_j <= cap`` per group; ``build_qp``
    writes the columns, an exact penalty (``10 w`` per m plus ``w s^2`` for a unique minimiser)
    and the bounds (as rows) into place. Why: a neighbour row can be impossible to meet (the
    other robot came closer than its prediction said, or both are already too close to brake
    apart within the limits), and so can a map row of the first segment (in hull mode its Bezier
    points are nearly fixed by the state, and a region rebuilt around a new plan can leave one
    outside). Hard rows then make the whole QP infeasible and the planner falls back to plans
    that ignore constraints the soft QP still weighs (measured: a firefly whose hull QP went
    infeasible beside an obstacle flew 0.7 s of relaxed fallback plans into a waffle). With a
    weight far above any multiplier of the feasible problem the soft QP returns the hard solution
    whenever that exists, and otherwise the plan that intrudes least. Neighbour groups: per
    neighbour and sample on the first segment, per neighbour and segment after (``_slack_rows``);
    map rows are soft only on the first segment and by at most ``map_slack_max_m`` (a plan that
    needs more, a timed waypoint behind a wall, must stay infeasible), with a higher weight: a
    wall does not move out of the way.

    ``groups``: (weight, (rows of G, slack groups), cap in m); one column per group id that has
    rows, in id order, after the ``nv`` plain variables."""
    if not groups:
        z = np.zeros(0)
        return np.zeros(0, int), np.zeros(0, int), z, z
    r_i, c_i, w, caps = [], [], [], []
    n_used = 0
    for wt, (rows, g), cap in groups:
        # np.unique(g, return_inverse=True) for small non-negative ids: the sorted ids, and each
        # row's index among them.
        top = int(g.max())
        if top == 0:
            used, col_of = 1, np.zeros(len(g), int)
        else:
            present = np.zeros(top + 1, bool)
            present[g] = True
            rank = np.cumsum(present)
            used = int(rank[-1])
            col_of = rank[g] - 1
        r_i.append(rows)
        c_i.append(nv + n_used + col_of)
        w.append(np.full(used, float(wt)))
        caps.append(np.full(used, float(cap)))
        n_used += used
    if len(groups) == 1:
        return r_i[0], c_i[0], w[0], caps[0]
    return tuple(np.concatenate(x) for x in (r_i, c_i, w, caps))


def _slack_rows(
    first: int,
    is_nb: np.ndarray,
    k: np.ndarray,
    seg_k: np.ndarray,
    nb_group: np.ndarray,
    col: np.ndarray,
) -> tuple[tuple, tuple]:
    """Slack assignments ``(rows of G, groups)`` of region rows ``first, first + 1, ...``
    (``is_nb``: a neighbour row; ``k``: its sample; ``col``: its column, one per neighbour as
    ``contract`` lays them out): every neighbour row, in its time group ``nb_group`` *and* its
    neighbour's own group; the map rows of the first segment only (group 0, see
    ``_slack_layout``).

    One slack per neighbour: with one per time group for all neighbours, a crowd whose rows could
    not all be met (a firefly with 12 neighbours around it) loosened every row of that time by the
    same amount, including the one toward the robot straight ahead, which the plan then ran into
    at full speed (measured in intersection-aerial-13: plans 0.3-0.5 m inside a neighbour's row
    for a second before a contact)."""
    i = first + np.arange(len(k))
    on_map = ~is_nb & (seg_k[k] == 0)
    n_col = int(col.max()) + 1 if len(col) else 1
    return (
        (i[is_nb], nb_group[k[is_nb]] * n_col + col[is_nb]),
        (i[on_map], np.zeros(int(on_map.sum()), int)),
    )


def _sample_region_rows(pb, B0, dt_k, k_of, ra, rs, v0, init, v_reach):
    """``a . x(t_k) <= b_safe`` for the rows the robot can reach by t_k."""
    dt_row = dt_k[k_of]
    ok = dt_row >= -1e-9
    if v_reach is not None:
        lims = pb.limits
        a_lim = lims[1] if len(lims) > 1 and lims[1] is not None else None
        reach = v_reach * np.maximum(dt_row, 0.0)
        if a_lim is not None:
            a_reach = _speed_bound(a_lim, pb.limit_dirs)
            acc0 = float(np.hypot(*init[2])) if init.shape[0] > 2 else 0.0
            a_reach = max(a_reach, acc0)
            reach = np.minimum(reach, np.hypot(*v0) * dt_row + 0.5 * a_reach * dt_row**2)
        ok &= rs <= reach + pb.reach_margin_m
    # Guard: near t0 the state dictates x(t); a row that even the hardest braking away from it
    # cannot meet would only make the QP infeasible, so it is relaxed to "no deeper than braking
    # allows". (Relaxing it to the coasting point instead let robots creep into each other: a
    # neighbour row hit at speed was re-relaxed every cycle.) Braking reach along -a over dt:
    # order 2 (free initial acceleration) a_max dt^2/2, order >= 3 (acceleration given, jerk
    # limited) j_max dt^3/6; half of it, since the spline cannot brake bang-bang.
    ra_ok, dt_ok = ra[ok], dt_row[ok]
    hu = rs[ok]  # a copy (boolean index)
    early = dt_ok < pb.guard_s
    if early.any():
        dt_e = dt_ok[early]
        a0 = init[2] if init.shape[0] > 2 else np.zeros(2)
        coast = v0[None, :] * dt_e[:, None] + 0.5 * a0[None, :] * dt_e[:, None] ** 2
        lims = pb.limits
        if init.shape[0] > 2:
            j_lim = lims[2] if len(lims) > 2 and lims[2] is not None else 0.0
            brake = 0.5 * j_lim * dt_e**3 / 6.0
        else:
            a_lim = lims[1] if len(lims) > 1 and lims[1] is not None else 0.0
            brake = 0.5 * a_lim * dt_e**2 / 2.0
        floor = np.einsum("ij,ij->i", ra_ok[early], coast) - brake + 1e-6
        hu[early] = np.maximum(hu[early], floor)
    G = _two_axis_rows(ra_ok, B0[k_of[ok]])
    return G, hu, ok


def _hull_region_rows(pb, dt_k, k_of, ra, rs, v_reach):
    """Each segment's Bezier control points inside the regions of that segment's samples.

    The convex hull of a segment's Bezier points contains the segment, so the continuous curve
    stays in the intersection of those regions (the paper's future work). Bezier points are
    per segment (linear in the segment's B-spline points), unlike the B-spline points, each of
    which would have to lie in the regions of ``d + 1`` segments (about the whole horizon).

    ``hull_samples``: how many of the segment's samples (spread over it) give their map rows.
    Every static region is obstacle-free, so one region already makes the segment safe against
    the map; intersecting all of them (0, the literal reading) is safe too but much tighter: on
    the bench grid it needed the relaxed fallback in 22 of 960 hull cycles, one region in none.
    One region: the segment's middle sample's, since in hull mode the preparation phase builds
    one corridor per segment (``regions.build_corridor_regions``) for a plan start that may be a
    cycle off this one, and the middle sample lies in the right corridor either way. Neighbour
    rows are applied at their own samples either way (``build_qp``).
    """
    spec = pb.spec
    m, d = spec.n_ctrl, spec.degree
    C = bezier_matrix(d)
    seg_k = segment_of(spec, np.maximum(dt_k, 0.0))
    seg_row = seg_k[k_of]
    valid = dt_k[k_of] >= -1e-9
    # Reach of each B-spline point: p0 is a convex combination of P_0..P_d and consecutive points
    # differ by at most v_reach*dt (the hull velocity limits); Bezier points via |C|.
    i_all = np.arange(m)
    spread = np.where(i_all <= d, np.maximum(i_all, d - i_all), i_all)
    rho_b = spread * spec.dt_s * (v_reach if v_reach is not None else np.inf)
    g_rows, h = [], []
    abs_c = _abs_bezier(d)
    for j in range(spec.n_seg):
        rho_q = abs_c @ rho_b[j : j + d + 1] + pb.reach_margin_m  # per Bezier point
        in_seg = seg_row == j
        if pb.hull_samples > 0:
            ks = np.flatnonzero(seg_k == j)
            if len(ks) > pb.hull_samples:
                if pb.hull_samples == 1:  # the middle: robust to a shifted t0
                    pick = ks[len(ks) // 2 : len(ks) // 2 + 1]
                else:
                    pick = ks[np.round(np.linspace(0, len(ks) - 1, pb.hull_samples)).astype(int)]
                in_seg &= np.isin(k_of, pick)
        sel = valid & in_seg & (rs <= rho_q.max())  # rows no Bezier point can reach go
        a_j, b_j = _irredundant(ra[sel], rs[sel]) if sel.sum() > 6 else (ra[sel], rs[sel])
        if not len(b_j):
            continue
        keep = b_j[None, :] <= rho_q[:, None]  # (d+1) x rows
        pi, ri = np.nonzero(keep)
        row = np.zeros((len(pi), 2 * m))
        row[:, j : j + d + 1] = a_j[ri, :1] * C[pi]
        row[:, m + j : m + j + d + 1] = a_j[ri, 1:2] * C[pi]
        g_rows.append(row)
        h.append(b_j[ri])
    if not g_rows:
        return np.zeros((0, 2 * m)), np.zeros(0)
    return np.vstack(g_rows), np.concatenate(h)


@lru_cache(maxsize=16)
def _abs_bezier(degree: int) -> np.ndarray:
    out = np.abs(bezier_matrix(degree))
    out.setflags(write=False)
    return out


def _irredundant(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop rows of ``{x : a x <= b}`` (relative coordinates) implied by the others.

    Rows with ``b > 0`` (the origin strictly inside): ``a_i/b_i`` are dual points, and a row is
    needed iff its dual point is a vertex of the hull of all dual points and the origin (parallel
    rows: the tighter one lies farther out). Rows with ``b <= 0`` are kept as they are (the origin
    is not interior; no cheap exact test).
    """
    if len(b) <= 3:
        return a, b
    pos = b > 1e-9
    n_pos = int(pos.sum())
    if n_pos < 3:
        return a, b
    dual = a[pos] / b[pos, None]
    try:
        vertices = _hull_vertices_2d(np.vstack([dual, np.zeros((1, 2))]))
    except Exception:  # collinear or degenerate dual set: keep everything
        return a, b
    verts = vertices[vertices < n_pos]
    keep = ~pos
    keep[np.flatnonzero(pos)[verts]] = True
    return a[keep], b[keep]


def _hull_vertices_2d(points: np.ndarray) -> np.ndarray:
    """``ConvexHull(points).vertices`` (2D). scipy's private ``_Qhull`` skips the arrays the
    public class derives, but a private layout can change with any scipy release."""
    return ConvexHull(points).vertices


def _add_obstacle_cost(pb, Pm, c, B0, k_of, ra, rb, rsrc, rp) -> None:
    """Gauss-Newton quadratic of ``phi(s) = w |v| tau exp(-K_p (s - rho))`` per nearby row."""
    s0 = rb - np.einsum("ij,ij->i", ra, rp[k_of]) - pb.own_radius_m  # clearance at p_k
    # Only obstacles "inside the region" (the paper: the rest is accounted for by the region):
    # here, rows whose obstacle comes within rho of the robot-sized safe region at p_k. Applied to
    # every nearby row, the cost made plans wait far from a wall they had to approach.
    sel = (rsrc == SRC_OBSTACLE) & (s0 < pb.obs_rho_m)
    if not np.any(sel):
        return
    kp = pb.obs_kp
    # Cap the exponent so a plan already inside the threshold gets a strong, finite push.
    expo = np.minimum(-kp * (s0[sel] - pb.obs_rho_m), 4.0)
    ds = pb.tau_s * (
        np.ones(len(rp))
        if pb.ref_speed_mps is None
        else np.asarray(pb.ref_speed_mps, float).reshape(-1)
    )
    phi = pb.obs_weight * ds[k_of[sel]] * np.exp(expo)
    d1 = -kp * phi
    # Curvature |phi'|/L instead of phi'' = K_p |phi'|: the exact Taylor model of a decreasing
    # exponential has its minimum only 1/K_p beyond the linearisation point, which pins the plan
    # to the previous one (in closed loop a robot stalled a metre short of a wall); with |phi'|/L
    # the model keeps pushing outward for L metres and stays convex.
    d2 = -d1 / pb.obs_span_m
    a = ra[sel]
    w = _two_axis_rows(a, B0[k_of[sel]])  # rows: d s / d x = -w
    x0 = np.einsum("ij,ij->i", a, rp[k_of[sel]])
    Pm += (w * d2[:, None]).T @ w
    c += w.T @ (-d1 - d2 * x0)
