"""The robot's local obstacle map (paper §Local Map, §Obstacle insertion).

A hash table of obstacles keyed by their rounded centre coordinates (``cell_m`` cells, 1 m by
default). The paper keys by the centre's distance to the robot rounded to a natural number; a
world-fixed key is the same idea without rehashing every entry each time the robot moves.
Neighbourhood searches touch only the cells within reach: the query radius plus the largest
bounding radius in the map (kept up to date).

Each entry keeps, besides its shape, its *evidence*: a bounded sample of the points it was fitted
to (extremes kept), and the viewpoints they were seen from. Inserting a new shape (the paper's
growing cinder block, made safe for long walls and noisy views):

- Small stored shapes whose points all lie in the new one fold into it.
- A shape inside a stored one (within ``inflate_m``) is absorbed (the stored one grows to cover
  its points); a stored shape inside the new one is replaced by it.
- One object seen twice (the paper's test: the smaller's centre lies within the larger; for
  different types also areas within ``rival_area_ratio``): the better fit to all the evidence
  wins and grows to cover it (the paper: "the one that fits better is utilized"). Two boxes are
  refitted as one (:func:`refit_box`: framed by the evidence, depth only behind faces the robot
  did not look at), so an early tilted estimate does not tilt a wall.
- Neighbouring pieces of one type (touching within ``merge_gap_m``, e.g. a wall seen bit by
  bit) merge: boxes refitted, circles into the enclosing circle, polygons into the hull.
- A merge is refused if its result is much bigger than the two together (``merge_slack``; a box
  within ``block_max_m`` x 2 ``depth_cap_m`` may grow from two faces into the whole block), or if
  it would thicken a box longer than ``block_max_m``: two walls across a corridor, or the two
  walls of a corner, stay separate.

Clearing (free-space carving, :meth:`LocalMap.clear_crossed`): a shape that at least
``min_rays`` rays of one scan pass completely through is not there (e.g. a neighbour robot
mapped as an obstacle) and is removed. A ray passes through when it enters the shape ahead of
the sensor (a shape the sensor stands in is never cleared by its own rays), leaves it by a
margin before its return (or its no-return range), and crosses its core (the shape shrunk by
``depth_m``) over more than a grazing chord: rays beside a real object only graze the rim a fit
guesses. A shape that one of the scan's returns lies in is kept whatever crosses it: it is a
real surface fitted too large, and removing it whole would lose what only earlier views saw.

Eviction: obstacles entirely farther than ``evict_radius_m`` from the robot are removed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from protocol.geometry import (
    Box,
    Circle,
    ConvexPolygon,
    Obstacle,
    signed_distance,
    signed_distance_many,
)


class LocalMapError(ValueError):
    """Bad input to the local map."""


@dataclass
class _Entry:
    obstacle: Obstacle
    key: tuple[int, int]
    cx: float
    cy: float
    br: float
    family: str
    points: np.ndarray  # evidence: a bounded sample of the points this shape explains (n x 2)
    views: np.ndarray  # the distinct viewpoints they were seen from (k x 2)
    aabb: tuple[float, float, float, float]  # axis-aligned bounds (x0, y0, x1, y1): prefilter


def family(obstacle: Obstacle) -> str:
    """Merge family: ``circle``, ``box`` or ``polygon`` (triangles and merged hulls)."""
    kind = obstacle.kind
    return "polygon" if kind in ("triangle", "polygon") else kind


class LocalMap:
    """Obstacles near the robot in a spatial hash (see module doc). Lengths in m."""

    def __init__(
        self,
        cell_m: float = 1.0,
        evict_radius_m: float = 10.0,
        merge_gap_m: float = 0.15,
        merge_slack: float = 0.2,
        inflate_m: float = 0.025,
        rival_area_ratio: float = 3.0,
        grow_margin_m: float = 0.005,
        depth_cap_m: float = 0.35,
        max_evidence: int = 96,
        max_views: int = 48,
        view_spacing_m: float = 0.5,
        block_max_m: float = 1.5,
        redundant_area_ratio: float = 0.2,
    ) -> None:
        if not (cell_m > 0 and evict_radius_m > 0):
            raise LocalMapError("cell_m and evict_radius_m must be > 0")
        self.cell_m = float(cell_m)
        self.evict_radius_m = float(evict_radius_m)
        self.merge_gap_m = float(merge_gap_m)
        self.merge_slack = float(merge_slack)
        self.inflate_m = float(inflate_m)  # containment tolerance
        self.rival_area_ratio = float(rival_area_ratio)
        # A winner grows over its evidence by this much: the noise of the points already puts
        # the extreme ones outside the true surface.
        self.grow_margin_m = float(grow_margin_m)
        self.depth_cap_m = float(depth_cap_m)  # most a refit box keeps behind what was seen
        self.max_evidence = int(max_evidence)
        self.max_views = int(max_views)
        self.view_spacing_m = float(view_spacing_m)
        # Boxes longer than this are walls: merges may lengthen them, never thicken them.
        self.block_max_m = float(block_max_m)
        # Stored shapes this much smaller than a new one that holds all their points fold in.
        self.redundant_area_ratio = float(redundant_area_ratio)
        self._entries: dict[int, _Entry] = {}
        self._cells: dict[tuple[int, int], set[int]] = {}
        self._next_id = 0
        self._max_br = 0.0
        self._max_br_dirty = False
        self._counts = {
            "inserted": 0,
            "merged": 0,
            "replaced": 0,
            "contained": 0,
            "evicted": 0,
            "cleared": 0,
        }
        self.last_evicted: list[Obstacle] = []

    # -- basic access --------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._entries)

    def obstacles(self) -> list[Obstacle]:
        return [e.obstacle for e in self._entries.values()]

    def counters(self) -> dict[str, int]:
        """Running totals: inserted (new entries), merged, replaced (a rival of another type
        won or lost), contained (the new shape was already covered), evicted, cleared (seen
        through by rays)."""
        return dict(self._counts)

    def clear(self) -> None:
        self._entries.clear()
        self._cells.clear()
        self._max_br = 0.0
        self._max_br_dirty = False

    @property
    def max_bounding_radius(self) -> float:
        if self._max_br_dirty:
            self._max_br = max((e.br for e in self._entries.values()), default=0.0)
            self._max_br_dirty = False
        return self._max_br

    def _key(self, x: float, y: float) -> tuple[int, int]:
        return (round(x / self.cell_m), round(y / self.cell_m))

    def _add(self, obstacle: Obstacle, points: np.ndarray, views: np.ndarray) -> int:
        c = obstacle.centre
        cx, cy = float(c[0]), float(c[1])
        key = self._key(cx, cy)
        br = float(obstacle.bounding_radius)
        i = self._next_id
        self._next_id += 1
        self._entries[i] = _Entry(
            obstacle,
            key,
            cx,
            cy,
            br,
            family(obstacle),
            _thin(points, self.max_evidence),
            views,
            _aabb(obstacle),
        )
        self._cells.setdefault(key, set()).add(i)
        if br > self._max_br:
            self._max_br = br
        return i

    def _remove(self, i: int) -> _Entry:
        e = self._entries.pop(i)
        cell = self._cells[e.key]
        cell.discard(i)
        if not cell:
            del self._cells[e.key]
        if e.br >= self._max_br:
            self._max_br_dirty = True
        return e

    def _near_ids(self, x: float, y: float, reach_m: float) -> list[int]:
        """Ids of entries whose centre may lie within ``reach_m`` of (x, y) (a cell superset)."""
        lo_i, hi_i = round((x - reach_m) / self.cell_m), round((x + reach_m) / self.cell_m)
        lo_j, hi_j = round((y - reach_m) / self.cell_m), round((y + reach_m) / self.cell_m)
        out: list[int] = []
        if (hi_i - lo_i + 1) * (hi_j - lo_j + 1) > len(self._cells):
            for (ci, cj), ids in self._cells.items():
                if lo_i <= ci <= hi_i and lo_j <= cj <= hi_j:
                    out.extend(ids)
            return out
        cells = self._cells
        for ci in range(lo_i, hi_i + 1):
            for cj in range(lo_j, hi_j + 1):
                ids = cells.get((ci, cj))
                if ids:
                    out.extend(ids)
        return out

    def _merge_views(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Union of two viewpoint sets, keeping one per ``view_spacing_m``, at most
        ``max_views`` (the newest win)."""
        out = a
        for p in b:
            if len(out) and float(((out - p) ** 2).sum(axis=1).min()) < self.view_spacing_m**2:
                continue
            out = np.vstack((out, p))[-self.max_views :]
        return out

    # -- queries -------------------------------------------------------------------------------
    def query(self, p_xy, radius_m: float) -> list[Obstacle]:
        """Obstacles whose shape comes within ``radius_m`` of ``p_xy`` (signed distance <= r)."""
        p = np.asarray(p_xy, dtype=float).reshape(2)
        x, y = float(p[0]), float(p[1])
        r = float(radius_m)
        out = []
        for i in self._near_ids(x, y, r + self.max_bounding_radius):
            e = self._entries[i]
            if math.hypot(e.cx - x, e.cy - y) - e.br > r:
                continue
            if signed_distance(e.obstacle, p) <= r:
                out.append(e.obstacle)
        return out

    def nearest(self, p_xy, k: int) -> list[Obstacle]:
        """The ``k`` obstacles of smallest signed distance from ``p_xy``, nearest first."""
        if k <= 0 or not self._entries:
            return []
        p = np.asarray(p_xy, dtype=float).reshape(2)
        x, y = float(p[0]), float(p[1])
        reach = self.cell_m
        while True:
            ids = self._near_ids(x, y, reach + self.max_bounding_radius)
            scored = sorted((signed_distance(self._entries[i].obstacle, p), i) for i in ids)
            complete = len(ids) == len(self._entries)
            # Every obstacle with signed distance <= reach has its centre within reach + br.
            sure = [s for s in scored if s[0] <= reach]
            if len(sure) >= k or complete:
                pool = scored if complete else sure
                return [self._entries[i].obstacle for _, i in pool[:k]]
            reach *= 2.0

    def explains(self, points: np.ndarray, band_m: float = math.inf, out_m: float = 0.0) -> bool:
        """Every point lies in some stored shape, at most ``band_m`` inside its boundary and at
        most ``out_m`` outside: the map already holds what the points say."""
        pts = np.asarray(points, dtype=float).reshape(-1, 2)
        if len(pts) == 0 or not self._entries:
            return len(pts) == 0
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        mid = 0.5 * (lo + hi)
        half_diag = 0.5 * math.hypot(*(hi - lo))
        x, y = float(mid[0]), float(mid[1])
        todo = np.ones(len(pts), dtype=bool)
        for i in self._near_ids(x, y, half_diag + self.max_bounding_radius):
            e = self._entries[i]
            if math.hypot(e.cx - x, e.cy - y) > half_diag + e.br:
                continue
            sd = signed_distance_many(e.obstacle, pts)
            todo &= ~((sd <= out_m) & (sd >= -band_m))
            if not todo.any():
                return True
        return False

    def explained(
        self, clusters: list[np.ndarray], band_m: float = math.inf, out_m: float = 0.0
    ) -> list[bool]:
        """:meth:`explains` for many point sets at once (one scan's clusters): every stored
        shape near them is tested against all their points in one vectorized pass."""
        sizes = [len(c) for c in clusters]
        if not clusters or not self._entries or sum(sizes) == 0:
            return [n == 0 for n in sizes]
        pts = np.vstack([np.asarray(c, dtype=float).reshape(-1, 2) for c in clusters])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        mid = 0.5 * (lo + hi)
        reach = 0.5 * math.hypot(*(hi - lo))
        x, y = float(mid[0]), float(mid[1])
        boxes, circles, others = [], [], []
        for i in self._near_ids(x, y, reach + self.max_bounding_radius):
            e = self._entries[i]
            if math.hypot(e.cx - x, e.cy - y) > reach + e.br:
                continue
            o = e.obstacle
            if isinstance(o, Box):
                boxes.append(
                    (
                        o.box_centre[0],
                        o.box_centre[1],
                        math.cos(o.yaw),
                        math.sin(o.yaw),
                        o.half[0],
                        o.half[1],
                    )
                )
            elif isinstance(o, Circle):
                circles.append((o.centre[0], o.centre[1], o.radius))
            else:
                others.append(o)
        ok = np.zeros(len(pts), dtype=bool)
        if boxes:
            b = np.array(boxes)
            dx = pts[:, 0:1] - b[:, 0]
            dy = pts[:, 1:2] - b[:, 1]
            lx = np.abs(dx * b[:, 2] + dy * b[:, 3]) - b[:, 4]
            ly = np.abs(-dx * b[:, 3] + dy * b[:, 2]) - b[:, 5]
            sd = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0)) + np.minimum(
                np.maximum(lx, ly), 0.0
            )
            ok |= np.any((sd <= out_m) & (sd >= -band_m), axis=1)
        if circles:
            c = np.array(circles)
            sd = np.hypot(pts[:, 0:1] - c[:, 0], pts[:, 1:2] - c[:, 1]) - c[:, 2]
            ok |= np.any((sd <= out_m) & (sd >= -band_m), axis=1)
        for o in others:
            sd = o.signed_distance_many(pts)
            ok |= (sd <= out_m) & (sd >= -band_m)
        bounds = np.cumsum([0] + sizes)
        return [
            bool(ok[a:b].all()) if b > a else True
            for a, b in zip(bounds[:-1], bounds[1:], strict=True)
        ]

    # -- updates -------------------------------------------------------------------------------
    def evict(self, robot_xy) -> int:
        """Remove obstacles entirely beyond ``evict_radius_m`` of the robot; returns how many.
        The removed shapes are kept in ``last_evicted`` until the next call."""
        p = np.asarray(robot_xy, dtype=float).reshape(2)
        x, y = float(p[0]), float(p[1])
        lim = self.evict_radius_m
        gone = [i for i, e in self._entries.items() if math.hypot(e.cx - x, e.cy - y) - e.br > lim]
        self.last_evicted = [self._remove(i).obstacle for i in gone]
        self._counts["evicted"] += len(gone)
        return len(gone)

    def clear_crossed(
        self,
        origins,
        dirs,
        free_len,
        min_rays: int,
        margin_m: float,
        min_chord_m: float,
        depth_m: float = 0.0,
        returns=None,
        entry_m=None,
    ) -> int:
        """Remove the shapes that at least ``min_rays`` rays pass completely through (see
        :func:`ray_crossings`: ``margin_m``, ``min_chord_m``, core ``depth_m``) and, if the
        scan's ``returns`` (m x 2, m) are given, none of them lies in (within ``inflate_m``;
        see module doc). Returns how many were removed. Rays start at ``origins`` (n x 2, m),
        run along unit ``dirs`` (n x 2) and are free for ``free_len`` (n,) m, from ``entry_m``
        (n,) m on (default 0: from the sensor)."""
        if int(min_rays) < 1:
            raise LocalMapError(f"min_rays: expected >= 1; got {min_rays!r}")
        o = np.asarray(origins, dtype=float).reshape(-1, 2)
        free = np.asarray(free_len, dtype=float).reshape(-1)
        if not self._entries or len(o) == 0:
            return 0
        # Only shapes some ray can reach: within the longest ray of the scan's centre, plus
        # how far the sensor moved from there during the revolution.
        mid = o.mean(axis=0)
        x, y = float(mid[0]), float(mid[1])
        reach = float(free.max()) + float(np.hypot(o[:, 0] - x, o[:, 1] - y).max())
        ids = []
        for i in self._near_ids(x, y, reach + self.max_bounding_radius):
            e = self._entries[i]
            if math.hypot(e.cx - x, e.cy - y) - e.br < reach:
                ids.append(i)
        near = [self._entries[i] for i in ids]
        bounds = (
            np.array([(e.cx, e.cy) for e in near]).reshape(-1, 2),
            np.array([e.br for e in near]),
        )
        counts = crossing_counts(
            [e.obstacle for e in near],
            o,
            dirs,
            free,
            margin_m,
            min_chord_m,
            depth_m,
            bounds,
            entry_m,
        )
        gone = [i for i, c in zip(ids, counts.tolist(), strict=True) if c >= min_rays]
        if returns is not None:
            gone = [i for i in gone if not self._holds_any(self._entries[i], returns)]
        for i in gone:
            self._remove(i)
        self._counts["cleared"] += len(gone)
        return len(gone)

    def _holds_any(self, e: _Entry, pts) -> bool:
        """Some of the points (m x 2) lie in the entry's shape (within ``inflate_m``)."""
        p = np.asarray(pts, dtype=float).reshape(-1, 2)
        x0, y0, x1, y1 = e.aabb
        tol = self.inflate_m
        p = p[
            (p[:, 0] >= x0 - tol)
            & (p[:, 0] <= x1 + tol)
            & (p[:, 1] >= y0 - tol)
            & (p[:, 1] <= y1 + tol)
        ]
        return bool(len(p)) and bool((signed_distance_many(e.obstacle, p) <= tol).any())

    def insert(
        self, obstacle: Obstacle, points: np.ndarray | None = None, viewpoint_xy=None
    ) -> None:
        """Insert a new shape, the points (n x 2) it was fitted to and where they were seen
        from (2,) (see module doc)."""
        new = obstacle
        pts = np.zeros((0, 2)) if points is None else np.asarray(points, float).reshape(-1, 2)
        views = (
            np.zeros((0, 2))
            if viewpoint_xy is None
            else np.asarray(viewpoint_xy, dtype=float).reshape(1, 2)
        )
        changed = self._sweep_redundant(new, pts, views)
        if changed:
            new, pts, views = changed
        changed = changed is not None
        for _ in range(64):  # each pass removes one entry; bounded for safety
            hit = self._resolve_one(new, pts, views, changed)
            if hit is None:
                break
            if hit is _ABSORBED:
                return
            new, pts, views = hit
            changed = True
        self._add(new, pts, views)
        self._counts["inserted"] += 1

    def _sweep_redundant(self, new: Obstacle, pts: np.ndarray, views: np.ndarray):
        """Fold small stored shapes whose every point lies in ``new`` into it (a pole-sized
        disc left by a lone return on what is now seen to be a wall), in one pass. Returns the
        updated ``(new, points, views)``, or None if nothing was folded."""
        c = new.centre
        tol = self.inflate_m
        x0, y0, x1, y1 = _aabb(new)
        small_area = self.redundant_area_ratio * new.area
        folded = None
        for i in self._near_ids(
            float(c[0]), float(c[1]), new.bounding_radius + self.max_bounding_radius
        ):
            e = self._entries[i]
            if not (x0 <= e.cx <= x1 and y0 <= e.cy <= y1) or len(e.points) == 0:
                continue
            if e.obstacle.area > small_area:
                continue
            if float(signed_distance_many(new, e.points).max()) > tol:
                continue
            self._remove(i)
            self._counts["merged"] += 1
            pts = _stack(pts, e.points)
            views = self._merge_views(views, e.views)
            folded = (new, pts, views)
        return folded

    def _resolve_one(self, new: Obstacle, pts: np.ndarray, views: np.ndarray, changed: bool):
        """Settle ``new`` against one stored entry it touches: ``None`` (nothing left to
        settle), ``_ABSORBED`` (an entry already covers it), or the updated
        ``(shape, points, views)`` after that entry was folded into it."""
        c = new.centre
        cx, cy = float(c[0]), float(c[1])
        br = new.bounding_radius
        fam = family(new)
        tol = self.inflate_m
        gap = self.merge_gap_m
        nx0, ny0, nx1, ny1 = _aabb(new)
        for i in self._near_ids(cx, cy, br + gap + self.max_bounding_radius):
            e = self._entries[i]
            ox0, oy0, ox1, oy1 = e.aabb
            if ox0 > nx1 + gap or nx0 > ox1 + gap or oy0 > ny1 + gap or ny0 > oy1 + gap:
                continue  # bounding boxes apart: the shapes are too
            old = e.obstacle
            # Within the inflation margin counts as inside: noisy re-observations leave the
            # map alone instead of creeping it outwards. (Tested first: the common case.)
            if (
                ox0 <= nx0 + tol
                and oy0 <= ny0 + tol
                and ox1 >= nx1 - tol
                and oy1 >= ny1 - tol
                and contains(old, new, tol)
            ):
                # Points of the new view just outside (within the tolerance) still get
                # covered: the entry grows to them (bounded: they are real surface samples).
                grown = grow_to_cover(old, pts, self.grow_margin_m) if len(pts) else old
                if not changed and grown is old:
                    self._counts["contained"] += 1
                    self._absorb(e, pts, views)
                    return _ABSORBED
                self._remove(i)  # what new absorbed lies inside this entry: keep the entry
                self._counts["contained"] += 1
                return grown, _stack(e.points, pts), self._merge_views(e.views, views)
            if (
                nx0 <= ox0 + tol
                and ny0 <= oy0 + tol
                and nx1 >= ox1 - tol
                and ny1 >= oy1 - tol
                and contains(new, old, tol)
            ):
                self._remove(i)
                self._counts["merged"] += 1
                both, both_views = _stack(e.points, pts), self._merge_views(e.views, views)
                fit = None
                if isinstance(old, Box) and isinstance(new, Box) and len(both):
                    # Refit rather than take the new box whole: its own tilt would stay.
                    fit = refit_box(
                        old, new, both, both_views, self.grow_margin_m, self.depth_cap_m
                    )
                    if fit.area > (1.0 + self.merge_slack) * new.area:
                        fit = None
                if fit is None and len(e.points):
                    fit = grow_to_cover(new, e.points, self.grow_margin_m)
                return (new if fit is None else fit), both, both_views
            if separation(old, new) > self.merge_gap_m:
                continue
            a_old, a_new = old.area, new.area
            small, large = (old, new) if a_old <= a_new else (new, old)
            a_small, a_large = small.area, large.area
            both = _stack(e.points, pts)
            both_views = self._merge_views(e.views, views)
            boxes = isinstance(old, Box) and isinstance(new, Box) and len(both) > 0
            same_object = (
                len(both) > 0
                and signed_distance(large, small.centre) <= 0.0
                and (e.family == fam or a_large <= self.rival_area_ratio * max(a_small, 1e-9))
            )
            if same_object:
                if boxes:
                    result = refit_box(
                        old, new, both, both_views, self.grow_margin_m, self.depth_cap_m
                    )
                else:
                    winner = new if fit_residual(new, both) < fit_residual(old, both) else old
                    result = grow_to_cover(winner, both, self.grow_margin_m)
                limit = (1.0 + self.merge_slack) * (a_large + 0.5 * a_small)
            elif e.family == fam:
                # Neighbouring pieces of one surface (a wall seen bit by bit).
                if boxes:
                    result = refit_box(
                        old, new, both, both_views, self.grow_margin_m, self.depth_cap_m
                    )
                else:
                    result = enclose(old, new)
                limit = (1.0 + self.merge_slack) * (a_old + a_new)
                if result is not None and result.area > limit:
                    limit -= (1.0 + self.merge_slack) * intersection_area(old, new)
            else:
                continue
            if result is None or _thickens_wall(result, old, new, self.block_max_m):
                continue
            if result.area > limit and not (
                boxes and _block_sized(result, self.block_max_m, 2.0 * self.depth_cap_m)
            ):
                # Too much bigger than the two together. (A block-sized box may grow from two
                # faces into the whole block: the paper's growing cinder block.)
                continue
            self._remove(i)
            self._counts["merged" if e.family == fam else "replaced"] += 1
            return result, both, both_views
        return None

    def _absorb(self, e: _Entry, pts: np.ndarray, views: np.ndarray) -> None:
        """Keep a contained observation's evidence (while there is room) and viewpoint."""
        if len(pts) and len(e.points) < self.max_evidence:
            e.points = _thin(_stack(e.points, pts), self.max_evidence)
        if len(views):
            e.views = self._merge_views(e.views, views)


