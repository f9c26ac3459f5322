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

from protocol import Obstacle

ROBOT_TYPE = 1
OBSTACLE_TYPE = 2

# Robots/obstacles are hard: no bounce; a little friction so grazing contacts slow a robot.
ELASTICITY = 0.0
FRICTION = 0.3
# pymunk's default slop (0.1 "units") would let 10 cm of overlap stand uncorrected.
COLLISION_SLOP_M = 1e-3


class PhysicsError(ValueError):
    """An obstacle or body that cannot be built."""


def obstacle_vertices(obs: Obstacle) -> np.ndarray | None:
    """Counter-clockwise vertices (k x 2, m) of a box or polygon obstacle; None for a circle."""
    if obs.kind == "circle":
        return None
    if obs.kind == "box":
        c = np.asarray(obs.c, float).reshape(2)
        h = np.abs(np.asarray(obs.half, float).reshape(2))
        yaw = float(obs.yaw or 0.0)
        rot = np.array([[math.cos(yaw), -math.sin(yaw)], [math.sin(yaw), math.cos(yaw)]])
        corners = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float) * h
        return corners @ rot.T + c
    if obs.kind == "polygon":
        v = np.asarray(obs.pts, float).reshape(-1, 2)
        x, y = v[:, 0], v[:, 1]
        area2 = float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
        return v if area2 > 0 else v[::-1].copy()
    raise PhysicsError(f"obstacle kind: expected circle, box or polygon, got {obs.kind!r}")


def obstacle_shape(body: pymunk.Body, obs: Obstacle) -> pymunk.Shape:
    """A pymunk shape for one obstacle, attached to ``body`` (normally the static body)."""
    if obs.kind == "circle":
        c = np.asarray(obs.c, float).reshape(2)
        shape: pymunk.Shape = pymunk.Circle(body, float(obs.r), (float(c[0]), float(c[1])))
    else:
        verts = obstacle_vertices(obs)
        # radius 0: the shape is exactly the polygon (pymunk would round its corners otherwise).
        shape = pymunk.Poly(body, [tuple(p) for p in verts.tolist()], None, 0.0)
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


def add_robot(space: pymunk.Space, name: str, radius_m: float, mass_kg: float,
              xy: Sequence[float], yaw_rad: float, group: int) -> RobotBody:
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
    body = rb.body
    vx, vy = body.velocity
    m = body.mass
    body.force = (m * (float(v_xy[0]) - vx) / dt_s, m * (float(v_xy[1]) - vy) / dt_s)
    body.angular_velocity = float(yaw_rate_rps)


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
        for other in (ROBOT_TYPE, OBSTACLE_TYPE):
            space.on_collision(ROBOT_TYPE, other, begin=self._begin,
                               pre_solve=self._pre_solve, separate=self._separate)

    @staticmethod
    def _parties(arbiter: pymunk.Arbiter) -> tuple[str, str, tuple[int, int]]:
        s1, s2 = arbiter.shapes
        key = (id(s1), id(s2)) if id(s1) < id(s2) else (id(s2), id(s1))
        n1 = getattr(s1, "robot_name", None)
        n2 = getattr(s2, "robot_name", None)
        if n1 is not None and n2 is not None:
            a, b = sorted((n1, n2))
        elif n1 is not None:
            a, b = n1, f"obstacle:{s2.obstacle_index}"
        else:
            a, b = n2, f"obstacle:{s1.obstacle_index}"
        return a, b, key

    @staticmethod
    def _depth(arbiter: pymunk.Arbiter) -> float:
        pts = arbiter.contact_point_set.points
        return max([0.0] + [-p.distance for p in pts])

    def _begin(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        a, b, key = self._parties(arbiter)
        ep = Episode(a, b, self.now_s, self._depth(arbiter))
        self.active[key] = ep
        self.began.append(ep)

    def _pre_solve(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        ep = self.active.get(self._parties(arbiter)[2])
        if ep is not None:
            ep.depth_m = max(ep.depth_m, self._depth(arbiter))

    def _separate(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        ep = self.active.pop(self._parties(arbiter)[2], None)
        if ep is not None:
            self.ended.append(ep)

    def drain(self) -> tuple[list[Episode], list[Episode]]:
        began, ended = self.began, self.ended
        self.began, self.ended = [], []
        return began, ended
