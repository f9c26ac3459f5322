"""Obstacle geometry, the one place for it: circle, oriented box, triangle and convex polygon.

The agent's local map holds these shapes (paper §Obstacle modeling); the world, the metrics and
the scenario checks use them for the obstacles of a scenario or a ``protocol.Obstacle`` message.
Each model answers what the safe-region builder needs: its centre and bounding radius, the closest
boundary point to a query point, the signed distance, and the supporting halfspace facing a point.

Halfspaces are ``(a, b)`` meaning the free side ``{x : a . x <= b}`` with ``|a| = 1``. For a point
``p`` outside the obstacle, the halfspace through the boundary point ``q`` nearest to ``p`` with
normal ``(q - p)/|q - p|`` contains ``p`` and excludes the whole (convex) obstacle. For a box it is
the paper's "extended edge" when ``q`` lies on a face, and the perpendicular at a corner; for a
circle it is the tangent. All lengths in m, angles in rad.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.hypot(v[0], v[1]))
    return v / n if n > 1e-12 else np.array([1.0, 0.0])


@dataclass(eq=False)
class Circle:
    """A disc of ``radius`` m around ``centre``."""

    centre: np.ndarray
    radius: float
    kind = "circle"

    def __post_init__(self) -> None:
        self.centre = np.asarray(self.centre, dtype=float).reshape(2)
        self.radius = float(self.radius)

    @property
    def bounding_radius(self) -> float:
        return self.radius

    @property
    def area(self) -> float:
        return float(np.pi * self.radius**2)

    def signed_distance(self, p: np.ndarray) -> float:
        return float(np.hypot(*(np.asarray(p, float) - self.centre)) - self.radius)

    def signed_distance_many(self, pts: np.ndarray) -> np.ndarray:
        """Signed distances of many points (n x 2) -> (n,)."""
        return np.linalg.norm(np.asarray(pts, float) - self.centre, axis=1) - self.radius

    def closest_point(self, p: np.ndarray) -> np.ndarray:
        """Boundary point nearest to ``p``."""
        return self.centre + self.radius * _unit(np.asarray(p, float) - self.centre)

    def halfspace_facing(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """Tangent halfspace at the boundary point nearest to ``p``, obstacle on the far side."""
        a = _unit(self.centre - np.asarray(p, float))
        return a, float(a @ self.centre - self.radius)

    def polygon(self, n: int = 24) -> np.ndarray:
        """An outline (n x 2) for drawing."""
        th = np.linspace(0, 2 * np.pi, n, endpoint=False)
        return self.centre + self.radius * np.c_[np.cos(th), np.sin(th)]


@dataclass(eq=False)
class ConvexPolygon:
    """A convex polygon given by counter-clockwise ``vertices`` (n x 2)."""

    vertices: np.ndarray
    kind = "polygon"
    _normals: np.ndarray = field(init=False, repr=False)
    _offsets: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float).reshape(-1, 2)
        if _signed_area(v) < 0:
            v = v[::-1].copy()
        self.vertices = v
        edges = np.roll(v, -1, axis=0) - v
        normals = np.c_[edges[:, 1], -edges[:, 0]]  # outward for CCW order
        lengths = np.linalg.norm(normals, axis=1, keepdims=True)
        self._normals = normals / np.maximum(lengths, 1e-12)
        self._offsets = np.einsum("ij,ij->i", self._normals, v)

    @property
    def halfplanes(self) -> tuple[np.ndarray, np.ndarray]:
        """Outward unit edge normals (n x 2) and offsets (n,), m: inside is ``normals @ x <=
        offsets``. Read-only views; the polygon owns them."""
        return self._normals, self._offsets

    @property
    def centre(self) -> np.ndarray:
        return self.vertices.mean(axis=0)

    @property
    def bounding_radius(self) -> float:
        return float(np.max(np.linalg.norm(self.vertices - self.centre, axis=1)))

    @property
    def area(self) -> float:
        return float(_signed_area(self.vertices))

    def contains(self, p: np.ndarray) -> bool:
        return bool(np.all(self._normals @ np.asarray(p, float) <= self._offsets))

    def closest_point(self, p: np.ndarray) -> np.ndarray:
        """Boundary point nearest to ``p`` (inside or outside)."""
        p = np.asarray(p, float)
        a = self.vertices
        b = np.roll(a, -1, axis=0)
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum((ab * ab).sum(1), 1e-24), 0, 1)
        q = a + t[:, None] * ab
        return q[np.argmin(((q - p) ** 2).sum(1))]

    def signed_distance(self, p: np.ndarray) -> float:
        p = np.asarray(p, float)
        d = float(np.hypot(*(self.closest_point(p) - p)))
        return -d if self.contains(p) else d

    def signed_distance_many(self, pts: np.ndarray) -> np.ndarray:
        """Signed distances of many points (n x 2) -> (n,)."""
        pts = np.asarray(pts, float)
        a = self.vertices[None, :, :]
        ab = np.roll(self.vertices, -1, axis=0)[None] - a
        ap = pts[:, None, :] - a
        t = np.clip((ap * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-24), 0, 1)
        d = np.linalg.norm(ap - t[..., None] * ab, axis=-1).min(axis=1)
        inside = np.all(pts @ self._normals.T <= self._offsets, axis=1)
        return np.where(inside, -d, d)

    def halfspace_facing(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """Supporting halfspace at the boundary point nearest to ``p``, obstacle on the far side.

        If ``p`` is inside, the face nearest to ``p`` is used and ``p`` violates the halfspace.
        """
        p = np.asarray(p, float)
        q = self.closest_point(p)
        if self.contains(p):
            i = int(np.argmax(self._normals @ p - self._offsets))
            a = -self._normals[i]
            return a, float(a @ q)
        a = _unit(q - p)
        # Obstacle entirely on the far side: b = min over vertices of a . v (equals a . q).
        return a, float(np.min(self.vertices @ a))

    def polygon(self, n: int = 0) -> np.ndarray:
        return self.vertices.copy()


class Box(ConvexPolygon):
    """An oriented rectangle: ``centre`` (m), ``half`` extents (m) along its axes, ``yaw`` (rad)."""

    kind = "box"

    def __init__(self, centre: np.ndarray, half: np.ndarray, yaw: float = 0.0) -> None:
        self.box_centre = np.asarray(centre, dtype=float).reshape(2)
        self.half = np.abs(np.asarray(half, dtype=float).reshape(2))
        self.yaw = float(yaw)
        super().__init__(box_corners(self.box_centre, self.half, self.yaw))

    @classmethod
    def fast(cls, centre, half, yaw: float = 0.0) -> Box:
        """The same box as ``Box(centre, half, yaw)``, built without the generic polygon setup
        (~10x faster: perception builds thousands per second). Edge normals in closed form."""
        box = cls.__new__(cls)
        cx, cy = float(centre[0]), float(centre[1])
        hx, hy = abs(float(half[0])), abs(float(half[1]))
        c, s = math.cos(yaw), math.sin(yaw)
        ux, uy, vx, vy = c * hx, s * hx, -s * hy, c * hy
        box.box_centre = np.array([cx, cy])
        box.half = np.array([hx, hy])
        box.yaw = float(yaw)
        box.vertices = np.array(
            [
                [cx + ux + vx, cy + uy + vy],
                [cx - ux + vx, cy - uy + vy],
                [cx - ux - vx, cy - uy - vy],
                [cx + ux - vx, cy + uy - vy],
            ]
        )
        pu, pv = c * cx + s * cy, -s * cx + c * cy  # centre along the box axes
        box._normals = np.array([[-s, c], [-c, -s], [s, -c], [c, s]])
        box._offsets = np.array([pv + hy, -pu + hx, -pv + hy, pu + hx])
        return box

    @property
    def centre(self) -> np.ndarray:
        return self.box_centre

    @property
    def area(self) -> float:
        return float(4.0 * self.half[0] * self.half[1])

    @property
    def bounding_radius(self) -> float:
        return float(math.hypot(self.half[0], self.half[1]))

    def __repr__(self) -> str:
        return f"Box(centre={self.box_centre.tolist()}, half={self.half.tolist()}, yaw={self.yaw})"


class Triangle(ConvexPolygon):
    """A triangle given by its three vertices (3 x 2, m)."""

    kind = "triangle"

    def __init__(self, vertices: np.ndarray) -> None:
        super().__init__(np.asarray(vertices, dtype=float).reshape(3, 2))


Obstacle = Circle | Box | Triangle | ConvexPolygon


def from_message(o) -> Obstacle:
    """The model of a wire/scenario obstacle (``protocol.Obstacle``: circle, box or polygon)."""
    if o.kind == "circle":
        return Circle(o.c, o.r)
    if o.kind == "box":
        return Box(o.c, o.half, o.yaw or 0.0)
    if o.kind == "polygon":
        return ConvexPolygon(o.pts)
    raise ValueError(f"obstacle kind: expected circle, box or polygon, got {o.kind!r}")


def to_message(shape: Obstacle):
    """A shape as a wire record (``protocol.Obstacle``): a circle or a box as itself, a
    triangle or polygon as a polygon of at most ``MAX_POLYGON_PTS`` vertices (a larger one
    keeps evenly spaced vertices: a convex polygon inside it). ``from_message`` reverses it."""
    from protocol.messages import MAX_POLYGON_PTS
    from protocol.messages import Obstacle as Record

    if isinstance(shape, Circle):
        return Record(kind="circle", c=np.array(shape.centre, float), r=float(shape.radius))
    if isinstance(shape, Box):
        return Record(
            kind="box",
            c=np.array(shape.box_centre, float),
            half=np.array(shape.half, float),
            yaw=float(shape.yaw),
        )
    v = np.asarray(shape.vertices, float).reshape(-1, 2)
    if len(v) > MAX_POLYGON_PTS:
        v = v[np.linspace(0, len(v), MAX_POLYGON_PTS, endpoint=False).astype(int)]
    return Record(kind="polygon", pts=v)


def box_corners(centre, half, yaw: float = 0.0) -> np.ndarray:
    """Corners (4 x 2, counter-clockwise) of a box: ``centre`` (m), ``half`` extents (m) along
    its axes, turned by ``yaw`` (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
    corners = corners * np.abs(np.asarray(half, float))
    return corners @ rot.T + np.asarray(centre, float).reshape(2)


def signed_distance_many(obstacle: Obstacle, pts: np.ndarray) -> np.ndarray:
    """Signed distances (n,) of points (n x 2) from the obstacle boundary, m (< 0 inside).

    Boxes in closed form: the local map's hot loop calls this thousands of times a second."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    if isinstance(obstacle, Box):
        c, s = math.cos(obstacle.yaw), math.sin(obstacle.yaw)
        d = pts - obstacle.box_centre
        lx = np.abs(d[:, 0] * c + d[:, 1] * s) - obstacle.half[0]
        ly = np.abs(-d[:, 0] * s + d[:, 1] * c) - obstacle.half[1]
        out = np.hypot(np.maximum(lx, 0.0), np.maximum(ly, 0.0))
        return out + np.minimum(np.maximum(lx, ly), 0.0)
    return obstacle.signed_distance_many(pts)


def signed_distance(obstacle: Obstacle, p: np.ndarray) -> float:
    """Signed distance (m, < 0 inside) of one point from the obstacle boundary."""
    if isinstance(obstacle, Circle):
        return math.hypot(p[0] - obstacle.centre[0], p[1] - obstacle.centre[1]) - obstacle.radius
    if isinstance(obstacle, Box):
        return float(signed_distance_many(obstacle, p)[0])
    return float(obstacle.signed_distance(p))


def is_complete(o) -> bool:
    """Whether a ``protocol.Obstacle`` record has the fields its kind needs (recordings and
    the network may hold partial ones)."""
    if o.kind == "circle":
        return o.c is not None and o.r is not None
    if o.kind == "box":
        return o.c is not None and o.half is not None
    return o.kind == "polygon" and o.pts is not None


def obstacle_vertices(o) -> np.ndarray | None:
    """Counter-clockwise vertices (k x 2, m) of a box or polygon ``protocol.Obstacle``; None for
    a circle."""
    return None if o.kind == "circle" else from_message(o).vertices


def obstacle_distances(o, pts: np.ndarray) -> np.ndarray:
    """Signed distances (k,) of points (k x 2) from a ``protocol.Obstacle``, m (< 0 inside)."""
    return signed_distance_many(from_message(o), pts)


def obstacle_distance(o, p: np.ndarray) -> float:
    """Signed distance (m, < 0 inside) of one point from a ``protocol.Obstacle``."""
    return float(obstacle_distances(o, np.asarray(p, float))[0])


def _signed_area(v: np.ndarray) -> float:
    x, y = v[:, 0], v[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
