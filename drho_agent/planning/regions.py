"""Safe convex regions along the previous plan (paper §Moving volume, §Hyperplane; DESIGN §5).

A ``Region`` is the polygon ``{x : A x <= b}`` around the reference point ``p`` (the previous plan
at the sample time ``t_s``). Rows come from three sources (``src``): 0 a map obstacle, 1 a
neighbour robot, 2 the sensing-range bound. ``b`` is before the robot-radius shrink (what Diag
records and plots draw); the QP uses ``b_safe = b - shrink``.

Two phases, as in the RTI split of the agent:

- ``build_static_regions`` (preparation, along the last plan): per sample, obstacles nearest
  first; each adds its supporting halfspace facing ``p_k`` (the extended edge of a box face, the
  tangent of a circle, the perpendicular at a corner) unless a row already in the region has the
  whole obstacle on its far side; bounded by a box of half-side ``range_m`` around ``p_k``.
  Vectorised over samples: one numpy pass per rank of the nearest-first order.
- ``contract`` (feedback, with the latest predictions): each predicted neighbour, inflated to its
  rotation-free footprint, that enters the region adds its supporting hyperplane facing ``p_k``;
  then every row is moved inward by the robot's own radius.

A row can only be skipped when one existing row separates the whole obstacle: a sufficient test
(an obstacle just outside a corner of the polygon still adds a row); it never makes a region unsafe,
only sometimes smaller than necessary. Past ``max_obstacles`` rows, the range box shrinks
to the square inscribed in the disc that reaches the nearest obstacle left out, so a capped region
is still safe.

Both phases return a ``RegionSet``: the K regions as padded arrays (what the QP builder consumes
without a Python loop), which also indexes and iterates as ``Region`` objects.

Degenerate cases (documented choices, never an exception):

- ``p_k`` inside an obstacle: the row passes through ``p_k`` with the obstacle's exit normal (the
  plan may not go deeper; the obstacle is then only partly excluded, which nothing can avoid).
- a row that the radius shrink would move past ``p_k`` (the robot already closer than its radius):
  shrunk only to ``p_k`` ("no closer than now"), so every static row keeps ``p_k`` feasible.
- ``p_k`` closer to a neighbour than the sum of the two sizes (configuration-space overlap, the two
  predictions conflict): split the difference: the separating line is put where each robot gives
  way by half the overlap; the other robot, running the same rule, yields the other half. If that
  empties the region, those neighbour rows fall back to passing through ``p_k``.
- the previous plan passing through a neighbour (the normal facing the neighbour flips between
  consecutive samples): the normal of the last sample before the flip is kept, so the robot is
  asked to stay on its side instead of jumping to the far side.

All lengths m, times s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from drho_agent.tracking.robot_size import Footprint
from protocol.geometry import Circle, ConvexPolygon

SRC_OBSTACLE = 0
SRC_NEIGHBOUR = 1
SRC_RANGE = 2

_BOX_DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])


@dataclass(eq=False)
class Region:
    """``{x : A x <= b - shrink}`` around ``p`` at time ``t_s`` (see the module docstring)."""

    t_s: float
    p: np.ndarray
    A: np.ndarray
    b: np.ndarray
    src: np.ndarray
    shrink: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.p = np.asarray(self.p, float).reshape(2)
        self.A = np.asarray(self.A, float).reshape(-1, 2)
        self.b = np.asarray(self.b, float).reshape(-1)
        self.src = np.asarray(self.src, np.uint8).reshape(-1)
        if self.shrink is None:
            self.shrink = np.zeros(self.b.shape)
        self.shrink = np.asarray(self.shrink, float).reshape(-1)

    @property
    def b_safe(self) -> np.ndarray:
        return self.b - self.shrink

    def __len__(self) -> int:
        return int(self.b.size)

    def contains(self, x, safe: bool = True, tol: float = 1e-9) -> bool:
        """Whether point ``x`` satisfies every row (``safe``: after the shrink)."""
        rhs = self.b_safe if safe else self.b
        return bool(np.all(self.A @ np.asarray(x, float).reshape(2) <= rhs + tol))


class RegionSet(Sequence):
    """K regions stored as padded arrays (the vectorised form both phases and the QP use).

    ``t`` (K), ``p`` (K x 2), ``A`` (K x R x 2), ``b``/``shrink`` (K x R), ``src`` (K x R) and
    ``valid`` (K x R: which of the R slots hold a row). Indexing or iterating yields ``Region``
    objects with only the valid rows, so a ``RegionSet`` can be used like ``list[Region]``.
    """

    def __init__(self, t, p, A, b, src, valid, shrink=None) -> None:
        self.t = np.asarray(t, float).reshape(-1)
        self.p = np.asarray(p, float).reshape(-1, 2)
        self.A = np.asarray(A, float)
        self.b = np.asarray(b, float)
        self.src = np.asarray(src, np.uint8)
        self.valid = np.asarray(valid, bool)
        self.shrink = np.zeros(self.b.shape) if shrink is None else np.asarray(shrink, float)

    @classmethod
    def from_regions(cls, regions: Sequence[Region]) -> RegionSet:
        if isinstance(regions, RegionSet):
            return regions
        n_k = len(regions)
        n_r = max((len(r) for r in regions), default=0)
        A = np.zeros((n_k, n_r, 2))
        b = np.zeros((n_k, n_r))
        src = np.zeros((n_k, n_r), np.uint8)
        shrink = np.zeros((n_k, n_r))
        valid = np.zeros((n_k, n_r), bool)
        for k, r in enumerate(regions):
            n = len(r)
            A[k, :n], b[k, :n], src[k, :n], shrink[k, :n] = r.A, r.b, r.src, r.shrink
            valid[k, :n] = True
        return cls([r.t_s for r in regions], [r.p for r in regions], A, b, src, valid, shrink)

    @property
    def b_safe(self) -> np.ndarray:
        return self.b - self.shrink

    def take(self, idx, times=None) -> RegionSet:
        """The regions at indices ``idx`` (optionally re-stamped with ``times``)."""
        idx = np.asarray(idx, int)
        t = self.t[idx] if times is None else times
        return RegionSet(
            t,
            self.p[idx],
            self.A[idx],
            self.b[idx],
            self.src[idx],
            self.valid[idx],
            self.shrink[idx],
        )

    def __len__(self) -> int:
        return int(self.t.size)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return [self[i] for i in range(*k.indices(len(self)))]
        if k < 0:
            k += len(self)
        if not 0 <= k < len(self):
            raise IndexError(k)
        v = self.valid[k]
        return Region(
            self.t[k], self.p[k], self.A[k][v], self.b[k][v], self.src[k][v], self.shrink[k][v]
        )

    def __iter__(self):
        return (self[k] for k in range(len(self)))

    def packed(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The valid rows of every region flattened in order, for compact messages: per-region
        row counts (K), rows ``[a_x, a_y, b]`` (sum of counts x 3) and their sources. One
        vectorised pass (a Region object per cycle and region cost ~1 ms per plan cycle)."""
        counts = self.valid.sum(axis=1).astype(np.int32)
        rows = np.concatenate([self.A[self.valid], self.b[self.valid][:, None]], axis=1)
        return counts, rows, self.src[self.valid]


