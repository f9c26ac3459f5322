"""Shape detection on synthetic scans: every shape must cover the true obstacle."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drho_agent.perception.pose_history import PoseHistory
from drho_agent.perception.scan import PerceptionParams, extract_clusters
from drho_agent.perception.shapes import (
    DEFAULT_METHOD,
    DEFAULT_PARAMS,
    METHODS,
    ShapeError,
    circle_through,
    detect_shape,
    detect_shapes,
)
from drho_world.sim.lidar import cast_rays
from drho_world.sim.physics import static_space
from protocol import Obstacle, Scan
from protocol.geometry import Box, Circle, ConvexPolygon, signed_distance_many

N_RAYS = 360
RANGE_M = 5.0


def scan_from(obstacles, xy=(0.0, 0.0), yaw=0.0, sigma=0.0, seed=0) -> Scan:
    """A 360-ray scan from a robot standing still at ``xy``."""
    space = static_space(obstacles)
    inc = 2 * math.pi / N_RAYS
    ang = yaw - math.pi + inc * np.arange(N_RAYS)
    r = cast_rays(space, np.asarray(xy, float), ang, RANGE_M, 0.05)
    if sigma > 0:
        hit = np.isfinite(r)
        r[hit] += np.random.default_rng(seed).normal(0.0, sigma, hit.sum())
        r[r >= RANGE_M] = np.inf
    return Scan(
        stamp=1.0,
        dt=0.1 / N_RAYS,
        angle_min=-math.pi,
        angle_inc=inc,
        range_min=0.05,
        range_max=RANGE_M,
        ranges=r.astype(np.float32),
    )


def still(xy=(0.0, 0.0), yaw=0.0) -> PoseHistory:
    h = PoseHistory()
    h.add(0.0, xy, yaw)
    h.add(2.0, xy, yaw)
    return h


def shapes_of(obstacles, method, xy=(0.0, 0.0), sigma=0.0, seed=0):
    scan = scan_from(obstacles, xy, sigma=sigma, seed=seed)
    prm = PerceptionParams()
    out = []
    for c in extract_clusters(scan, still(xy), (), prm):
        out += [
            s
            for s, _ in detect_shapes(
                c.points, c.viewpoint, method, prm.shape, scan.angle_inc, c.ends
            )
        ]
    return out


def truth(o: Obstacle):
    if o.kind == "circle":
        return Circle(o.c, o.r)
    if o.kind == "box":
        return Box(o.c, o.half, o.yaw)
    return ConvexPolygon(o.pts)


def boundary(shape, n=400) -> np.ndarray:
    v = shape.polygon(n) if isinstance(shape, Circle) else shape.vertices
    if isinstance(shape, Circle):
        return v
    w = np.roll(v, -1, axis=0)
    s = np.linspace(0, 1, n // len(v), endpoint=False)[:, None]
    return np.vstack([a + (b - a) * s for a, b in zip(v, w, strict=True)])


def uncovered(shapes, truth_shape, mask=None) -> float:
    """Largest distance (m) by which a true boundary point lies outside every shape."""
    pts = boundary(truth_shape)
    if mask is not None:
        pts = pts[mask(pts)]
    sd = np.min([signed_distance_many(s, pts) for s in shapes], axis=0)
    return float(sd.max())


CIRCLE = Obstacle("circle", c=np.array([2.0, 0.5]), r=0.3)
BOX_FACE = Obstacle("box", c=np.array([2.5, 0.0]), half=np.array([0.15, 0.4]), yaw=0.0)
BOX_ANGLE = Obstacle("box", c=np.array([2.5, 0.2]), half=np.array([0.3, 0.45]), yaw=0.6)
TRIANGLE = Obstacle("polygon", pts=np.array([[2.0, 0.0], [2.9, -0.4], [2.7, 0.7]]))


@pytest.mark.parametrize("method", METHODS)
def test_circle_is_a_covering_circle(method):
    shapes = shapes_of([CIRCLE], method)
    assert [s.kind for s in shapes] == ["circle"]
    c = shapes[0]
    assert uncovered(shapes, truth(CIRCLE)) <= 0.0
    assert np.hypot(*(c.centre - CIRCLE.c)) < 0.03
    assert CIRCLE.r <= c.radius < CIRCLE.r + 0.05


@pytest.mark.parametrize("method", METHODS)
def test_box_face_on_is_extruded_away_from_the_robot(method):
    shapes = shapes_of([BOX_FACE], method)
    assert [s.kind for s in shapes] == ["box"]
    b = shapes[0]
    assert uncovered(shapes, truth(BOX_FACE)) <= 0.0
    # Extruded behind the face (x > 2.35), not towards the robot.
    assert b.vertices[:, 0].min() > 2.3
    assert b.signed_distance(np.zeros(2)) > 2.0


@pytest.mark.parametrize("method", METHODS)
def test_box_at_an_angle_is_the_rectangle_of_its_l_shape(method):
    shapes = shapes_of([BOX_ANGLE], method)
    assert [s.kind for s in shapes] == ["box"]
    t = truth(BOX_ANGLE)
    assert uncovered(shapes, t) <= 0.0
    assert shapes[0].area < 1.6 * t.area
    dyaw = (shapes[0].yaw - BOX_ANGLE.yaw + math.pi / 4) % (math.pi / 2) - math.pi / 4
    assert abs(dyaw) < math.radians(3)


@pytest.mark.parametrize("method", METHODS)
def test_triangle_seen_at_a_corner_is_a_covering_triangle(method):
    shapes = shapes_of([TRIANGLE], method)
    assert [s.kind for s in shapes] == ["triangle"]
    t = truth(TRIANGLE)
    assert uncovered(shapes, t) <= 0.0
    assert shapes[0].area < 1.5 * t.area


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("obstacle", [CIRCLE, BOX_ANGLE, TRIANGLE], ids=["circle", "box", "tri"])
def test_noisy_points_still_covered(obstacle, seed):
    shapes = shapes_of([obstacle], DEFAULT_METHOD, sigma=0.01, seed=seed)
    t = truth(obstacle)
    assert uncovered(shapes, t) <= 0.0
    assert sum(s.area for s in shapes) < 2.5 * t.area


def test_two_objects_overlapping_in_angle_stay_apart():
    pole = Obstacle("circle", c=np.array([1.5, 0.0]), r=0.15)
    wall = Obstacle("box", c=np.array([3.5, 0.0]), half=np.array([0.15, 2.0]), yaw=0.0)
    shapes = shapes_of([pole, wall], DEFAULT_METHOD)
    assert len(shapes) >= 3  # the pole, and the wall on either side of its shadow
    assert uncovered(shapes, truth(pole)) <= 0.0
    gap = np.array([[2.5, 0.0], [2.2, 0.3], [2.8, -0.2]])  # free space between them
    assert all(np.all(signed_distance_many(s, gap) > 0) for s in shapes)
    assert any(s.kind == "circle" for s in shapes)


def test_wall_longer_than_the_range_covers_what_is_in_range_only():
    wall = Obstacle("box", c=np.array([0.0, 2.0]), half=np.array([20.0, 0.15]), yaw=0.0)
    shapes = shapes_of([wall], DEFAULT_METHOD)
    t = truth(wall)
    in_view = lambda p: np.hypot(p[:, 0], p[:, 1]) < RANGE_M - 0.2  # noqa: E731
    assert uncovered(shapes, t, in_view) <= 0.0
    corridor = np.array([[x, 1.8] for x in np.linspace(-4, 4, 17)])  # robot side of the face
    assert all(np.all(signed_distance_many(s, corridor) > 0) for s in shapes)
    assert max(s.vertices[:, 1].max() for s in shapes) < 2.0 + 0.15 + 0.5


def test_concave_corner_does_not_cover_the_robot():
    # The robot inside a room corner: two walls meeting beside it, seen from inside.
    walls = [
        Obstacle("box", c=np.array([1.0, 2.0]), half=np.array([2.0, 0.1]), yaw=0.0),
        Obstacle("box", c=np.array([2.0, 0.5]), half=np.array([0.1, 1.6]), yaw=0.0),
    ]
    shapes = shapes_of(walls, DEFAULT_METHOD, xy=(0.8, 0.8))
    free = np.array([[0.8, 0.8], [1.5, 1.5], [1.2, 1.0], [1.8, 1.8]])
    assert all(np.all(signed_distance_many(s, free) > 0) for s in shapes)
    faces = np.vstack(
        [
            np.column_stack((np.linspace(-0.9, 1.85, 40), np.full(40, 1.9))),
            np.column_stack((np.full(40, 1.9), np.linspace(-1.0, 1.85, 40))),
        ]
    )
    sd = np.min([signed_distance_many(s, faces) for s in shapes], axis=0)
    assert sd.max() <= 0.0  # both inner faces covered


def test_single_return_is_a_small_disc_behind_the_hit():
    s = detect_shape(np.array([[2.0, 0.0]]), np.zeros(2), ray_step_rad=math.radians(1))
    assert s.kind == "circle"
    assert s.signed_distance(np.array([2.0, 0.0])) < 0
    assert s.centre[0] > 2.0 and s.radius < 0.1


def test_three_point_circle_and_degenerate_b():
    c, r, b = circle_through((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0))
    np.testing.assert_allclose(c, [0.0, 0.0], atol=1e-12)
    assert r == pytest.approx(1.0) and b != 0
    c, r, b = circle_through((3.0, 1.0), (2.0, 2.0), (1.0, 1.0))
    np.testing.assert_allclose(c, [2.0, 1.0], atol=1e-12)
    _, r, b = circle_through((0.0, 0.0), (1.0, 1.0), (2.0, 2.0))
    assert b == 0.0 and r == math.inf


def test_paper_method_treats_a_straight_face_as_a_square():
    pts = np.column_stack((np.full(9, 2.0), np.linspace(-0.2, 0.2, 9)))
    s = detect_shape(pts, np.zeros(2), "paper")
    assert s.kind == "box"
    v = s.vertices
    p = DEFAULT_PARAMS
    assert v[:, 0].min() == pytest.approx(2.0 - p.inflate_m, abs=0.002)  # face, towards robot
    # The paper's square: depth = face length (0.4 m), within the configured cap.
    depth = min(max(0.4, p.depth_min_m), p.depth_max_m)
    assert v[:, 0].max() == pytest.approx(2.0 + depth + p.inflate_min_m, abs=0.002)
    assert v[:, 1].min() < -0.2 and v[:, 1].max() > 0.2
    wide = detect_shape(pts, np.zeros(2), "paper", replace(p, depth_max_m=1.0))
    assert wide.vertices[:, 0].max() == pytest.approx(2.4 + p.inflate_min_m, abs=0.002)


def test_bad_input_raises():
    with pytest.raises(ShapeError):
        detect_shape(np.zeros((3, 2)), np.zeros(2), "magic")
    with pytest.raises(ShapeError):
        detect_shape(np.array([[0.0, np.nan]]), np.zeros(2))
    with pytest.raises(ShapeError):
        detect_shape(np.zeros((3, 3)), np.zeros(2))
    assert detect_shape(np.zeros((0, 2)), np.zeros(2)) is None
