"""A guide point around mapped obstacles, for when the straight line to the goal is blocked.

The paper's planner is local: convex regions around the last plan and a pull toward a point on
the straight line to the goal. When a mapped obstacle stands square across that line, the region's
face toward it is perpendicular to the pull, nothing pulls sideways, and the plan waits in front
of it: the terminal point is pinned to the face whenever the robot moves, so moving now or later
costs the same and the receding horizon keeps postponing it (measured in the default scene: a disc
sat still for 34 s 0.4 m short of a circle's face, its QP solved every cycle). MADER (JPS) and
EGO-Swarm (A*) steer by a guide path for this reason. Here: a shortest path on an 8-connected grid
over the local map, in a window around the robot, to the goal (or, when the goal lies outside the
window, to the window edge cell with the least path length plus straight-line distance on), and the
farthest point of that path the robot can see in a straight line, or the point ``min_ahead_m``
along it when that is farther. The runtime's preparation thread recomputes it as the robot
moves, and while the line is blocked the planner aims at it
*instead of* the waypoint: as an intermediate waypoint before the goal it still left the plan's
end pulled toward the goal, and the regions of the late samples, seeded by that end, kept the
plan's tail pinned to the face even after the robot had rounded the corner.

The runtime asks for a guide point only after the robot has stood still short of its goal
(``StallTrigger``): where the local planner flows, aiming at a guide point is slower. Neighbours
that have stood still for a second count as obstacles too (``standing_discs``): the map holds no
robots.

Pure: no I/O, no threads. Units: m. Graph search by ``scipy.sparse.csgraph.dijkstra``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from drho_agent.planning.config import GuideConfig
from protocol.geometry import Circle

DEFAULT_GUIDE = GuideConfig()


def _clearance(pts: np.ndarray, obstacles: Sequence, cap_m: float = np.inf) -> np.ndarray:
    """Distance (m) from each point to the nearest obstacle (negative inside), exact up to
    ``cap_m``: points farther than that from an obstacle's bounding circle skip it."""
    d = np.full(len(pts), np.inf)
    for ob in obstacles:
        near = np.hypot(*(pts - ob.centre).T) < ob.bounding_radius + cap_m
        if np.any(near):
            d[near] = np.minimum(d[near], ob.signed_distance_many(pts[near]))
    return d


def line_blocked(
    p, goal, obstacles: Sequence, radius_m: float, cfg: GuideConfig = DEFAULT_GUIDE
) -> bool:
    """Whether the segment from ``p`` toward ``goal`` (its first ``look_m``) comes within
    ``radius_m + clearance_m`` of an obstacle, beyond the robot's own cell (a robot already
    passing close to a wall is not blocked by it)."""
    p = np.asarray(p, float).reshape(2)
    goal = np.asarray(goal, float).reshape(2)
    off = goal - p
    dist = float(np.hypot(*off))
    if not obstacles or dist < 1e-9:
        return False
    s = np.arange(cfg.cell_m, min(dist, cfg.look_m) + 1e-9, 0.5 * cfg.cell_m)
    if s.size == 0:
        return False
    pts = p + s[:, None] * (off / dist)
    need = radius_m + cfg.clearance_m
    here = float(_clearance(p[None, :], obstacles)[0])
    # Points nearer the obstacles than the robot is now, and within the margin.
    return bool(np.any(_clearance(pts, obstacles) < min(need, here - 1e-6)))


