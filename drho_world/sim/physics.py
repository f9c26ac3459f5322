"""pymunk geometry of the world: static obstacles, robot bodies, contact episodes.

The space has no gravity and no damping (a top view). Obstacles are static shapes on the space's
static body; robots are dynamic circles with an infinite moment of inertia, so contacts push them
but never spin them (their heading is set by their controller). A robot's velocity command is
applied as the force that makes pymunk's velocity integration land exactly on it, *before* the
contact solver runs: contacts then still act on the commanded velocity (see ``drive``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pymunk

from protocol import Obstacle, geometry

try:  # pymunk 7.x: the cffi module its wrappers use (the same calls, minus the wrappers' cost)
    from pymunk._chipmunk import ffi as _ffi
    from pymunk._chipmunk import lib as _lib

    _LOW_LEVEL = all(
        hasattr(_lib, f)
        for f in (
            "cpBodyGetPosition",
            "cpBodyGetVelocity",
            "cpBodyGetAngle",
            "cpBodyGetMass",
            "cpBodySetForce",
            "cpBodySetAngularVelocity",
        )
    ) and hasattr(pymunk.Body(1.0, 1.0), "_body")
    if _LOW_LEVEL:
        _get_position, _get_velocity = _lib.cpBodyGetPosition, _lib.cpBodyGetVelocity
        _get_angle, _get_mass = _lib.cpBodyGetAngle, _lib.cpBodyGetMass
        _set_force, _set_angular_velocity = _lib.cpBodySetForce, _lib.cpBodySetAngularVelocity
    _LOW_LEVEL_ARBITER = all(
        hasattr(_lib, f) for f in ("cpArbiterGetContactPointSet", "cpArbiterGetShapes")
    )
except ImportError:  # pragma: no cover
    _LOW_LEVEL = _LOW_LEVEL_ARBITER = False

ROBOT_TYPE = 1
OBSTACLE_TYPE = 2

# Robots/obstacles are hard: no bounce; a little friction so grazing contacts slow a robot.
ELASTICITY = 0.0
FRICTION = 0.3
# pymunk's default slop (0.1 "units") would let 10 cm of overlap stand uncorrected.
COLLISION_SLOP_M = 1e-3


class PhysicsError(ValueError):
    """An obstacle or body that cannot be built."""


def obstacle_shape(body: pymunk.Body, obs: Obstacle) -> pymunk.Shape:
    """A pymunk shape for one obstacle, attached to ``body`` (normally the static body)."""
    if obs.kind == "circle":
        c = np.asarray(obs.c, float).reshape(2)
        shape: pymunk.Shape = pymunk.Circle(body, float(obs.r), (float(c[0]), float(c[1])))
    elif obs.kind in ("box", "polygon"):
        verts = geometry.obstacle_vertices(obs)
        # radius 0: the shape is exactly the polygon (pymunk would round its corners otherwise).
        shape = pymunk.Poly(body, [tuple(p) for p in verts.tolist()], None, 0.0)
    else:
        raise PhysicsError(f"obstacle kind: expected circle, box or polygon, got {obs.kind!r}")
    shape.collision_type = OBSTACLE_TYPE
    shape.elasticity = ELASTICITY
    shape.friction = FRICTION
    return shape


def new_space() -> pymunk.Space:
    """An empty top-view space: no gravity, no damping, tight collision slop."""
    space = pymunk.Space()
    space.gravity = (0.0, 0.0)
    space.damping = 1.0
    space.collision_slop = COLLISION_SLOP_M
    return space


def add_obstacles(space: pymunk.Space, obstacles: Sequence[Obstacle]) -> list[pymunk.Shape]:
    """Add static obstacle shapes; ``shape.obstacle_index`` is the obstacle's index."""
    shapes = []
    for i, obs in enumerate(obstacles):
        shape = obstacle_shape(space.static_body, obs)
        shape.obstacle_index = i
        shapes.append(shape)
    if shapes:
        space.add(*shapes)
    return shapes


def static_space(obstacles: Sequence[Obstacle]) -> pymunk.Space:
    """A space holding just these static obstacles (for LiDAR casts offline)."""
    space = new_space()
    add_obstacles(space, obstacles)
    return space


@dataclass
class RobotBody:
    """One robot's pymunk body and shape; ``group`` is its ShapeFilter group (1-based)."""

    name: str
    body: pymunk.Body
    shape: pymunk.Circle
    group: int

    @property
    def lidar_filter(self) -> pymunk.ShapeFilter:
        """A filter that sees everything but this robot's own shape."""
        return pymunk.ShapeFilter(group=self.group)

    def __post_init__(self) -> None:
        self._cbody = self.body._body if _LOW_LEVEL else None

    def state(self) -> tuple[float, float, float, float, float]:
        """``(x, y, yaw, vx, vy)`` of the body: m, rad, m/s (the same numbers as
        ``body.position``, ``body.angle`` and ``body.velocity``, read in one go)."""
        b = self._cbody
        if b is not None:
            p = _get_position(b)
            v = _get_velocity(b)
            return p.x, p.y, _get_angle(b), v.x, v.y
        body = self.body  # pragma: no cover
        (x, y), (vx, vy) = body.position, body.velocity  # pragma: no cover
        return x, y, body.angle, vx, vy  # pragma: no cover

    def command(
        self, vx_cmd: float, vy_cmd: float, yaw_rate_rps: float, dt_s: float, vx: float, vy: float
    ) -> None:
        """``drive`` for a body whose current velocity ``(vx, vy)`` the caller has just read."""
        b = self._cbody
        if b is not None:
            m = _get_mass(b)
            _set_force(b, (m * (vx_cmd - vx) / dt_s, m * (vy_cmd - vy) / dt_s))
            _set_angular_velocity(b, yaw_rate_rps)
            return
        body = self.body  # pragma: no cover
        m = body.mass  # pragma: no cover
        body.force = (m * (vx_cmd - vx) / dt_s, m * (vy_cmd - vy) / dt_s)  # pragma: no cover
        body.angular_velocity = yaw_rate_rps  # pragma: no cover