def _unit_rows(d: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    out = d / np.maximum(n, 1e-12)
    tiny = n[..., 0] < 1e-12
    if np.any(tiny):
        out[tiny] = (1.0, 0.0)
    return out


def _obstacle_rows(obs, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Supporting halfspace facing each point (K x 2, K), and signed distances (K)."""
    if isinstance(obs, Circle):
        a = _unit_rows(obs.centre - pts)
        dist = np.linalg.norm(obs.centre - pts, axis=1)
        sd = dist - obs.radius
        b = a @ obs.centre - obs.radius
        inside = sd < 0
        if np.any(inside):
            b[inside] = np.einsum("ij,ij->i", a[inside], pts[inside])
        return a, b, sd
    if isinstance(obs, ConvexPolygon):
        v = obs.vertices
        nrm, off = obs.halfplanes
        seg = np.roll(v, -1, axis=0) - v
        ap = pts[:, None, :] - v[None]
        t = np.clip((ap * seg).sum(-1) / np.maximum((seg * seg).sum(-1), 1e-24), 0.0, 1.0)
        q_all = v[None] + t[..., None] * seg[None]
        d2 = ((q_all - pts[:, None, :]) ** 2).sum(-1)
        idx = np.argmin(d2, axis=1)
        q = q_all[np.arange(len(pts)), idx]
        dist = np.sqrt(d2[np.arange(len(pts)), idx])
        face = pts @ nrm.T - off
        inside = np.all(face <= 0.0, axis=1)
        a = _unit_rows(q - pts)
        b = np.min(a @ v.T, axis=1)
        sd = np.where(inside, -dist, dist)
        if np.any(inside):
            fi = np.argmax(face[inside], axis=1)
            a[inside] = -nrm[fi]
            b[inside] = np.einsum("ij,ij->i", a[inside], pts[inside])
        return a, b, sd
    raise TypeError(f"unsupported obstacle type {type(obs).__name__}")


def _support_min(obs, dirs: np.ndarray) -> np.ndarray:
    """``min_{x in obs} a . x`` for each direction (..., 2)."""
    if isinstance(obs, Circle):
        return dirs @ obs.centre - obs.radius * np.linalg.norm(dirs, axis=-1)
    return np.min(dirs @ obs.vertices.T, axis=-1)


def _bbox(obs) -> np.ndarray:
    if isinstance(obs, Circle):
        c, r = obs.centre, obs.radius
        return np.array([c[0] - r, c[1] - r, c[0] + r, c[1] + r])
    v = obs.vertices
    return np.r_[v.min(axis=0), v.max(axis=0)]


def _range_rows(pts: np.ndarray, range_m: float) -> tuple[np.ndarray, np.ndarray]:
    b = pts @ _BOX_DIRS.T + range_m  # K x 4
    return np.broadcast_to(_BOX_DIRS, (len(pts), 4, 2)), b


def range_regions(times_s: np.ndarray, points_k: np.ndarray, range_m: float) -> RegionSet:
    """Regions bounded by the sensing range only (no map yet)."""
    pts = np.asarray(points_k, float).reshape(-1, 2)
    a, b = _range_rows(pts, float(range_m))
    n_k = len(pts)
    return RegionSet(
        times_s, pts, a.copy(), b, np.full((n_k, 4), SRC_RANGE, np.uint8), np.ones((n_k, 4), bool)
    )


def build_static_regions(
    points_k: np.ndarray,
    obstacles_per_k: Sequence[Sequence],
    range_m: float,
    max_obstacles: int = 16,
    times_s: np.ndarray | None = None,
) -> RegionSet:
    """Static regions (preparation phase) around each reference point.

    ``points_k`` (K x 2, m): the previous plan at the sample times ``times_s`` (optional, only
    recorded). ``obstacles_per_k[k]``: candidate obstacles for sample k (the runtime's local-map
    query; any order, may repeat across samples). ``range_m``: half-side of the bounding box.
    ``max_obstacles`` caps the obstacle rows per region (nearest first);
    past the cap the range box shrinks so that the region still excludes every obstacle.
    Returns a ``RegionSet`` (a sequence of ``Region``).
    """
    pts = np.asarray(points_k, float).reshape(-1, 2)
    n_k = len(pts)
    t = np.full(n_k, np.nan) if times_s is None else np.asarray(times_s, float).reshape(-1)
    max_rows = int(max_obstacles)
    range_m = float(range_m)
    # Unique obstacles over all samples, and which sample may use which.
    uniq: dict[int, int] = {}
    obs_list: list = []
    same = all(o is obstacles_per_k[0] for o in obstacles_per_k) if n_k else True
    for lst in obstacles_per_k[:1] if same else obstacles_per_k:
        for o in lst:
            if id(o) not in uniq:
                uniq[id(o)] = len(obs_list)
                obs_list.append(o)
    n_o = len(obs_list)
    if n_o == 0 or max_rows <= 0 or n_k == 0:
        return range_regions(t, pts, range_m)
    if same:
        valid = np.ones((n_k, n_o), bool)
    else:
        valid = np.zeros((n_k, n_o), bool)
        for k, lst in enumerate(obstacles_per_k):
            for o in lst:
                valid[k, uniq[id(o)]] = True
    a = np.empty((n_k, n_o, 2))
    b = np.empty((n_k, n_o))
    sd = np.empty((n_k, n_o))
    for j, o in enumerate(obs_list):
        a[:, j], b[:, j], sd[:, j] = _obstacle_rows(o, pts)
    # Obstacles entirely outside the range box are skipped.
    bb = np.array([_bbox(o) for o in obs_list])  # n_o x 4 (xmin ymin xmax ymax)
    lo = pts - range_m
    hi = pts + range_m
    out_of_range = (
        (bb[None, :, 0] >= hi[:, None, 0])
        | (bb[None, :, 2] <= lo[:, None, 0])
        | (bb[None, :, 1] >= hi[:, None, 1])
        | (bb[None, :, 3] <= lo[:, None, 1])
    )
    cand = valid & ~out_of_range
    # sep[k, i, j]: row of obstacle i at sample k has all of obstacle j on its far side.
    supp = np.empty((n_k, n_o, n_o))
    for j, o in enumerate(obs_list):
        supp[:, :, j] = _support_min(o, a)
    sep = supp >= b[:, :, None] - 1e-9
    order = np.argsort(np.where(cand, sd, np.inf), axis=1, kind="stable")
    added = np.zeros((n_k, n_o), bool)
    count = np.zeros(n_k, int)
    first_left = np.full(n_k, np.inf)  # distance to the nearest obstacle left out by the cap
    ar = np.arange(n_k)
    for r in range(n_o):
        j = order[:, r]
        ok = cand[ar, j]
        if not np.any(ok):
            break  # sorted: every later rank is a non-candidate too
        covered = np.any(added & sep[ar, :, j], axis=1)
        need = ok & ~covered
        capped = need & (count >= max_rows)
        first_left = np.where(capped & np.isinf(first_left), sd[ar, j], first_left)
        take = need & ~capped
        added[ar, j] |= take
        count += take
    # Pack the chosen rows, nearest first, then the four range rows.
    n_r = int(count.max())
    sorted_added = np.take_along_axis(added, order, axis=1)
    slot = np.cumsum(sorted_added, axis=1) - 1
    kk, rr = np.nonzero(sorted_added)
    jj = order[kk, rr]
    A = np.zeros((n_k, n_r + 4, 2))
    B = np.zeros((n_k, n_r + 4))
    src = np.full((n_k, n_r + 4), SRC_OBSTACLE, np.uint8)
    ok_rows = np.zeros((n_k, n_r + 4), bool)
    A[kk, slot[kk, rr]] = a[kk, jj]
    B[kk, slot[kk, rr]] = b[kk, jj]
    ok_rows[kk, slot[kk, rr]] = True
    # Past the cap, the range box shrinks to the square inscribed in the disc that reaches the
    # nearest left-out obstacle (sorted nearest first, so it excludes every one left out).
    half = np.minimum(range_m, np.maximum(first_left, 0.0) / np.sqrt(2.0))
    box_a, box_b = _range_rows(pts, 0.0)
    box_b = box_b + half[:, None]
    A[:, n_r:] = box_a
    B[:, n_r:] = box_b
    src[:, n_r:] = SRC_RANGE
    ok_rows[:, n_r:] = True
    return RegionSet(t, pts, A, B, src, ok_rows)


def build_corridor_regions(
    points_k: np.ndarray,
    obstacles: Sequence,
    range_m: float,
    times_s: np.ndarray,
    t0_s: float,
    segment_s: float,
    max_obstacles: int = 16,
    lead: int = 2,
) -> RegionSet:
    """Hull mode: one region per spline segment, shared by that segment's samples, that contains
    the previous plan over the whole segment plus ``lead`` samples beyond its end.

    Why: a segment's Bezier hull must lie in one convex region. The region of a single point (the
    segment's first sample, ``build_static_regions``) ends where the tangents of two obstacles
    flanking a gap meet, short of the gap; the whole next second of the plan then has to fit
    before that apex, the plan built from it stops there too, and the next regions are built
    around the stopped plan: a fixed point (measured: a firefly hovered 45 s before the gap
    between a circle and a box). Seeding the region with the previous plan over the segment (a
    safe-flight-corridor seed, as corridor planners use for path segments) lets the new plan go at
    least as far as the old one, and the ``lead`` samples as far again as the time that passed.

    Per obstacle, the row is the candidate (its supporting halfspace facing one of the seed
    points) that leaves every seed point the most room; when no candidate has every seed point on
    its safe side (the old plan grazed the obstacle), the row facing the segment's first point is
    kept, as the point rule would. The box is the seed's bounding box grown by ``range_m``. More
    than ``cfg.safety.max_obstacles`` obstacles near a seed: that segment keeps the point rule
    (its range box shrinks to stay safe, which a corridor box cannot do as simply).
    ``t0_s``: the start of the plan the regions are for (segments are ``[t0 + j dt, ...)``).
    """
    pts = np.asarray(points_k, float).reshape(-1, 2)
    t = np.asarray(times_s, float).reshape(-1)
    n_k = len(pts)
    if n_k == 0:
        return build_static_regions(pts, [], range_m, max_obstacles, times_s=t)
    max_rows = int(max_obstacles)
    seg = np.floor((t - t0_s) / segment_s + 1e-9).astype(int)
    segs, seg_idx = np.unique(seg, return_inverse=True)  # sample -> row of the segment tables
    n_j = len(segs)
    # Seeds (n_j x S): each segment's samples plus ``lead``, padded by repeating the last one
    # (a repeated point changes no minimum), so every segment is handled in one numpy pass.
    first = np.searchsorted(seg_idx, np.arange(n_j))
    last = np.r_[first[1:], n_k] - 1
    stop = np.minimum(last + lead, n_k - 1)
    width = int(np.max(stop - first)) + 1
    seeds = np.minimum(first[:, None] + np.arange(width)[None, :], stop[:, None])
    sp = pts[seeds]  # n_j x S x 2
    lo = sp.min(axis=1) - range_m
    hi = sp.max(axis=1) + range_m
    uniq = list({id(o): o for o in obstacles}.values())
    n_o = len(uniq)
    A_j = np.zeros((n_j, n_o + 4, 2))
    B_j = np.zeros((n_j, n_o + 4))
    ok_j = np.zeros((n_j, n_o + 4), bool)
    use_point = np.zeros(n_j, bool)
    if n_o:
        a = np.empty((n_k, n_o, 2))
        b = np.empty((n_k, n_o))
        for j, o in enumerate(uniq):
            a[:, j], b[:, j], _ = _obstacle_rows(o, pts)
        bb = np.array([_bbox(o) for o in uniq])
        near = ~(
            (bb[None, :, 0] >= hi[:, None, 0])
            | (bb[None, :, 2] <= lo[:, None, 0])
            | (bb[None, :, 1] >= hi[:, None, 1])
            | (bb[None, :, 3] <= lo[:, None, 1])
        )
        use_point = near.sum(axis=1) > max_rows
        ca, cb = a[seeds], b[seeds]  # candidates: n_j x S(c) x n_o (x 2)
        # room[j, c, o, s]: how far seed point s is inside candidate row c of obstacle o.
        room = cb[..., None] - np.einsum("jcod,jsd->jcos", ca, sp)
        worst = room.min(axis=3)  # n_j x S x n_o
        best = worst.argmax(axis=1)  # n_j x n_o
        jj, oo = np.meshgrid(np.arange(n_j), np.arange(n_o), indexing="ij")
        pick = np.where(worst[jj, best, oo] >= 0.0, best, 0)
        A_j[:, :n_o] = ca[jj, pick, oo]
        B_j[:, :n_o] = cb[jj, pick, oo]
        ok_j[:, :n_o] = near
    A_j[:, n_o:] = _BOX_DIRS
    B_j[:, n_o:] = np.c_[hi[:, 0], hi[:, 1], -lo[:, 0], -lo[:, 1]]  # rows of _BOX_DIRS
    ok_j[:, n_o:] = True
    src_j = np.full((n_j, n_o + 4), SRC_OBSTACLE, np.uint8)
    src_j[:, n_o:] = SRC_RANGE
    out = RegionSet(t, pts, A_j[seg_idx], B_j[seg_idx], src_j[seg_idx], ok_j[seg_idx])
    if np.any(use_point):
        point_rs = build_static_regions(pts, [obstacles] * n_k, range_m, max_obstacles, times_s=t)
        idx = np.flatnonzero(use_point[seg_idx])
        width = max(out.A.shape[1], point_rs.A.shape[1])
        out = _pad(out, width)
        pr = _pad(point_rs, width)
        for name in ("A", "b", "src", "valid", "shrink"):
            getattr(out, name)[idx] = getattr(pr, name)[idx]
    return out


def _pad(rs: RegionSet, width: int) -> RegionSet:
    """The same regions with ``width`` row slots (extra slots invalid)."""
    extra = width - rs.A.shape[1]
    if extra <= 0:
        return rs
    rows = ((0, 0), (0, extra))
    return RegionSet(
        rs.t,
        rs.p,
        np.pad(rs.A, (*rows, (0, 0))),
        np.pad(rs.b, rows),
        np.pad(rs.src, rows),
        np.pad(rs.valid, rows),
        np.pad(rs.shrink, rows),
    )


def hold_at_contact(
    centres: np.ndarray, footprints: Sequence[Footprint], points: np.ndarray, own_radius_m: float
) -> np.ndarray:
    """Each neighbour's predicted centres (N x K x 2, m) held, from the first sample where its
    footprint would overlap this robot's reference point (``points``, K x 2) on, at its centre
    of the sample before: a neighbour that keeps its own share of the gap stops short of this
    robot instead of running through it, as the extrapolation of its past states says it would.
    Neighbours already overlapping at the first sample are left as predicted."""
    C = np.array(centres, float, copy=True)
    if not len(footprints) or C.shape[1] < 2:
        return C
    half = np.array([fp.half_m for fp in footprints])[:, None]
    free = np.linalg.norm(C - points[None], axis=-1) - half - float(own_radius_m)
    hit = free < 0.0
    first = np.where(hit.any(axis=1), np.argmax(hit, axis=1), -1)
    for j in np.flatnonzero(first > 0):
        C[j, first[j] :] = C[j, first[j] - 1]
    return C


def _nearest_on_swept_square(
    P: np.ndarray, S: np.ndarray, C: np.ndarray, half: np.ndarray
) -> np.ndarray:
    """The point nearest to ``P`` (K x 1 x 2) of each axis-aligned square of half-width ``half``
    (N) swept from ``S`` to ``C`` (K x N x 2); ``P`` itself where it lies inside (as clipping to
    one square gives). The swept square is the hull of both squares' corners; its boundary lies
    on the squares' edges and the corners' paths, all inside it, so the nearest point over those
    12 segments is the nearest point of the set. ``P`` is inside when some corner lies beyond
    the line through ``P`` normal to the way to that point."""
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
    off = corners[None, None, :, :] * half[None, :, None, None]  # 1 x N x 4 x 2
    a_s, a_c = S[:, :, None] + off, C[:, :, None] + off  # K x N x 4 x 2
    b_s, b_c = np.roll(a_s, -1, axis=2), np.roll(a_c, -1, axis=2)
    seg_a = np.concatenate([a_s, a_c, a_s], axis=2)  # edges at S, edges at C, corner paths
    seg_b = np.concatenate([b_s, b_c, a_c], axis=2)
    e = seg_b - seg_a
    w = P[:, :, None, :] - seg_a
    u = np.clip(
        np.einsum("knsd,knsd->kns", w, e) / np.maximum(np.einsum("knsd,knsd->kns", e, e), 1e-18),
        0.0,
        1.0,
    )
    q = seg_a + u[..., None] * e
    best = np.argmin(np.einsum("knsd,knsd->kns", q - P[:, :, None, :], q - P[:, :, None, :]), 2)
    q = np.take_along_axis(q, best[..., None, None], axis=2)[:, :, 0]
    n = q - P
    lowest = np.minimum(
        np.einsum("kncd,knd->knc", a_s, n).min(axis=2),
        np.einsum("kncd,knd->knc", a_c, n).min(axis=2),
    )
    inside = lowest < np.einsum("knd,knd->kn", np.broadcast_to(P, n.shape), n) - 1e-12
    return np.where(inside[..., None], np.broadcast_to(P, q.shape), q)


def brake_starts(
    centres: np.ndarray, times_s: np.ndarray, decel_mps2: float, window_s: float = math.inf
) -> np.ndarray:
    """Where each neighbour would be at each sample time (N x K x 2, m) had it begun braking at
    ``decel_mps2`` along its predicted path (``centres``, N x K x 2, at ``times_s``) at the first
    sample: the near end of the stretch of path it can be on then, if it neither speeds up beyond
    its prediction nor leaves its path. Its speed at the first sample is the path's first step.
    Samples more than ``window_s`` after the first keep the prediction itself (a zero sweep).

    Why: the prediction extrapolates the neighbour's past states, and a neighbour that brakes
    (it yields, or its own plan changed) lags it. Rows against the prediction alone then let this
    robot plan into the place the neighbour is still in (measured: circle-16, two discs on
    converging paths, each passing behind the other's predicted place, both braking at the
    margin, met by 0.7 mm)."""
    C = np.asarray(centres, float)
    t = np.asarray(times_s, float).reshape(-1)
    out = C.copy()
    if C.ndim != 3 or C.shape[1] < 2 or decel_mps2 <= 0.0:
        return out
    step = np.linalg.norm(np.diff(C, axis=1), axis=-1)  # N x K-1
    arc = np.concatenate([np.zeros((len(C), 1)), np.cumsum(step, axis=1)], axis=1)
    dt = t - t[0]
    v0 = step[:, 0] / max(t[1] - t[0], 1e-9)  # N
    t_stop = v0 / decel_mps2
    tt = np.minimum(dt[None, :], t_stop[:, None])
    s_min = np.minimum(v0[:, None] * tt - 0.5 * decel_mps2 * tt * tt, arc)
    swept = np.flatnonzero(dt <= window_s + 1e-9)
    # The point at arc length s_min on each polyline (np.interp, for all neighbours at once).
    s = s_min[:, swept]  # N x S
    seg = np.clip((arc[:, None, :] <= s[..., None]).sum(axis=-1) - 1, 0, C.shape[1] - 2)
    a0 = np.take_along_axis(arc, seg, axis=1)
    frac = (s - a0) / np.maximum(np.take_along_axis(step, seg, axis=1), 1e-12)
    p0 = np.take_along_axis(C, seg[..., None], axis=1)
    p1 = np.take_along_axis(C, seg[..., None] + 1, axis=1)
    out[:, swept] = p0 + np.clip(frac, 0.0, 1.0)[..., None] * (p1 - p0)
    return out


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Dot products of 2-vectors along the last axis (numpy's einsum costs more on these)."""
    return x[..., 0] * y[..., 0] + x[..., 1] * y[..., 1]


def contract(
    regions: Sequence[Region],
    centres: np.ndarray,
    footprints: Sequence[Footprint],
    own_radius_m: float,
    tilt_rad: float | np.ndarray = 0.0,
    share: float | np.ndarray = 1.0,
    map_margin_m: float = 0.0,
    until_s: float = math.inf,
    starts: np.ndarray | None = None,
) -> RegionSet:
    """Feedback phase: add neighbour rows, then shrink every row by ``own_radius_m`` (map obstacle
    rows by ``map_margin_m`` more: shapes fitted to LiDAR points end up to a ray spacing short at
    a wall's end, and tracking lags the plan by millimetres; without it fast robots grazed wall
    ends the plan cleared by exactly their radius).

    ``regions``: static regions (a ``RegionSet`` or a list of ``Region``), each with its
    reference point ``p`` and time ``t_s``. ``centres`` (N x K x 2, m): each neighbour's predicted
    centre at each region's time; ``footprints``: their rotation-free shapes. ``tilt_rad`` turns
    each neighbour row's normal clockwise (a fleet-wide convention that breaks head-on symmetry:
    the row gives way on the robot's left, so both veer left and pass each other on their right),
    one for all or one per neighbour; 0 is the paper's plain supporting hyperplane. ``share``: the
    fraction of the free gap between this robot (at ``p``) and the inflated neighbour that this
    robot may close, one for all or one per neighbour. 1 is the paper (the supporting hyperplane of
    the neighbour itself); 0.5 splits the gap as buffered Voronoi cells do, which is reciprocally
    safe when both robots predict each other well: two robots that both close the whole gap at
    once can meet in the middle, two that each close complementary shares cannot. ``until_s``:
    neighbour rows only in the regions of times up to this (s); later ones keep their static rows
    alone. ``starts`` (N x K x 2, m, optional): the footprint of neighbour j at region k is
    swept along the segment from ``starts[j, k]`` to ``centres[j, k]`` (where it may be if it
    brakes: ``brake_starts``), not placed at the centre alone. Returns a new ``RegionSet``; the
    input is not modified.
    """
    rs = RegionSet.from_regions(regions)
    n_k = len(rs)
    r_own = float(own_radius_m)
    n_nb = len(footprints)
    if n_k == 0:
        return rs
    centres = np.asarray(centres, float).reshape(n_nb, n_k, 2)
    pts = rs.p
    sa = rs.A
    sb = np.where(rs.valid, rs.b, np.inf)
    nb_a = np.zeros((n_k, n_nb, 2))
    nb_b = np.zeros((n_k, n_nb))
    take = np.zeros((n_k, n_nb), bool)
    if n_nb:
        C = centres.transpose(1, 0, 2)  # K x N x 2
        half = np.array([fp.half_m for fp in footprints])
        square = np.array([fp.kind == "square" for fp in footprints])
        P = pts[:, None, :]
        if starts is None:
            S, Cn = None, C
        else:  # the swept footprint: its centre nearest to P on the segment S -> C
            S = np.asarray(starts, float).reshape(n_nb, n_k, 2).transpose(1, 0, 2)
            seg = C - S
            len2 = _dot(seg, seg)
            u = np.clip(_dot(P - S, seg) / np.maximum(len2, 1e-18), 0.0, 1.0)
            Cn = S + u[..., None] * seg
        d = P - Cn
        dist_c = np.linalg.norm(d, axis=-1)
        q_circle = Cn + d * np.minimum(1.0, half / np.maximum(dist_c, 1e-12))[..., None]
        q_square = Cn + np.clip(d, -half[None, :, None], half[None, :, None])
        if S is not None and square.any():
            # Only the samples with a sweep (the first few): elsewhere that is the clip above.
            ks = np.flatnonzero((S != C).any(axis=(1, 2)))
            if ks.size:
                q_square[ks] = _nearest_on_swept_square(P[ks], S[ks], C[ks], half)
        q = np.where(square[None, :, None], q_square, q_circle)
        inside = np.linalg.norm(q - P, axis=-1) < 1e-9
        a = _unit_rows(np.where(inside[..., None], Cn - P, q - P))
        tilt = np.broadcast_to(np.asarray(tilt_rad, float), (n_nb,))
        if tilt.any():
            c, s = np.cos(tilt), np.sin(tilt)  # clockwise by each neighbour's tilt
            a = np.stack([c * a[..., 0] + s * a[..., 1], -s * a[..., 0] + c * a[..., 1]], -1)
        # The reference points come from the previous plan, which may pass *through* the
        # neighbour (it was planned before the neighbour was known, or its prediction moved). A
        # normal that flips between consecutive samples would then ask the robot to be on the
        # far side of the neighbour later: keep the last normal before the flip (the robot must
        # stay on its side). Normals that turn gradually (passing beside) follow.
        frozen = np.zeros((n_k, n_nb), bool)
        flip = _dot(a[1:], a[:-1]) < 0.0
        for j in np.flatnonzero(flip.any(axis=0)):  # rare: walk from the first flip on
            for k in range(int(np.argmax(flip[:, j])) + 1, n_k):
                if a[k, j] @ a[k - 1, j] < 0.0:
                    a[k, j] = a[k - 1, j]
                    frozen[k, j] = True

        def support(normals: np.ndarray, cj: np.ndarray) -> np.ndarray:
            """min over footprint j (centre cj, K x N x 2 broadcast) of normal . x."""
            l1 = np.abs(normals[..., 0]) + np.abs(normals[..., 1])
            return np.sum(normals * cj, axis=-1) - half * np.where(square, l1, 1.0)

        def support_swept(normals: np.ndarray) -> np.ndarray:
            """``support`` over footprint j swept from S to C: the smaller of its two ends."""
            out = support(normals, C)
            return out if S is None else np.minimum(out, support(normals, S))

        a_p = _dot(a, pts[:, None, :])
        gap = support_swept(a) - a_p
        nb_a = a
        nb_gap = gap
        # The free gap is gap - r_own (negative: overlap in configuration space). This robot may
        # close ``share`` of it; in an overlap each robot yields its share of the way out. A
        # frozen row (the old plan runs through the neighbour) asks the robot to stay put.
        free = gap - r_own
        nb_b = a_p + np.where(frozen, gap, r_own + np.where(free < 0.0, 0.5, share) * free)
        # Enters the (unshrunk) static region: no static row separates it; and within the
        # neighbour horizon (a region without a time, NaN, counts as within).
        dots = sa @ C.transpose(0, 2, 1)
        if S is not None:
            dots = np.minimum(dots, sa @ S.transpose(0, 2, 1))
        l1 = (np.abs(sa[..., 0]) + np.abs(sa[..., 1]))[..., None]
        sup = dots - half * np.where(square, l1, 1.0)
        enters = ~(sup >= sb[..., None] - 1e-9).any(axis=1) & ~(rs.t > until_s)[:, None]
        # Row of neighbour i against the footprint of neighbour j.
        dots_nb = nb_a @ C.transpose(0, 2, 1)
        if S is not None:
            dots_nb = np.minimum(dots_nb, nb_a @ S.transpose(0, 2, 1))
        l1_nb = (np.abs(nb_a[..., 0]) + np.abs(nb_a[..., 1]))[..., None]
        supp_nb = dots_nb - half * np.where(square, l1_nb, 1.0)
        sep = supp_nb >= nb_b[:, :, None] - 1e-9
        order = np.argsort(np.where(enters, nb_gap, np.inf), axis=1, kind="stable")
        ar = np.arange(n_k)
        for r in range(n_nb):
            j = order[:, r]
            ok = enters[ar, j]
            if not ok.any():
                break
            covered = (take & sep[ar, :, j]).any(axis=1)
            take[ar, j] |= ok & ~covered
        keep = take.any(axis=0)  # drop neighbour columns no region uses
        nb_a, nb_b, take = nb_a[:, keep], nb_b[:, keep], take[:, keep]
    A = np.concatenate([sa, nb_a], axis=1)
    b = np.concatenate([rs.b, nb_b], axis=1)
    n_nbk = nb_b.shape[1]
    src = np.concatenate([rs.src, np.full((n_k, n_nbk), SRC_NEIGHBOUR, np.uint8)], axis=1)
    valid = np.concatenate([rs.valid, take], axis=1)
    slack = b - np.einsum("krj,kj->kr", A, pts)
    static = src != SRC_NEIGHBOUR
    # Static rows never exclude p_k: shrink at most down to p_k.
    want = np.where(src == SRC_OBSTACLE, r_own + float(map_margin_m), r_own)
    shrink = np.where(static, np.clip(slack, 0.0, want), r_own)
    out = RegionSet(rs.t, pts, A, b, src, valid, shrink)
    conflict = np.flatnonzero((valid & ~static & (slack < r_own)).any(axis=1))
    if conflict.size:
        empty = conflict[
            ~_has_point(A[conflict], (b - shrink)[conflict], valid[conflict], pts[conflict])
        ]
        for k in empty:
            v = valid[k]
            if len(polygon(A[k][v], (b[k] - shrink[k])[v], pts[k], big_m=1e4)) < 3:
                nb = ~static[k]
                shrink[k, nb] = np.clip(slack[k, nb], 0.0, r_own)
    return out


def _has_point(
    A: np.ndarray, b: np.ndarray, valid: np.ndarray, start: np.ndarray, iters: int = 12
) -> np.ndarray:
    """Cheap non-emptiness witness per region (K x R rows): project the start point onto the most
    violated row a few times. True = a feasible point was found (False is inconclusive)."""
    x = start.copy()
    b = np.where(valid, b, np.inf)
    for _ in range(iters):
        viol = np.einsum("krj,kj->kr", A, x) - b
        worst = np.argmax(viol, axis=1)
        w = viol[np.arange(len(x)), worst]
        if (w <= 1e-9).all():
            break
        step = np.maximum(w, 0.0) + 1e-6
        x -= (step * (w > 1e-9))[:, None] * A[np.arange(len(x)), worst]
    return (np.einsum("krj,kj->kr", A, x) <= b + 1e-7).all(axis=1)


def polygon(A: np.ndarray, b: np.ndarray, centre: np.ndarray, big_m: float = 1e3) -> np.ndarray:
    """Vertices (CCW, n x 2) of ``{x : A x <= b}`` clipped to a box of ``big_m`` around ``centre``;
    an empty (0 x 2) array if the set is empty."""
    c = np.asarray(centre, float).reshape(2)
    poly = c + big_m * np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    for a_i, b_i in zip(np.asarray(A, float), np.asarray(b, float), strict=True):
        if len(poly) == 0:
            break
        poly = _clip(poly, a_i, b_i)
    return poly


def _clip(poly: np.ndarray, a: np.ndarray, b: float) -> np.ndarray:
    val = poly @ a - b
    ins = val <= 1e-12
    if np.all(ins):
        return poly
    if not np.any(ins):
        return np.zeros((0, 2))
    out = []
    n = len(poly)
    for i in range(n):
        j = (i + 1) % n
        if ins[i]:
            out.append(poly[i])
        if ins[i] != ins[j]:
            s = val[i] / (val[i] - val[j])
            out.append(poly[i] + s * (poly[j] - poly[i]))
    return np.array(out) if out else np.zeros((0, 2))
