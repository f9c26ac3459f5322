"""LiDAR casts against analytic ray-circle / ray-box / ray-polygon intersections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_world.sim.lidar import cast_rays, ray_dt_s, sensor_angles
from drho_world.sim.physics import static_space
from protocol import Obstacle

TOL_M = 1e-6


def ray_circle(o, d, c, r):
    """Nearest t >= 0 with |o + t d - c| = r (d unit), origin outside; inf if none."""
    oc = o - c
    b = float(oc @ d)
    disc = b * b - (float(oc @ oc) - r * r)
    if disc < 0:
        return math.inf
    t = -b - math.sqrt(disc)
    return t if t >= 0 else math.inf


def ray_convex(o, d, verts):
    """Nearest entry of the ray into a CCW convex polygon (Cyrus-Beck); inf if it misses."""
    t_in, t_out = 0.0, math.inf
    for k in range(len(verts)):
        a, b = verts[k], verts[(k + 1) % len(verts)]
        e = b - a
        n = np.array([e[1], -e[0]])  # outward for CCW
        denom = float(n @ d)
        num = float(n @ (a - o))
        if abs(denom) < 1e-15:
            if num < 0:
                return math.inf
            continue
        t = num / denom
        if denom < 0:
            t_in = max(t_in, t)
        else:
            t_out = min(t_out, t)
    return t_in if t_in <= t_out else math.inf


def box_vertices(c, half, yaw):
    cs, sn = math.cos(yaw), math.sin(yaw)
    rot = np.array([[cs, -sn], [sn, cs]])
    return np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float) * half @ rot.T + c


def rays_toward(rng, target, n, spread_m):
    """Random origins around the scene and angles aimed near ``target`` (so most rays hit)."""
    origins = rng.uniform(-6, 6, (n, 2))
    aim = target + rng.uniform(-spread_m, spread_m, (n, 2))
    angles = np.arctan2(aim[:, 1] - origins[:, 1], aim[:, 0] - origins[:, 0])
    return origins, angles


def test_ray_circle_matches_analytic():
    rng = np.random.default_rng(1)
    c, r = np.array([1.0, -0.5]), 1.3
    space = static_space([Obstacle("circle", c=c, r=r)])
    origins, angles = rays_toward(rng, c, 400, 2.0)
    keep = np.hypot(*(origins - c).T) > r + 1e-3
    origins, angles = origins[keep], angles[keep]
    got = cast_rays(space, origins, angles, 20.0)
    want = np.array(
        [
            ray_circle(o, np.array([math.cos(a), math.sin(a)]), c, r)
            for o, a in zip(origins, angles, strict=True)
        ]
    )
    assert np.isfinite(want).sum() > 100 and np.isinf(want).sum() > 10
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    hit = np.isfinite(want)
    assert np.max(np.abs(got[hit] - want[hit])) < TOL_M


@pytest.mark.parametrize("yaw", [0.0, 0.4, -1.1])
def test_ray_box_matches_analytic(yaw):
    rng = np.random.default_rng(2)
    c, half = np.array([-0.7, 0.9]), np.array([1.2, 0.4])
    space = static_space([Obstacle("box", c=c, half=half, yaw=yaw)])
    verts = box_vertices(c, half, yaw)
    origins, angles = rays_toward(rng, c, 400, 1.6)
    inside = np.array([ray_convex(o, np.array([1.0, 0.0]), verts) == 0.0 for o in origins])
    origins, angles = origins[~inside], angles[~inside]
    got = cast_rays(space, origins, angles, 20.0)
    want = np.array(
        [
            ray_convex(o, np.array([math.cos(a), math.sin(a)]), verts)
            for o, a in zip(origins, angles, strict=True)
        ]
    )
    assert np.isfinite(want).sum() > 100 and np.isinf(want).sum() > 10
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    hit = np.isfinite(want)
    assert np.max(np.abs(got[hit] - want[hit])) < TOL_M


def test_ray_polygon_clockwise_input_matches_analytic():
    rng = np.random.default_rng(3)
    tri_ccw = np.array([[0.0, 0.0], [2.0, 0.5], [0.5, 1.8]])
    space = static_space([Obstacle("polygon", pts=tri_ccw[::-1].copy())])  # given clockwise
    origins, angles = rays_toward(rng, tri_ccw.mean(0), 300, 1.2)
    inside = np.array([ray_convex(o, np.array([1.0, 0.0]), tri_ccw) == 0.0 for o in origins])
    origins, angles = origins[~inside], angles[~inside]
    got = cast_rays(space, origins, angles, 20.0)
    want = np.array(
        [
            ray_convex(o, np.array([math.cos(a), math.sin(a)]), tri_ccw)
            for o, a in zip(origins, angles, strict=True)
        ]
    )
    hit = np.isfinite(want)
    assert hit.sum() > 80
    np.testing.assert_array_equal(np.isinf(got), ~hit)
    assert np.max(np.abs(got[hit] - want[hit])) < TOL_M


def test_nearest_of_several_obstacles_and_range_limits():
    space = static_space(
        [
            Obstacle("circle", c=np.array([3.0, 0.0]), r=0.5),
            Obstacle("circle", c=np.array([6.0, 0.0]), r=0.5),  # hidden behind the first
            Obstacle("box", c=np.array([0.0, 1.0]), half=np.array([0.5, 0.05]), yaw=0.0),
        ]
    )
    got = cast_rays(space, np.zeros(2), np.array([0.0, math.pi / 2, math.pi]), 5.0)
    assert got[0] == pytest.approx(2.5, abs=TOL_M)
    assert got[1] == pytest.approx(0.95, abs=TOL_M)
    assert got[2] == math.inf  # nothing that way
    # Beyond range_max: no return; closer than range_min: no return either.
    assert cast_rays(space, np.zeros(2), np.array([0.0]), 2.0)[0] == math.inf
    assert cast_rays(space, np.zeros(2), np.array([math.pi / 2]), 5.0, 1.0)[0] == math.inf
    # One origin per ray also works, and the shapes must match.
    o = np.array([[0.0, 0.0], [1.0, 0.0]])
    np.testing.assert_allclose(cast_rays(space, o, np.zeros(2), 5.0), [2.5, 1.5], atol=TOL_M)
    with pytest.raises(ValueError):
        cast_rays(space, np.zeros((3, 2)), np.zeros(2), 5.0)


def test_sensor_angles_and_timing():
    amin, ainc = sensor_angles(360)
    assert amin == pytest.approx(-math.pi) and ainc == pytest.approx(2 * math.pi / 360)
    amin, ainc = sensor_angles(181, math.pi)
    assert amin == pytest.approx(-math.pi / 2)
    assert amin + 180 * ainc == pytest.approx(math.pi / 2)
    assert ray_dt_s(360, 5.0) == pytest.approx(1 / 1800)


def test_own_shape_excluded_other_robots_visible():
    from drho_world.sim.physics import add_robot

    space = static_space([Obstacle("circle", c=np.array([-3.0, 0.0]), r=0.5)])
    me = add_robot(space, "me", 0.3, 1.0, (0.0, 0.0), 0.0, group=1)
    add_robot(space, "other", 0.2, 1.0, (2.0, 0.0), 0.0, group=2)
    angles = np.array([0.0, math.pi, math.pi / 2])
    got = cast_rays(space, np.zeros(2), angles, 5.0, shape_filter=me.lidar_filter)
    np.testing.assert_allclose(got[:2], [1.8, 2.5], atol=TOL_M)  # the other robot, the obstacle
    assert got[2] == math.inf
    # Without the filter every ray starts inside its own disc and returns at once.
    blind = cast_rays(space, np.zeros(2), angles, 5.0)
    assert np.all(blind < 1e-9)