_DIRS = np.array([[1.0, 0.0], [0.0, 1.0], [0.7071, 0.7071], [0.7071, -0.7071]])


def _thickens_wall(result: Obstacle, a: Obstacle, b: Obstacle, block_max_m: float) -> bool:
    """A box longer than ``block_max_m`` (a wall, not a block) that comes out thicker than
    both boxes it was made of: e.g. the two walls of a corner, which must stay two boxes."""
    if not (isinstance(result, Box) and isinstance(a, Box) and isinstance(b, Box)):
        return False
    thick = 2.0 * float(min(result.half))
    return (
        2.0 * float(max(result.half)) > block_max_m
        and thick > 2.0 * max(float(min(a.half)), float(min(b.half))) + 0.05
    )


def _block_sized(o: Box, long_max_m: float, short_max_m: float) -> bool:
    """Small enough to be one block seen face by face (not the corner of two walls)."""
    return 2.0 * float(max(o.half)) <= long_max_m and 2.0 * float(min(o.half)) <= short_max_m


def _aabb(o: Obstacle) -> tuple[float, float, float, float]:
    if isinstance(o, Circle):
        x, y, r = float(o.centre[0]), float(o.centre[1]), o.radius
        return x - r, y - r, x + r, y + r
    v = o.vertices
    lo, hi = v.min(axis=0), v.max(axis=0)
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _thin(points: np.ndarray, n: int) -> np.ndarray:
    """At most ~``n`` points: an even subsample plus the extreme points along eight directions,
    so the extents a refit relies on survive the thinning."""
    if len(points) <= n:
        return points
    proj = points @ _DIRS.T
    keep = np.zeros(len(points), dtype=bool)
    keep[proj.argmin(axis=0)] = True
    keep[proj.argmax(axis=0)] = True
    keep[np.linspace(0, len(points) - 1, max(n - 8, 2)).round().astype(int)] = True
    return points[keep]