def guide_point(
    p, goal, obstacles: Sequence, radius_m: float, cfg: GuideConfig = DEFAULT_GUIDE
) -> np.ndarray | None:
    """The point to aim at instead of ``goal`` (m, world frame), or None when the straight line
    is clear, or no free path leaves the robot's cell."""
    p = np.asarray(p, float).reshape(2)
    goal = np.asarray(goal, float).reshape(2)
    if not line_blocked(p, goal, obstacles, radius_m, cfg):
        return None
    h = cfg.cell_m
    n_half = int(round(cfg.window_m / h))
    n = 2 * n_half + 1
    ax = (np.arange(n) - n_half) * h
    gx, gy = np.meshgrid(p[0] + ax, p[1] + ax, indexing="ij")
    centres = np.column_stack([gx.ravel(), gy.ravel()])
    # Free: the full margin, or (for a robot standing inside it, beside a wall) no less
    # clearance than the robot has now, as line_blocked judges. With the full margin alone
    # every cell between such a robot and its way was blocked, and the farthest visible point
    # of the path was one cell away: a firefly 0.38 m from an arm's wall (margin 0.4) aimed
    # 0.14 m ahead for 15 s in an intersection-aerial-13 fleet.
    need = radius_m + cfg.clearance_m
    here = float(_clearance(p[None, :], obstacles)[0])
    need = max(min(need, here - 1e-6), radius_m)
    free = _clearance(centres, obstacles, need + h) >= need
    start = n_half * n + n_half
    free[start] = True  # the robot's own cell, even when it stands inside its radius
    free = free.reshape(n, n)

    # A small extra cost left of the line p -> goal, so that of two mirror-image ways around an
    # obstacle the same one wins every time (no dithering between recomputations).
    u = goal - p
    left = (u[0] * (gy - p[1]) - u[1] * (gx - p[0])) > 0
    w_cell = 1.0 + cfg.left_cost * left
    idx = np.arange(n * n).reshape(n, n)
    rows, cols, wts = [], [], []
    for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
        j0, j1 = max(0, -dj), n - max(0, dj)  # cells (i, j) whose (i + di, j + dj) exists
        a = (slice(0, n - di), slice(j0, j1))
        b = (slice(di, n), slice(j0 + dj, j1 + dj))
        ok = free[a] & free[b]
        step = h * np.hypot(di, dj)
        rows.append(idx[a][ok])
        cols.append(idx[b][ok])
        wts.append(step * 0.5 * (w_cell[a][ok] + w_cell[b][ok]))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    graph = coo_matrix((w, (r, c)), shape=(n * n, n * n)).tocsr()
    dist, pred = dijkstra(graph, directed=False, indices=start, return_predecessors=True)
    reach = np.isfinite(dist)
    if reach.sum() <= 1:
        return None
    gi = np.rint((goal - p) / h).astype(int) + n_half
    if np.all((gi >= 0) & (gi < n)):
        target = int(gi[0] * n + gi[1])  # the goal's own cell
        if not reach[target]:
            return None
    else:
        # Exits: window edge cells; beyond the window the way is taken to be straight.
        edge = np.zeros((n, n), bool)
        edge[[0, -1], :] = True
        edge[:, [0, -1]] = True
        total = np.where(reach & edge.ravel(), dist + np.hypot(*(centres - goal).T), np.inf)
        target = int(np.argmin(total))
        if not np.isfinite(total[target]):
            return None
    path = [target]
    while path[-1] != start and pred[path[-1]] >= 0:
        path.append(int(pred[path[-1]]))
    path.reverse()  # start ... target
    nodes = centres[path]
    nodes[0] = p
    # The farthest node along the path whose straight segment from p stays on free cells.
    k = np.linspace(0.0, 1.0, int(np.ceil(cfg.window_m * 1.5 / h)) + 1)
    seg = p + k[None, :, None] * (nodes[:, None, :] - p)  # nodes x samples x 2
    ij = np.clip(np.rint((seg - p) / h).astype(int) + n_half, 0, n - 1)
    visible = np.all(free[ij[..., 0], ij[..., 1]], axis=1)
    last = int(np.argmin(visible)) - 1 if not np.all(visible) else len(nodes) - 1
    # A path round a corner runs along the margin's arc, and from a robot on that arc the
    # straight segment to any node past the next cell or two cuts inside it: the farthest
    # visible node was 0.1-0.3 m ahead, the plan came to rest there each cycle, and a neo crept
    # round an arm's corner at 0.1-0.2 m/s for 4 s with no robot near (an
    # intersection-aerial-13 fleet). A point min_ahead_m along the path cuts the corner; the
    # map regions keep the plan off it, and the pull has a component along the free way.
    along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(nodes, axis=0).T))])
    last = max(last, int(np.searchsorted(along, min(cfg.min_ahead_m, along[-1]))))
    if last <= 0:
        return None
    return nodes[last].copy()


