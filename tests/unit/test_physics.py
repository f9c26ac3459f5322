"""pymunk geometry: obstacle shapes, velocity drive with contacts, contact episodes and depth."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest

from drho_world.sim.physics import (
    OBSTACLE_TYPE,
    ContactTracker,
    add_robot,
    drive,
    static_space,
)
from protocol import Obstacle
from protocol.geometry import obstacle_vertices

DT = 0.005


def test_static_space_holds_each_obstacle_as_its_shape():
    obstacles = [
        Obstacle("circle", c=np.array([1.0, 2.0]), r=0.5),
        Obstacle("box", c=np.array([-1.0, 0.0]), half=np.array([0.5, 0.2]), yaw=0.3),
        Obstacle("polygon", pts=np.array([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])),  # clockwise
    ]
    space = static_space(obstacles)
    shapes = sorted(space.shapes, key=lambda s: s.obstacle_index)
    assert [s.obstacle_index for s in shapes] == [0, 1, 2]
    assert all(s.collision_type == OBSTACLE_TYPE for s in shapes)
    assert isinstance(shapes[0], pymunk.Circle) and shapes[0].radius == 0.5
    # Point queries agree with the geometry: inside, and just outside a face.
    assert space.point_query_nearest((1.0, 2.4), 0, pymunk.ShapeFilter()).distance < 0
    assert space.point_query_nearest((-1.0, 0.0), 0, pymunk.ShapeFilter()).distance < 0
    assert space.point_query_nearest((0.2, 0.2), 0, pymunk.ShapeFilter()).distance < 0
    box = obstacle_vertices(obstacles[1])
    x, y = box[:, 0], box[:, 1]
    assert 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) == pytest.approx(0.4)
    tri = obstacle_vertices(obstacles[2])
    x, y = tri[:, 0], tri[:, 1]
    assert np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0  # re-ordered CCW


def test_drive_reaches_the_commanded_velocity_in_free_space():
    space = static_space([])
    rb = add_robot(space, "a", 0.2, 2.0, (0.0, 0.0), 0.0, group=1)
    drive(rb, (0.5, -0.25), 1.0, DT)
    space.step(DT)
    assert tuple(rb.body.velocity) == pytest.approx((0.5, -0.25))
    drive(rb, (0.5, -0.25), 1.0, DT)
    space.step(DT)
    # The position integrates the velocity the previous step left (pymunk's order).
    assert tuple(rb.body.position) == pytest.approx((0.5 * DT, -0.25 * DT))
    assert rb.body.angle == pytest.approx(2 * DT)


def _run_into(space, rb, v_xy, steps, tracker, t0=0.0):
    for k in range(steps):
        tracker.now_s = t0 + (k + 1) * DT
        drive(rb, v_xy, 0.0, DT)
        space.step(DT)


def test_robot_driven_into_a_wall_is_stopped_and_one_episode_has_depth():
    space = static_space(
        [Obstacle("box", c=np.array([1.0, 0.0]), half=np.array([0.1, 2.0]), yaw=0.0)]
    )
    tracker = ContactTracker()
    tracker.install(space)
    # 2 s at 1 m/s toward a face 0.9 m away; the start is off the 5 mm step grid so the step that
    # first touches overlaps by 2.3 mm.
    rb = add_robot(space, "a", 0.2, 1.0, (0.0023, 0.0), 0.0, group=1)
    _run_into(space, rb, (1.0, 0.0), 400, tracker)
    x = rb.body.position.x
    assert 0.69 < x < 0.71  # held at the face (0.9 - 0.2) within a couple of cm, not through
    began, ended = tracker.drain()
    assert len(began) == 1 and not ended
    assert (began[0].a, began[0].b) == ("a", "obstacle:0")
    assert began[0].t_begin_s == pytest.approx(0.7 / 1.0, abs=0.02)
    # Back off: the episode ends with the largest penetration it saw.
    _run_into(space, rb, (-1.0, 0.0), 100, tracker, t0=2.0)
    began, ended = tracker.drain()
    assert not began and len(ended) == 1
    # Hard contact: the deepest overlap is the first step's (the solver stops the approach).
    assert ended[0].depth_m == pytest.approx(0.0023, abs=2e-4)


def test_two_robots_collide_and_push_apart():
    space = static_space([])
    tracker = ContactTracker()
    tracker.install(space)
    a = add_robot(space, "b_robot", 0.2, 1.0, (-1.0037, 0.0), 0.0, group=1)
    b = add_robot(space, "a_robot", 0.2, 1.0, (1.0, 0.0), math.pi, group=2)
    for k in range(300):
        tracker.now_s = (k + 1) * DT
        drive(a, (1.0, 0.0), 0.0, DT)
        drive(b, (-1.0, 0.0), 0.0, DT)
        space.step(DT)
    gap = b.body.position.x - a.body.position.x - 0.4
    assert -0.02 < gap < 0.005  # they meet and do not pass through each other
    for _ in range(50):
        drive(a, (-1.0, 0.0), 0.0, DT)
        drive(b, (1.0, 0.0), 0.0, DT)
        space.step(DT)
    began, ended = tracker.drain()
    assert len(began) == 1 and len(ended) == 1
    assert (ended[0].a, ended[0].b) == ("a_robot", "b_robot")  # sorted names
    # Closing at 2 m/s = 10 mm per step from a gap 3.7 mm past the step grid: 6.3 mm overlap.
    assert ended[0].depth_m == pytest.approx(0.0063, abs=5e-4)
