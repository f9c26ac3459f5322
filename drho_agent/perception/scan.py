"""A LiDAR scan -> clusters of world points -> shapes -> local map (paper §Obstacle detection).

- Returns are grouped into clusters of consecutive rays. A cluster ends at a no-return ray (the
  paper) and at a range jump (two objects overlapping in angle), judged by the adaptive breakpoint
  rule: consecutive points further apart than ``r sin(step)/sin(lambda - step)`` plus a noise
  margin, i.e. a surface seen more obliquely than ``lambda`` is taken as a break. The threshold
  grows with range, as the gap between rays does.
- Motion compensation from the agent's own odometry history (never truth). The paper places
  each cluster with the robot pose at its median ray time (``"cluster"``); that errs by about
  yaw rate x half the cluster's duration x range at the cluster's ends: ~10 cm on a wall 4 m
  away while turning at 1.5 rad/s, enough to tilt and misplace walls (see bench-perception).
  The default ``"ray"`` places every ray with the pose at its own time, at the same cost (one
  vectorized interpolation). ``"none"`` uses the pose at the scan stamp for all rays.
- A jump along a straight line is no break (up to ``collinear_gap_m``, narrower than a robot):
  a wall seen at a grazing angle spreads its points out but stays one cluster, one face.
- Points on tracked neighbour robots (predicted discs at the ray times) are dropped and treated
  like no-return rays, or robots would become phantom static obstacles.
- Free-space clearing (ray carving): a ray that returned at range r, or saw nothing within
  ``range_max``, proves the space along it free up to there. :func:`update_map` first removes
  the map shapes that several rays of the scan pass completely through, deeper than their rim,
  and return beyond (:meth:`LocalMap.clear_crossed`), unless a return of the scan lies in them:
  phantoms such as a neighbour robot mapped while its predicted disc missed it. Rays ending on a
  neighbour count too (the space in front of it is free); rays under ``range_min`` are no
  evidence. It runs before anything is inserted, so a real shape that happened to be cleared is
  refitted from this scan's own points at once.
- :func:`update_map` then skips clusters whose points all lie in map shapes already (the common
  case while driving: most of a scan re-sees what is mapped), fits shapes to the rest
  (:mod:`drho_agent.perception.shapes`) and inserts them into the local map
  (:mod:`drho_agent.perception.local_map`).

Pure functions: no Zenoh, no threads. The runtime calls :func:`update_map` once per scan.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from drho_agent.perception.pose_history import PoseHistory
from drho_agent.perception.shapes import DEFAULT_METHOD, Ends, ShapeParams, detect_shapes
from protocol import Scan

COMPENSATION_MODES = ("cluster", "ray", "none")


class PerceptionError(ValueError):
    """Bad perception settings."""


class Neighbour(Protocol):
    """What the planner's tracks provide: a disc of ``radius_m`` moving along ``predict``."""

    radius_m: float

    def predict(self, t_s: np.ndarray) -> np.ndarray:
        """Predicted centres (n x 2, m) at times ``t_s`` (n,)."""
        ...


