"""The one obstacle geometry (protocol.geometry), as the world, metrics and agent use it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_world.recording.metrics import obstacle_outline, obstacle_signed_distance
from drho_world.sim.physics import obstacle_shape, static_space
from protocol import Obstacle
from protocol.geometry import (
    Box,
    box_corners,
    from_message,
    obstacle_distance,
    obstacle_distances,
    obstacle_vertices,
    signed_distance,
    signed_distance_many,
)


def test_box_corners_are_counter_clockwise_and_turned():
    v = box_corners([1.0, 2.0], [0.5, 0.25], math.pi / 2)
    x, y = v[:, 0], v[:, 1]
    assert 0.5 * (np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) == pytest.approx(0.5)
    # Turned a quarter: the long side now runs along y.
    assert np.ptp(x) == pytest.approx(0.5) and np.ptp(y) == pytest.approx(1.0)
    np.testing.assert_allclose(v.mean(axis=0), [1.0, 2.0])


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0])
def test_fast_box_distance_matches_the_polygon_path(yaw):
    rng = np.random.default_rng(1)
    box = Box([0.3, -0.2], [0.8, 0.3], yaw)
    pts = rng.uniform(-2, 2, (200, 2))
    np.testing.assert_allclose(
        signed_distance_many(box, pts), box.signed_distance_many(pts), atol=1e-12
    )
    assert signed_distance(box, pts[0]) == pytest.approx(box.signed_distance(pts[0]))


def test_message_helpers_agree_with_the_shapes():
    box = Obstacle("box", c=np.array([0.0, 0.0]), half=np.array([1.0, 0.5]), yaw=0.0)
    tri = Obstacle("polygon", pts=np.array([[0.0, 0.0], [0.0, 2.0], [2.0, 0.0]]))  # clockwise
    circ = Obstacle("circle", c=np.array([3.0, 0.0]), r=0.5)
    assert obstacle_distance(box, np.array([0.0, 2.0])) == pytest.approx(1.5)
    assert obstacle_distance(box, np.array([0.0, 0.0])) == pytest.approx(-0.5)
    assert obstacle_distance(circ, np.array([3.0, 2.0])) == pytest.approx(1.5)
    v = obstacle_vertices(tri)
    x, y = v[:, 0], v[:, 1]
    assert np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0  # re-wound CCW
    assert obstacle_vertices(circ) is None
    pts = np.array([[0.5, 0.5], [3.0, 3.0]])
    np.testing.assert_allclose(
        obstacle_distances(tri, pts), from_message(tri).signed_distance_many(pts)
    )


def test_world_and_metrics_use_the_same_outline():
    box = Obstacle("box", c=np.array([1.0, 1.0]), half=np.array([0.4, 0.2]), yaw=0.7)
    kind, verts, _ = obstacle_outline(box)
    assert kind == "polygon"
    np.testing.assert_allclose(verts, box_corners([1.0, 1.0], [0.4, 0.2], 0.7))
    space = static_space([box])
    shape = obstacle_shape(space.static_body, box)
    got = np.array([tuple(p) for p in shape.get_vertices()])
    assert {tuple(np.round(p, 9)) for p in got} == {tuple(np.round(p, 9)) for p in verts}
    np.testing.assert_allclose(obstacle_signed_distance(box, verts), 0.0, atol=1e-12)


def test_incomplete_records_are_refused_not_crashed_on():
    assert (
        obstacle_signed_distance(Obstacle("box", c=np.array([0.0, 0.0])), np.zeros((1, 2))) is None
    )
    assert obstacle_outline(Obstacle("circle", c=np.array([0.0, 0.0]))) is None
    with pytest.raises(ValueError, match="obstacle kind"):
        from_message(Obstacle("blob"))