_ABSORBED = object()


def _stack(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if len(a) == 0:
        return b
    if len(b) == 0:
        return a
    return np.vstack((a, b))


def ray_crossings(
    obstacle: Obstacle,
    origins,
    dirs,
    free_len,
    margin_m: float,
    min_chord_m: float,
    depth_m: float = 0.0,
    entry_m=None,
) -> int:
    """How many rays pass completely through ``obstacle``: rays from ``origins`` (n x 2, m)
    along unit ``dirs`` (n x 2), seen free for ``free_len`` (n,) m (their range), that enter
    it ahead of their origin (t_in > 0: a ray from inside proves nothing about the shape around
    the sensor), leave it more than ``margin_m`` before their free length ends (the return lies
    beyond the far side, not on it), and run inside its core (the shape shrunk by ``depth_m``)
    over more than ``min_chord_m``. The core keeps rays that only graze the shape's rim from
    counting: the rim is where a fit guesses (past the silhouette, a wall's ends, the grow
    margin), a graze there can run long along an edge, and a real shape would be lost whole.
    ``entry_m`` (n,) m: a ray proves the space free only from there on, so it must enter the
    shape beyond it (a no-return ray may hide a hit under the sensor's minimum range).
    """
    return int(
        crossing_counts(
            [obstacle], origins, dirs, free_len, margin_m, min_chord_m, depth_m, entry_m=entry_m
        )[0]
    )


def crossing_counts(
    obstacles: list[Obstacle],
    origins,
    dirs,
    free_len,
    margin_m: float,
    min_chord_m: float,
    depth_m: float = 0.0,
    bounds=None,
    entry_m=None,
) -> np.ndarray:
    """:func:`ray_crossings` of many obstacles (k,) in one vectorized pass: circles exactly
    against every ray; polygons only against the rays that cross their bounding circle's core
    and reach it. ``bounds``: the obstacles' bounding circles ``(centres (k x 2), radii (k,))``
    if known (the map keeps them), else computed."""
    o = np.asarray(origins, dtype=float).reshape(-1, 2)
    d = np.asarray(dirs, dtype=float).reshape(-1, 2)
    free = np.asarray(free_len, dtype=float).reshape(-1)
    if not len(o) == len(d) == len(free):
        raise LocalMapError(
            f"origins, dirs, free_len: expected one row per ray; got "
            f"{len(o)}, {len(d)}, {len(free)}"
        )
    k, n = len(obstacles), len(o)
    out = np.zeros(k, dtype=int)
    if k == 0 or n == 0:
        return out
    if bounds is None:
        bounds = (
            np.array([ob.centre for ob in obstacles]),
            np.array([ob.bounding_radius for ob in obstacles]),
        )
    centres = np.asarray(bounds[0], dtype=float).reshape(k, 2)
    radii = np.asarray(bounds[1], dtype=float).reshape(k)
    reach = free - margin_m  # a shape must be left before this (m along each ray)
    entry = (
        np.zeros(n)
        if entry_m is None
        else np.broadcast_to(np.asarray(entry_m, dtype=float).reshape(-1), (n,))
    )
    # Shapes x rays (k x n): numpy reduces fast along the long, contiguous ray axis.
    along, off = _ray_frame(centres, o, d)
    circle = np.array([isinstance(ob, Circle) for ob in obstacles])
    ci, pi = np.flatnonzero(circle), np.flatnonzero(~circle)
    if ci.size:
        t_in, t_out, core = _circle_chords(along[ci], off[ci], radii[ci, None], depth_m)
        out[ci] = _passes_through(t_in, t_out, core, reach, min_chord_m, entry).sum(axis=1)
    if pi.size:
        # Polygon and core lie in the bounding circle and its core: only rays whose line
        # crosses that core and that reach the circle can pass the test.
        r = radii[pi, None]
        a = along[pi]
        pairs = np.flatnonzero(
            (np.abs(off[pi]) < r - depth_m) & (a + r > 0.0) & (a - r < reach)
        )  # polygon index * n + ray
        if pairs.size:
            planes = _halfplanes([obstacles[j] for j in pi])
            p_in, p_out = _polygon_chords(planes, pairs, o, d)
            # Most pairs fail here (their rays end on the shape): the core only for the rest.
            pairs = pairs[
                _passes_through(
                    p_in, p_out, p_out - p_in, reach[pairs % n], min_chord_m, entry[pairs % n]
                )
            ]
            if pairs.size:
                c_in, c_out = _polygon_chords(planes, pairs, o, d, depth_m)
                ok = c_out - c_in > min_chord_m
                out[pi] = np.bincount(pairs[ok] // n, minlength=pi.size)
    return out


def _passes_through(t_in, t_out, core_chord, reach, min_chord_m: float, entry) -> np.ndarray:
    """The clearing rule (see :func:`ray_crossings`) on a shape's chord ``[t_in, t_out]`` and
    its core's chord length (m along the ray), for rays free from ``entry`` up to ``reach``
    (the margin taken off)."""
    return (t_in > entry) & (t_out < reach) & (core_chord > min_chord_m)


def _ray_frame(
    centres: np.ndarray, origins: np.ndarray, dirs: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each point (k x 2) in the frame of each ray (n, unit directions): how far along the ray
    its foot lies and how far off the line it is (left positive), both k x n, m."""
    left = np.column_stack((-dirs[:, 1], dirs[:, 0]))
    along = centres @ dirs.T - np.einsum("ij,ij->i", origins, dirs)
    off = centres @ left.T - np.einsum("ij,ij->i", origins, left)
    return along, off


def _circle_chords(
    along: np.ndarray, off: np.ndarray, radii: np.ndarray, depth_m: float
) -> tuple[np.ndarray, ...]:
    """Where rays enter and leave discs whose centres lie ``along``, ``off`` the rays (m, see
    :func:`_ray_frame`): ``t_in, t_out`` (m along the ray; a line that misses gets the empty
    chord at its closest approach), and the chord length through each disc shrunk by
    ``depth_m``. ``radii`` broadcasts against ``off``."""
    off2 = off * off
    half = np.sqrt(np.maximum(radii * radii - off2, 0.0))
    core = np.sqrt(np.maximum(np.maximum(radii - depth_m, 0.0) ** 2 - off2, 0.0))
    return along - half, along + half, 2.0 * core


def _halfplanes(polygons: list[ConvexPolygon]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polygons' outward edge normals ``nx, ny`` and offsets ``b`` (each e x k; inside:
    ``nx x + ny y <= b``), padded to the most edges by repeating a polygon's first edge (the
    same half-plane twice changes nothing)."""
    planes = [ob.halfplanes for ob in polygons]
    e = max(len(off) for _, off in planes)
    nx = np.empty((e, len(polygons)))
    ny = np.empty((e, len(polygons)))
    offsets = np.empty((e, len(polygons)))
    for j, (nrm, off) in enumerate(planes):
        m = len(off)
        nx[:m, j], ny[:m, j], offsets[:m, j] = nrm[:, 0], nrm[:, 1], off
        nx[m:, j], ny[m:, j], offsets[m:, j] = nx[0, j], ny[0, j], offsets[0, j]
    return nx, ny, offsets


def _polygon_chords(
    halfplanes: tuple[np.ndarray, np.ndarray, np.ndarray],
    pairs: np.ndarray,
    origins: np.ndarray,
    dirs: np.ndarray,
    shrink_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """For each pair ``polygon * n + ray`` (p,) of a convex polygon (its half-planes from
    :func:`_halfplanes`) and one of the n rays: where the ray enters and leaves the polygon
    shrunk by ``shrink_m`` (every half-plane moved inwards), ``t_in, t_out`` (p,), m along the
    unit direction, by clipping its line to every edge's half-plane (the slab method;
    ``t_out <= t_in`` when it misses)."""
    n = len(origins)
    shape, ray = pairs // n, pairs % n
    # Edges x pairs (e x p), C order (np.take; fancy indexing would return Fortran order):
    # the reductions over the edges then run along contiguous rows, several times faster.
    nx, ny, offsets = (np.take(a, shape, axis=1) for a in halfplanes)
    # d(n . x)/dt: < 0 entering, > 0 leaving. (+ 0.0 turns -0.0 into +0.0, so that an edge
    # parallel to the ray divides to t = +inf, no limit, inside it and -inf, empty, outside.)
    rate = nx * dirs[ray, 0] + ny * dirs[ray, 1] + 0.0
    room = offsets - shrink_m - (nx * origins[ray, 0] + ny * origins[ray, 1])  # b - n . o
    entering = rate < 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = room / rate
    return (np.where(entering, t, -np.inf).max(axis=0), np.where(entering, np.inf, t).min(axis=0))


def fit_residual(obstacle: Obstacle, pts: np.ndarray) -> float:
    """Mean distance (m) of points from the obstacle boundary: how well it explains them."""
    return float(np.abs(signed_distance_many(obstacle, pts)).mean())


def _vertices(o: Obstacle) -> np.ndarray:
    return o.vertices if isinstance(o, ConvexPolygon) else o.polygon(16)


def separation(a: Obstacle, b: Obstacle) -> float:
    """A lower bound of the gap between two convex shapes (m); <= 0 when they overlap."""
    if isinstance(a, Circle) and isinstance(b, Circle):
        return math.hypot(*(a.centre - b.centre)) - a.radius - b.radius
    if isinstance(a, Circle):
        a, b = b, a
    if isinstance(b, Circle):
        return signed_distance(a, b.centre) - b.radius
    # Separating-axis test over both polygons' edge normals.
    best = -math.inf
    for p, q in ((a, b), (b, a)):
        n, off = p.halfplanes
        gap = (q.vertices @ n.T).min(axis=0) - off
        best = max(best, float(gap.max()))
    return best


def intersection_area(a: Obstacle, b: Obstacle) -> float:
    """Area (m^2) of the overlap of two shapes of one family (circles exact, polygons exact)."""
    if isinstance(a, Circle) and isinstance(b, Circle):
        d = math.hypot(*(a.centre - b.centre))
        r1, r2 = a.radius, b.radius
        if d >= r1 + r2:
            return 0.0
        if d <= abs(r1 - r2):
            return math.pi * min(r1, r2) ** 2
        c1 = max(-1.0, min(1.0, (d * d + r1 * r1 - r2 * r2) / (2 * d * r1)))
        c2 = max(-1.0, min(1.0, (d * d + r2 * r2 - r1 * r1) / (2 * d * r2)))
        k = (-d + r1 + r2) * (d + r1 - r2) * (d - r1 + r2) * (d + r1 + r2)
        return r1 * r1 * math.acos(c1) + r2 * r2 * math.acos(c2) - 0.5 * math.sqrt(max(k, 0.0))
    poly = _clip_convex(_vertices(a), _vertices(b))
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex polygon ``subject`` inside convex ``clip`` (CCW)."""
    out = [tuple(p) for p in subject]
    n = len(clip)
    for i in range(n):
        if not out:
            break
        ax, ay = clip[i]
        bx, by = clip[(i + 1) % n]
        ex, ey = bx - ax, by - ay
        inp, out = out, []
        m = len(inp)
        for j in range(m):
            px, py = inp[j - 1]
            qx, qy = inp[j]
            sp = ex * (py - ay) - ey * (px - ax)
            sq = ex * (qy - ay) - ey * (qx - ax)
            if sq >= 0:
                if sp < 0:
                    t = sp / (sp - sq)
                    out.append((px + t * (qx - px), py + t * (qy - py)))
                out.append((qx, qy))
            elif sp >= 0:
                t = sp / (sp - sq)
                out.append((px + t * (qx - px), py + t * (qy - py)))
    return np.array(out).reshape(-1, 2)


def contains(outer: Obstacle, inner: Obstacle, tol_m: float = 0.01) -> bool:
    """``inner`` lies inside ``outer`` (within ``tol_m``)."""
    if isinstance(inner, Circle):
        if isinstance(outer, Circle):
            return math.hypot(*(outer.centre - inner.centre)) + inner.radius <= outer.radius + tol_m
        return signed_distance(outer, inner.centre) + inner.radius <= tol_m
    return bool(np.all(signed_distance_many(outer, _vertices(inner)) <= tol_m))


def enclose(old: Obstacle, new: Obstacle) -> Obstacle | None:
    """The enclosing shape of two of the same family (module doc), or None."""
    if isinstance(old, Circle) and isinstance(new, Circle):
        d = float(math.hypot(*(new.centre - old.centre)))
        if d + new.radius <= old.radius:
            return old
        if d + old.radius <= new.radius:
            return new
        r = 0.5 * (d + old.radius + new.radius)
        u = (new.centre - old.centre) / d
        return Circle(old.centre + (r - old.radius) * u, r)
    if isinstance(old, Box) and isinstance(new, Box):
        return min_area_box(np.vstack((old.vertices, new.vertices)))
    if family(old) == family(new) == "polygon":
        return ConvexPolygon(_simplify(convex_hull(np.vstack((old.vertices, new.vertices)))))
    return None


def refit_box(
    a: Box,
    b: Box,
    evidence: np.ndarray,
    views: np.ndarray,
    margin_m: float,
    depth_cap_m: float = 0.35,
) -> Box:
    """One box for two box hypotheses of one surface, from their evidence.

    The frame is whichever of a's, b's or the evidence's principal direction puts the evidence
    closest to the faces of its bounding box (mean distance to the nearest face: the bulk of a
    wall decides, not a few points such as an extended end), so one early tilted estimate does
    not tilt a wall. The box covers the evidence (by ``margin_m``) and, on each side no
    viewpoint has looked at (the robot saw free space in front of every side it looked at),
    the two boxes' extent beyond it: their assumed depth behind what was seen, at most
    ``depth_cap_m`` from the seen face. A tilted box's far corners are not carried over, and
    repeated merges do not thicken a wall.
    """
    ev = np.asarray(evidence, dtype=float)
    q = ev - ev.mean(axis=0)
    sxx, syy, sxy = float(q[:, 0] @ q[:, 0]), float(q[:, 1] @ q[:, 1]), float(q[:, 0] @ q[:, 1])
    yaws = np.array([a.yaw, b.yaw, 0.5 * math.atan2(2.0 * sxy, sxx - syy)])
    c, s = np.cos(yaws), np.sin(yaws)
    su = ev @ np.vstack((c, s))  # (n, 3): the three candidate frames at once
    sv = ev @ np.vstack((-s, c))
    su_lo, su_hi, sv_lo, sv_hi = su.min(0), su.max(0), sv.min(0), sv.max(0)
    near = np.minimum(np.minimum(su - su_lo, su_hi - su), np.minimum(sv - sv_lo, sv_hi - sv))
    k = int(np.argmin(near.mean(axis=0)))
    yaw, cy, sy = float(yaws[k]), float(c[k]), float(s[k])
    u, v = np.array([cy, sy]), np.array([-sy, cy])
    frame = np.array([u, v])
    bx = np.vstack((a.vertices, b.vertices)) @ frame.T  # (8, 2) box corners in the frame
    e_lo = np.array([su_lo[k], sv_lo[k]]) - margin_m
    e_hi = np.array([su_hi[k], sv_hi[k]]) + margin_m
    vws = np.asarray(views, dtype=float).reshape(-1, 2) @ frame.T
    lo, hi = e_lo.copy(), e_hi.copy()
    for ax in (0, 1):
        other = 1 - ax
        # A side was looked at if a viewpoint lies beyond it, across from the seen points (one
        # off to the side may have seen only an end, or been blocked).
        across = (vws[:, other] >= e_lo[other] - depth_cap_m) & (
            vws[:, other] <= e_hi[other] + depth_cap_m
        )
        seen_lo = bool(np.any(across & (vws[:, ax] < e_lo[ax])))
        seen_hi = bool(np.any(across & (vws[:, ax] > e_hi[ax])))
        # Depth counts from the face the robot saw (the far side of the evidence on that
        # axis), so stray points of another face near a corner do not deepen it further.
        if not seen_lo:
            lo[ax] = min(e_lo[ax], max(float(bx[:, ax].min()), e_hi[ax] - depth_cap_m))
        if not seen_hi:
            hi[ax] = max(e_hi[ax], min(float(bx[:, ax].max()), e_lo[ax] + depth_cap_m))
    mid = 0.5 * (lo + hi)
    return Box.fast(mid[0] * u + mid[1] * v, 0.5 * (hi - lo), yaw)


def min_area_box(cloud: np.ndarray) -> Box:
    """The smallest oriented box around a few points. One side of it lies along an edge of
    their hull, so trying every direction between two points finds it. Two collinear pieces of
    a wall then merge along the wall, whatever their own small tilts."""
    p = np.asarray(cloud, dtype=float)
    i, j = np.triu_indices(len(p), 1)
    d = p[j] - p[i]
    keep = (d * d).sum(axis=1) > 1e-18
    if not keep.any():
        return _box_in_frame(p, 0.0)
    yaws = np.arctan2(d[keep, 1], d[keep, 0])
    c, s = np.cos(yaws), np.sin(yaws)
    su = p @ np.vstack((c, s))  # (n_points, n_directions)
    sv = p @ np.vstack((-s, c))
    areas = (su.max(0) - su.min(0)) * (sv.max(0) - sv.min(0))
    return _box_in_frame(p, float(yaws[int(np.argmin(areas))]))


def _box_in_frame(cloud: np.ndarray, yaw: float) -> Box:
    c, s = math.cos(yaw), math.sin(yaw)
    u, v = np.array([c, s]), np.array([-s, c])
    su, sv = cloud @ u, cloud @ v
    cu, cv = 0.5 * (su.min() + su.max()), 0.5 * (sv.min() + sv.max())
    half = [0.5 * (su.max() - su.min()), 0.5 * (sv.max() - sv.min())]
    return Box.fast(cu * u + cv * v, half, yaw)


def grow_to_cover(o: Obstacle, pts: np.ndarray, margin_m: float) -> Obstacle:
    """The obstacle, enlarged so every point is inside it by ``margin_m``."""
    if len(pts) == 0:
        return o
    sd = signed_distance_many(o, pts)
    out = pts[sd > -margin_m]
    if len(out) == 0:
        return o
    if isinstance(o, Circle):
        r = float(np.sqrt(((out - o.centre) ** 2).sum(axis=1)).max()) + margin_m
        return Circle(o.centre, max(o.radius, r))
    m = margin_m
    cloud = np.vstack((o.vertices, out + [m, m], out + [-m, m], out + [m, -m], out - [m, m]))
    if isinstance(o, Box):
        return _box_in_frame(cloud, o.yaw)
    return ConvexPolygon(_simplify(convex_hull(cloud)))


def convex_hull(pts: np.ndarray) -> np.ndarray:
    """Counter-clockwise convex hull (Andrew's monotone chain) of points (n x 2)."""
    p = np.unique(np.asarray(pts, dtype=float).round(9), axis=0)
    if len(p) < 3:
        return p
    pl = p.tolist()

    def half(seq):
        out: list = []
        for q in seq:
            while (
                len(out) >= 2
                and (
                    (out[-1][0] - out[-2][0]) * (q[1] - out[-2][1])
                    - (out[-1][1] - out[-2][1]) * (q[0] - out[-2][0])
                )
                <= 0
            ):
                out.pop()
            out.append(q)
        return out

    lower, upper = half(pl), half(pl[::-1])
    return np.array(lower[:-1] + upper[:-1])


def _simplify(v: np.ndarray, area_tol_m2: float = 1e-4) -> np.ndarray:
    """Drop hull vertices whose removal loses less than ``area_tol_m2`` (near-collinear or
    near-duplicate), so repeated merges do not pile up vertices."""
    v = [tuple(q) for q in v]
    while len(v) > 3:
        n = len(v)
        areas = [
            0.5
            * abs(
                (v[i][0] - v[i - 1][0]) * (v[(i + 1) % n][1] - v[i - 1][1])
                - (v[i][1] - v[i - 1][1]) * (v[(i + 1) % n][0] - v[i - 1][0])
            )
            for i in range(n)
        ]
        i = int(np.argmin(areas))
        if areas[i] >= area_tol_m2:
            break
        del v[i]
    return np.array(v)