def add_robot(
    space: pymunk.Space,
    name: str,
    radius_m: float,
    mass_kg: float,
    xy: Sequence[float],
    yaw_rad: float,
    group: int,
) -> RobotBody:
    """A dynamic disc robot at ``xy`` (m) heading ``yaw_rad``; it never spins from contacts."""
    if not (radius_m > 0 and mass_kg > 0):
        raise PhysicsError(f"robot {name}: radius and mass must be > 0")
    body = pymunk.Body(mass_kg, math.inf)
    body.position = (float(xy[0]), float(xy[1]))
    body.angle = float(yaw_rad)
    shape = pymunk.Circle(body, float(radius_m))
    shape.collision_type = ROBOT_TYPE
    shape.elasticity = ELASTICITY
    shape.friction = FRICTION
    shape.filter = pymunk.ShapeFilter(group=group)
    shape.robot_name = name
    space.add(body, shape)
    return RobotBody(name, body, shape, group)


def drive(rb: RobotBody, v_xy: Sequence[float], yaw_rate_rps: float, dt_s: float) -> None:
    """Command the body's velocity for the next step (call right before ``space.step(dt_s)``).

    pymunk integrates positions first (with the velocity the last solve left, contacts included),
    then velocities from forces, then solves contacts. The force ``m (v_cmd - v)/dt`` makes the
    velocity integration hit ``v_cmd`` exactly, and the contact solver then corrects it, so the
    body moves with the commanded velocity except where something pushes back.
    """
    vx, vy = rb.body.velocity
    rb.command(float(v_xy[0]), float(v_xy[1]), float(yaw_rate_rps), dt_s, vx, vy)


@dataclass
class Episode:
    """One contact episode between a robot and another robot or an obstacle."""

    a: str
    b: str
    t_begin_s: float
    depth_m: float = 0.0


@dataclass
class ContactTracker:
    """Turns pymunk begin/pre-solve/separate callbacks into contact episodes.

    Each touching pair is one episode from ``begin`` to ``separate``; its depth is the largest
    penetration seen by any pre-solve in between. ``now_s`` must be set to the sim time of the step
    being taken. Finished and started episodes queue in ``began``/``ended`` until drained.
    """

    now_s: float = 0.0
    active: dict = field(default_factory=dict)
    began: list = field(default_factory=list)
    ended: list = field(default_factory=list)

    def install(self, space: pymunk.Space) -> None:
        if _LOW_LEVEL_ARBITER:  # out-parameters for cpArbiterGetShapes, allocated once
            self._shape_a, self._shape_b = _ffi.new("cpShape *[1]"), _ffi.new("cpShape *[1]")
        for other in (ROBOT_TYPE, OBSTACLE_TYPE):
            space.on_collision(
                ROBOT_TYPE,
                other,
                begin=self._begin,
                pre_solve=self._pre_solve,
                separate=self._separate,
            )

    def _parties(self, arbiter: pymunk.Arbiter) -> tuple[str, str, tuple[int, int]]:
        s1, s2 = arbiter.shapes
        key = self._key(arbiter)
        n1 = getattr(s1, "robot_name", None)
        n2 = getattr(s2, "robot_name", None)
        if n1 is not None and n2 is not None:
            a, b = sorted((n1, n2))
        elif n1 is not None:
            a, b = n1, f"obstacle:{s2.obstacle_index}"
        else:
            a, b = n2, f"obstacle:{s1.obstacle_index}"
        return a, b, key

    def _key(self, arbiter: pymunk.Arbiter) -> tuple[int, int]:
        """The touching pair's identity, whichever order the arbiter names the shapes in (the
        shapes' Chipmunk addresses: no Python objects looked up, this runs every step)."""
        if _LOW_LEVEL_ARBITER:
            sa, sb = self._shape_a, self._shape_b
            _lib.cpArbiterGetShapes(arbiter._arbiter, sa, sb)
            a, b = int(_ffi.cast("uintptr_t", sa[0])), int(_ffi.cast("uintptr_t", sb[0]))
        else:  # pragma: no cover
            s1, s2 = arbiter.shapes
            a, b = id(s1), id(s2)
        return (a, b) if a < b else (b, a)

    @staticmethod
    def _depth(arbiter: pymunk.Arbiter) -> float:
        """The largest penetration (m) among the arbiter's contact points, at least 0."""
        if _LOW_LEVEL_ARBITER:  # pymunk's contact_point_set builds Python objects per point
            cps = _lib.cpArbiterGetContactPointSet(arbiter._arbiter)
            depth = 0.0
            for i in range(cps.count):
                depth = max(depth, -cps.points[i].distance)
            return depth
        pts = arbiter.contact_point_set.points  # pragma: no cover
        return max([0.0] + [-p.distance for p in pts])  # pragma: no cover

    def _begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        a, b, key = self._parties(arbiter)
        ep = Episode(a, b, self.now_s, self._depth(arbiter))
        self.active[key] = ep
        self.began.append(ep)

    def _pre_solve(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        # Every step of every touching pair: only the key, not the names.
        ep = self.active.get(self._key(arbiter))
        if ep is not None:
            ep.depth_m = max(ep.depth_m, self._depth(arbiter))

    def _separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        ep = self.active.pop(self._key(arbiter), None)
        if ep is not None:
            self.ended.append(ep)

    def drain(self) -> tuple[list[Episode], list[Episode]]:
        began, ended = self.began, self.ended
        self.began, self.ended = [], []
        return began, ended