@dataclass(frozen=True)
class PerceptionParams:
    """Clustering, compensation and neighbour-removal settings (m, rad, s)."""

    jump_lambda_rad: float = math.radians(10.0)  # adaptive breakpoint incidence limit
    jump_margin_m: float = 0.05  # plus a fixed margin (noise, quantisation)
    max_gap_rays: int = 0  # no-return rays tolerated inside a cluster (the paper: none)
    collinear_gap_m: float = 0.35  # a jump along a straight line shorter than this is no break
    collinear_sigmas: float = 3.0  # "on the line": within this many noise sigmas
    min_points: int = 1  # smaller clusters are dropped (1 keeps thin poles)
    neighbour_margin_m: float = 0.1  # points within radius + margin of a neighbour are dropped
    compensation: str = "ray"  # "ray" (default), "cluster" (the paper), or "none"
    # Clusters whose every point already lies in a map shape (outside it by at most
    # explained_out_m, inside by at most explained_depth_m) change nothing and are not refitted.
    skip_explained: bool = True
    explained_out_m: float = 0.01
    explained_depth_m: float = math.inf
    # Free-space clearing (module doc): remove map shapes the scan's rays pass completely
    # through (and that none of its returns lies in).
    clear_free_space: bool = True
    clear_min_rays: int = 2  # rays needed to clear a shape: one stray ray proves little
    # A ray must leave the shape more than this before its return (m): range noise and the
    # margin shapes are grown by, so a ray that ends on a shape never clears it.
    clear_margin_m: float = 0.1
    clear_min_chord_m: float = 0.02  # and run inside its core over more than this (m)
    # The core: the shape shrunk by this (m). Its rim is what a fit guesses (past the
    # silhouette, a wall's ends, corners of a misfit triangle): rays beside a real object
    # graze it there, 1-9 cm deep in bench-perception, and would clear the object whole.
    clear_depth_m: float = 0.1
    shape: ShapeParams = field(default_factory=ShapeParams)

    def __post_init__(self) -> None:
        if self.compensation not in COMPENSATION_MODES:
            raise PerceptionError(
                f"compensation: expected one of {', '.join(COMPENSATION_MODES)}; "
                f"got {self.compensation!r}"
            )
        self._check_clearing()

    def _check_clearing(self) -> None:
        if not isinstance(self.clear_free_space, bool | np.bool_):
            raise PerceptionError(
                f"clear_free_space: expected a bool; got {self.clear_free_space!r}"
            )
        rays = self.clear_min_rays
        if isinstance(rays, bool) or not isinstance(rays, int | np.integer) or rays < 1:
            raise PerceptionError(f"clear_min_rays: expected an integer >= 1; got {rays!r}")
        for name in ("clear_margin_m", "clear_min_chord_m", "clear_depth_m"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (
                isinstance(value, int | float | np.floating)
                and math.isfinite(value)
                and value >= 0.0
            ):
                raise PerceptionError(f"{name}: expected a finite number >= 0 (m); got {value!r}")


@dataclass
class Cluster:
    """World points of one cluster (n x 2, m, scan order), the sensor position it was seen from
    (2,) at the cluster's median ray time ``t_s``, and what the rays beside it saw."""

    points: np.ndarray
    viewpoint: np.ndarray
    t_s: float
    ends: Ends | None = None


def extract_clusters(
    scan: Scan,
    poses: PoseHistory,
    neighbours: Sequence[Neighbour] = (),
    params: PerceptionParams | None = None,
) -> list[Cluster]:
    """Clusters of a scan in the world frame, with their viewpoints (see module doc)."""
    prm = params or PerceptionParams()
    r = np.asarray(scan.ranges, dtype=float)
    n = r.size
    if n == 0:
        return []
    valid = np.isfinite(r) & (r >= scan.range_min) & (r < scan.range_max)
    if not valid.any():
        return []
    mode = prm.compensation
    idx = np.arange(n)
    ang = scan.angle_min + idx * scan.angle_inc
    ray_xy = ray_yaw = None
    if mode == "ray" or neighbours:
        # Poses per ray: for neighbour removal, and for placement in "ray" mode.
        ray_xy, ray_yaw = poses.at(scan.stamp + idx * scan.dt)
    if neighbours:
        t = scan.stamp + idx * scan.dt
        nb_xy, nb_yaw = _stamp_pose(scan, poses, n) if mode == "none" else (ray_xy, ray_yaw)
        valid &= ~_on_neighbours(r, ang, t, nb_xy, nb_yaw, valid, neighbours, prm)
        if not valid.any():
            return []
    runs = _runs(r, valid, scan.angle_inc, prm)
    if not runs:
        return []
    wrap = (
        len(runs) > 1
        and runs[0][0] == 0
        and runs[-1][1] == n - 1
        and _wraps(r, valid, scan.angle_inc, n, prm)
    )
    starts = np.array([a for a, _ in runs])
    stops = np.array([b for _, b in runs])
    t_med = scan.stamp + 0.5 * (starts + stops) * scan.dt  # uniform ray times: mid = median
    if mode == "cluster":
        c_xy, c_yaw = poses.at(t_med)
    elif mode == "ray":
        c_xy, c_yaw = ray_xy[(starts + stops) // 2], None
    else:
        c_xy, c_yaw = poses.at(np.array([scan.stamp]))
        c_xy, c_yaw = np.repeat(c_xy, len(runs), axis=0), np.repeat(c_yaw, len(runs))
        t_med = np.full(len(runs), scan.stamp)
    # All clustered rays at once, each placed with its cluster's pose (or its own, "ray").
    lengths = stops - starts + 1
    member = np.concatenate([np.arange(a, b + 1) for a, b in runs])
    if mode == "ray":
        base, th = ray_xy[member], ray_yaw[member] + ang[member]
    else:
        owner = np.repeat(np.arange(len(runs)), lengths)
        base, th = c_xy[owner], c_yaw[owner] + ang[member]
    rr = r[member]
    pts_all = np.empty((member.size, 2))
    pts_all[:, 0] = base[:, 0] + rr * np.cos(th)
    pts_all[:, 1] = base[:, 1] + rr * np.sin(th)
    parts = np.split(pts_all, np.cumsum(lengths)[:-1])
    adj = _adjacent_ranges(r, valid, scan, n).tolist()
    rmax = float(scan.range_max)
    vps = c_xy.tolist()
    tms = t_med.tolist()
    out = [
        Cluster(parts[j], np.array(vps[j]), tms[j], Ends(adj[a], adj[b + 2], rmax))
        for j, (a, b) in enumerate(runs)
    ]
    if wrap:
        # The last run continues into the first across the seam: one object, placed piecewise.
        last = out.pop()
        first = out[0]
        total = len(last.points) + len(first.points)
        vp = (last.viewpoint * len(last.points) + first.viewpoint * len(first.points)) / total
        out[0] = Cluster(
            np.vstack((last.points, first.points)),
            vp,
            last.t_s,
            Ends(last.ends.before_m, first.ends.after_m, rmax),
        )
    if prm.min_points > 1:
        out = [c for c in out if len(c.points) >= prm.min_points]
    return out


def scan_to_clusters(
    scan: Scan,
    poses: PoseHistory,
    neighbours: Sequence[Neighbour] = (),
    params: PerceptionParams | None = None,
) -> list[np.ndarray]:
    """World-frame points (n x 2, m) per cluster of a scan."""
    return [c.points for c in extract_clusters(scan, poses, neighbours, params)]


def _break_threshold(r_near: np.ndarray, dtheta, prm: PerceptionParams) -> np.ndarray:
    """Largest gap (m) between consecutive points of one surface, rays ``dtheta`` rad apart."""
    lam = prm.jump_lambda_rad
    dth = np.abs(np.asarray(dtheta, dtype=float))
    with np.errstate(divide="ignore"):
        ratio = np.where(dth < lam, np.sin(dth) / np.sin(np.maximum(lam - dth, 1e-12)), np.inf)
    return r_near * ratio + prm.jump_margin_m


def _pair_gap(r1: np.ndarray, r2: np.ndarray, dtheta) -> np.ndarray:
    """Distance between returns ``r1``, ``r2`` of rays ``dtheta`` apart (law of cosines)."""
    return np.sqrt(np.maximum(r1 * r1 + r2 * r2 - 2.0 * r1 * r2 * np.cos(dtheta), 0.0))


def _runs(
    r: np.ndarray, valid: np.ndarray, step: float, prm: PerceptionParams
) -> list[tuple[int, int]]:
    """Inclusive index ranges of clusters."""
    vi = np.flatnonzero(valid)
    if vi.size == 0:
        return []
    rv = r[vi]
    gap_rays = np.diff(vi)
    dist = _pair_gap(rv[:-1], rv[1:], step * gap_rays)
    thr = _break_threshold(np.minimum(rv[:-1], rv[1:]), step * gap_rays, prm)
    jump = (gap_rays <= prm.max_gap_rays + 1) & (dist > thr)
    if jump.any() and vi.size >= 3:
        # A wall at a grazing angle: its points spread out along the wall, past the breakpoint
        # threshold. Keep them together where the next point continues the line of the last
        # two (or the previous point that of the next two), across gaps a robot cannot pass.
        th = np.arange(r.size)[vi] * step
        p = np.column_stack((rv * np.cos(th), rv * np.sin(th)))
        jump &= ~(_continues(p, prm) & (dist <= prm.collinear_gap_m))
    brk = (gap_rays > prm.max_gap_rays + 1) | jump
    cut = np.flatnonzero(brk)
    starts = np.concatenate(([0], cut + 1))
    ends = np.concatenate((cut, [vi.size - 1]))
    return list(zip(vi[starts].tolist(), vi[ends].tolist(), strict=True))


def _continues(p: np.ndarray, prm: PerceptionParams) -> np.ndarray:
    """For each consecutive pair (k, k+1) of points (n x 2): does k+1 lie on the line through
    k-1 and k, or k on the line through k+1 and k+2 (within the noise)?"""
    n = len(p)
    out = np.zeros(n - 1, dtype=bool)
    tol = prm.collinear_sigmas * prm.shape.noise_m + 0.005

    def off(a, b, q):  # distance of q from the line through a, b
        d = b - a
        nrm = np.hypot(d[:, 0], d[:, 1])
        cross = np.abs(d[:, 0] * (q[:, 1] - a[:, 1]) - d[:, 1] * (q[:, 0] - a[:, 0]))
        return np.where(nrm > 1e-9, cross / np.maximum(nrm, 1e-9), np.inf)

    # forward: pair k (k >= 1) continues the line (k-1, k)
    out[1:] |= off(p[:-2], p[1:-1], p[2:]) <= tol
    # backward: pair k (k <= n-3) continues the line (k+2, k+1)
    out[:-1] |= off(p[2:], p[1:-1], p[:-2]) <= tol
    return out


def _adjacent_ranges(r: np.ndarray, valid: np.ndarray, scan: Scan, n: int) -> np.ndarray:
    """Per ray, what a cluster ending next to it learns (padded by one at each end, so ray i is
    at index i + 1): the range
    (m), +inf for no return, -inf for unknown or blocked by something nearer (a dropped
    neighbour point, a return under ``range_min``, the edge of a partial field of view)."""
    out = np.where(valid, r, np.where(np.isfinite(r) & (r < scan.range_max), -np.inf, np.inf))
    full = abs(abs(scan.angle_inc) * n - 2.0 * math.pi) <= abs(scan.angle_inc) * 0.5
    # Index -1 and n: the other end of a full revolution, else never cast (unknown).
    pad_lo = out[-1] if full else -np.inf
    pad_hi = out[0] if full else -np.inf
    return np.concatenate(([pad_lo], out, [pad_hi]))


def _wraps(r, valid, step, n, prm) -> bool:
    """A full revolution whose last and first returns are one surface."""
    if not (valid[0] and valid[-1]) or abs(abs(step) * n - 2.0 * math.pi) > abs(step) * 0.5:
        return False
    dtheta = 2.0 * math.pi - abs(step) * (n - 1)
    d = _pair_gap(r[-1:], r[:1], dtheta)
    return bool(d[0] <= _break_threshold(np.minimum(r[-1:], r[:1]), dtheta, prm)[0])


def _on_neighbours(r, ang, t, ray_xy, ray_yaw, valid, neighbours, prm) -> np.ndarray:
    """Mask of rays whose return lies on a neighbour's predicted disc at that ray's time."""
    hit = np.zeros(r.size, dtype=bool)
    vi = np.flatnonzero(valid)
    th = ray_yaw[vi] + ang[vi]
    pts = ray_xy[vi] + r[vi, None] * np.column_stack((np.cos(th), np.sin(th)))
    for nb in neighbours:
        centres = np.asarray(nb.predict(t[vi]), dtype=float).reshape(-1, 2)
        if centres.shape[0] != vi.size or not np.all(np.isfinite(centres)):
            continue  # a broken prediction removes nothing rather than crash perception
        reach = float(nb.radius_m) + prm.neighbour_margin_m
        d2 = ((pts - centres) ** 2).sum(axis=1)
        hit[vi[d2 <= reach * reach]] = True
    return hit


def _stamp_pose(scan: Scan, poses: PoseHistory, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The pose at the scan stamp for n rays (``"none"`` mode: no motion compensation)."""
    xy, yaw = poses.at(np.array([scan.stamp]))
    return np.broadcast_to(xy, (n, 2)), np.broadcast_to(yaw, (n,))


def free_rays(
    scan: Scan, poses: PoseHistory, params: PerceptionParams | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What a scan saw free, per ray that is evidence: world-frame origins (n x 2, m), unit
    directions (n x 2), free lengths (n,) m, and whether the ray returned there (n,) bool. A
    return at r is free up to r (a return on a neighbour too); no return (``range_max`` or
    more, inf, nan) up to ``range_max``; returns under ``range_min`` (nothing measured) are left
    out (inf, which may hide a hit under ``range_min``, is kept: :func:`clear_free_space` takes
    it as free only beyond that). Rays are placed with the pose at their own time, or in
    ``"none"`` mode at the scan stamp, as :func:`extract_clusters` places points."""
    prm = params or PerceptionParams()
    r = np.asarray(scan.ranges, dtype=float)
    rmax = float(scan.range_max)
    hit = np.isfinite(r) & (r >= scan.range_min) & (r < rmax)
    idx = np.flatnonzero(hit | np.isnan(r) | (r >= rmax))
    if idx.size == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0, dtype=bool)
    xy, yaw = (
        _stamp_pose(scan, poses, idx.size)
        if prm.compensation == "none"
        else poses.at(scan.stamp + idx * scan.dt)
    )
    th = yaw + scan.angle_min + idx * scan.angle_inc
    returned = hit[idx]
    return (
        xy,
        np.column_stack((np.cos(th), np.sin(th))),
        np.where(returned, r[idx], rmax),
        returned,
    )


def clear_free_space(local_map, scan: Scan, poses: PoseHistory, params: PerceptionParams) -> int:
    """Remove the map shapes this scan saw through and did not hit (module doc); returns how
    many."""
    origins, dirs, free, returned = free_rays(scan, poses, params)
    returns = origins[returned] + free[returned, None] * dirs[returned]
    # "No return" also covers a hit under range_min (lidar.py, like real scanners): such a ray
    # proves the space free only beyond range_min, and a shape the robot touches, entered
    # before that, stays.
    entry = np.where(returned, 0.0, float(scan.range_min) + params.clear_margin_m)
    return local_map.clear_crossed(
        origins,
        dirs,
        free,
        params.clear_min_rays,
        params.clear_margin_m,
        params.clear_min_chord_m,
        params.clear_depth_m,
        returns,
        entry,
    )


def update_map(
    local_map,
    scan: Scan,
    poses: PoseHistory,
    neighbours: Sequence[Neighbour],
    robot_xy,
    params: PerceptionParams | None = None,
    method: str = DEFAULT_METHOD,
) -> dict:
    """The preparation-side perception step: clusters -> clear -> shapes -> insert -> evict.

    Returns stats ``{clusters, cleared, explained, shapes, inserted, merged, replaced, evicted,
    ms}`` (ms wall; ``cleared``: map shapes the scan's rays saw through and removed;
    ``explained``: clusters skipped because their points already lie in map shapes).
    """
    t0 = time.perf_counter()
    prm = params or PerceptionParams()
    if len(poses) == 0:  # no odometry yet: nowhere to place the scan
        return {
            "clusters": 0,
            "cleared": 0,
            "explained": 0,
            "shapes": 0,
            "inserted": 0,
            "merged": 0,
            "replaced": 0,
            "evicted": 0,
            "ms": (time.perf_counter() - t0) * 1e3,
            "skipped": "no pose",
        }
    clusters = extract_clusters(scan, poses, neighbours, prm)
    cleared = 0
    if prm.clear_free_space:
        # Before the explained test and the inserts: a shape cleared here must not explain
        # this scan's points, which then refit whatever real surface it covered.
        cleared = clear_free_space(local_map, scan, poses, prm)
    before = local_map.counters()
    n_shapes = explained = 0
    step = abs(scan.angle_inc) if scan.angle_inc != 0 else None
    # Points that lie in known shapes change nothing: skip the fit (the common case).
    skip = (
        local_map.explained(
            [c.points for c in clusters], prm.explained_depth_m, prm.explained_out_m
        )
        if prm.skip_explained
        else [False] * len(clusters)
    )
    for c, known in zip(clusters, skip, strict=True):
        if known:
            explained += 1
            continue
        for shape, pts in detect_shapes(c.points, c.viewpoint, method, prm.shape, step, c.ends):
            local_map.insert(shape, pts, c.viewpoint)
            n_shapes += 1
    evicted = local_map.evict(robot_xy)
    after = local_map.counters()
    stats = {k: after[k] - before[k] for k in ("inserted", "merged", "replaced")}
    stats.update(
        clusters=len(clusters),
        cleared=cleared,
        explained=explained,
        shapes=n_shapes,
        evicted=evicted,
        ms=(time.perf_counter() - t0) * 1e3,
    )
    return stats