def standing_discs(tracks, cfg: GuideConfig = DEFAULT_GUIDE) -> list[Circle]:
    """Discs (``Circle``, bounding radius, at the newest position) of the neighbours among
    ``tracks`` (``association.Track``) that have moved slower than ``cfg.standing_mps`` in every
    state of their last ``cfg.standing_s``. Added to the guide's obstacles: the map drops robots
    (perception keeps neighbours out of it), so a robot parked across the straight line was no
    obstacle to the guide, whose path ran through it, and the planner's row against it, square
    to the pull, held the robot behind it as a wall face would (an intersection-aerial-13 fleet:
    a neo stood 10 s against an arm's wall behind a firefly parked at its goal, its own goal 3 m
    beyond). A moving neighbour is left to the planner's rows (where it will be is not where it
    is), and so is one slowed a moment in a crowd: counted by one slow state, every slow robot of
    a jam would send the guide's paths round it."""
    out = []
    for tr in tracks:
        t, p, v, _ = tr.window()
        if len(t) == 0 or t[-1] - t[0] < cfg.standing_s - 1e-9:
            continue
        recent = t >= t[-1] - cfg.standing_s - 1e-9
        if float(np.max(np.hypot(v[recent, 0], v[recent, 1]))) < cfg.standing_mps:
            out.append(Circle(p[-1], float(tr.radius_m)))
    return out


class StallTrigger:
    """When to use the guide: once the robot has moved slower than ``speed_mps`` for ``after_s``
    (sim s), or has not come ``gain_m`` closer to its target for ``progress_after_s``, while not
    at its final goal, until ``release()`` (the runtime releases it when the straight line is
    clear again).

    Why not always: aiming at a guide point stops the plan at it (it is the plan's last waypoint,
    recomputed as the robot moves), and in a cluttered field that is slower and can dither between
    routes where the local planner alone flows (measured: a firefly along three waypoints through
    12 obstacles reached in 27 s without the guide and circled for 50 s with it always on). The
    guide is for the case the local planner cannot get out of: held in front of a face. Why
    progress as well as speed: in a crowd the robot held there is not still; neighbours push it
    about, and a firefly wandered in the wrong arm of intersection-aerial-13 at 0.3-0.7 m/s for
    20 s, its goal behind the arm's wall, never slow for a whole second.
    """

    def __init__(
        self,
        speed_mps: float,
        after_s: float = 1.0,
        progress_after_s: float | None = None,
        gain_m: float = 0.25,
    ) -> None:
        self.speed_mps = float(speed_mps)
        self.after_s = float(after_s)
        self.progress_after_s = None if progress_after_s is None else float(progress_after_s)
        self.gain_m = float(gain_m)
        self.engaged = False
        self._slow_since: float | None = None
        self._target: tuple | None = None
        self._best: tuple[float, float] | None = None  # (distance m, since t s)

    def update(
        self,
        t_s: float,
        speed_mps: float,
        at_goal: bool,
        target=None,
        distance_m: float | None = None,
    ) -> bool:
        """Feed one state (and, for the progress rule, the target point and the distance to
        it); returns whether the guide is engaged."""
        if at_goal:
            self.release()
            return False
        if speed_mps >= self.speed_mps:
            self._slow_since = None
        elif self._slow_since is None:
            self._slow_since = t_s
        if self._slow_since is not None and t_s - self._slow_since >= self.after_s - 1e-9:
            self.engaged = True
        if self.progress_after_s is not None and distance_m is not None:
            key = None if target is None else tuple(float(x) for x in target)
            if key != self._target or self._best is None:
                self._target, self._best = key, (float(distance_m), t_s)
            elif distance_m <= self._best[0] - self.gain_m:
                self._best = (float(distance_m), t_s)
            elif t_s - self._best[1] >= self.progress_after_s - 1e-9:
                self.engaged = True
        return self.engaged

    def slow_for_s(self, t_s: float) -> float:
        """How long the robot has been slower than ``speed_mps`` (s; 0 when it is not)."""
        return 0.0 if self._slow_since is None else max(0.0, t_s - self._slow_since)

    def no_progress_for_s(self, t_s: float) -> float:
        """How long since the robot last came ``gain_m`` closer to its target (s)."""
        return 0.0 if self._best is None else max(0.0, t_s - self._best[1])

    def release(self) -> None:
        self.engaged = False
        self._slow_since = None
        self._target = self._best = None
