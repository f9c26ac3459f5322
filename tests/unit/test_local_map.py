"""LocalMap: merge and replace rules, eviction, free-space clearing (ray chords through shapes),
and queries equal to a brute-force search."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drho_agent.perception.local_map import (
    LocalMap,
    LocalMapError,
    convex_hull,
    crossing_counts,
    ray_crossings,
    refit_box,
)
from protocol.geometry import (
    Box,
    Circle,
    ConvexPolygon,
    Triangle,
    signed_distance,
    signed_distance_many,
)


def face_points(x0, x1, y, n=30, noise=0.0, seed=0):
    """Points along a horizontal face y = const, x0..x1."""
    rng = np.random.default_rng(seed)
    x = np.linspace(x0, x1, n)
    return np.column_stack((x, y + noise * rng.standard_normal(n)))


def wall_piece(x0, x1, face_y=1.5, depth=0.3):
    """The box a face seen from below (robot at y < face_y) becomes: extruded upwards."""
    return Box(
        ((x0 + x1) / 2, face_y + depth / 2 - 0.0125), ((x1 - x0) / 2, depth / 2 + 0.0125), 0.0
    )


def covered(lm: LocalMap, pts: np.ndarray, tol: float = 1e-9) -> bool:
    sd = np.min([signed_distance_many(o, pts) for o in lm.obstacles()], axis=0)
    return bool(np.all(sd <= tol))


def test_the_same_box_seen_twice_is_one_entry():
    lm = LocalMap()
    a = Box((2.0, 0.0), (0.3, 0.2), 0.1)
    b = Box((2.01, -0.005), (0.3, 0.2), 0.1 + math.radians(0.5))
    pts = a.vertices
    lm.insert(a, pts, (0.0, 0.0))
    lm.insert(b, b.vertices, (0.0, 0.0))
    assert len(lm) == 1
    assert lm.obstacles()[0].area < 1.3 * a.area


def test_collinear_wall_pieces_merge_along_the_wall():
    lm = LocalMap()
    for k, (x0, x1) in enumerate([(-3.0, -1.0), (-1.2, 1.0), (0.8, 3.0)]):
        lm.insert(wall_piece(x0, x1), face_points(x0, x1, 1.5, seed=k), (x0, 0.0))
    assert len(lm) == 1
    wall = lm.obstacles()[0]
    assert covered(lm, face_points(-3.0, 3.0, 1.5 + 1e-3))
    assert wall.area < 1.3 * 6.0 * 0.3
    assert wall.signed_distance(np.array([0.0, 1.2])) > 0.2  # the corridor stays free


def test_walls_across_a_corridor_stay_apart():
    lm = LocalMap()
    lm.insert(wall_piece(-3, 3, 1.5), face_points(-3, 3, 1.5), (0.0, 0.0))
    lower = Box((0.0, -1.5 - 0.1625), (3.0, 0.1625), 0.0)
    lm.insert(lower, face_points(-3, 3, -1.5), (0.0, 0.0))
    assert len(lm) == 2
    for y in (-1.0, 0.0, 1.0):
        assert all(o.signed_distance(np.array([0.0, y])) > 0.3 for o in lm.obstacles())


def test_the_two_walls_of_a_corner_stay_two():
    lm = LocalMap()
    horizontal = Box((3.5, 1.65), (2.0, 0.15), 0.0)
    vertical = Box((1.65, 3.5), (0.15, 2.0), 0.0)
    lm.insert(horizontal, face_points(1.5, 5.5, 1.5), (0.0, 0.0))
    lm.insert(vertical, np.column_stack((np.full(30, 1.5), np.linspace(1.5, 5.5, 30))), (0.0, 0.0))
    assert len(lm) == 2
    free = np.array([4.0, 4.0])  # the inside of the L, behind both walls
    assert all(o.signed_distance(free) > 1.0 for o in lm.obstacles())


def test_faces_of_one_block_grow_into_the_block():
    # The paper's growing cinder block: one face, then the next face round the corner.
    lm = LocalMap()
    south = Box((1.0, -0.15), (0.5, 0.15), 0.0)  # face y = -0.3 seen from below
    east = Box((1.35, 0.0), (0.15, 0.3), 0.0)  # face x = 1.5 seen from the right
    lm.insert(south, face_points(0.5, 1.5, -0.3), (1.0, -2.0))
    lm.insert(east, np.column_stack((np.full(20, 1.5), np.linspace(-0.3, 0.3, 20))), (3.0, 0.0))
    assert len(lm) == 1
    block = lm.obstacles()[0]
    corners = np.array([[0.5, -0.3], [1.5, -0.3], [1.5, 0.3]])
    assert np.all(signed_distance_many(block, corners) <= 1e-6)


def test_circles_seen_twice_merge_into_a_covering_circle():
    lm = LocalMap()
    a, b = Circle((2.0, 0.0), 0.3), Circle((2.03, 0.01), 0.31)
    lm.insert(a, a.polygon(12), (0.0, 0.0))
    lm.insert(b, b.polygon(12), (0.0, 0.0))
    assert len(lm) == 1
    c = lm.obstacles()[0]
    assert c.kind == "circle"
    # Every point either was fitted to is covered; the circles themselves to within a cm.
    assert covered(lm, np.vstack((a.polygon(12), b.polygon(12))))
    assert covered(lm, np.vstack((a.polygon(48), b.polygon(48))), tol=0.01)


def test_two_poles_side_by_side_stay_two():
    lm = LocalMap()
    a, b = Circle((2.0, 0.0), 0.1), Circle((2.0, 0.35), 0.1)
    lm.insert(a, a.polygon(8), (0.0, 0.0))
    lm.insert(b, b.polygon(8), (0.0, 0.0))
    assert len(lm) == 2


def test_different_types_the_better_fit_wins():
    lm = LocalMap()
    truth = Circle((2.0, 0.0), 0.4)
    th = np.linspace(2.3, 3.9, 25)  # the arc seen from the origin
    arc = truth.centre + 0.4 * np.column_stack((np.cos(th), np.sin(th)))
    box = Box((2.15, 0.0), (0.35, 0.35), 0.0)  # a poor box guess from a far, noisy view
    lm.insert(box, arc[::6], (0.0, 0.0))
    lm.insert(Circle(truth.centre, 0.41), arc, (0.0, 0.0))
    assert len(lm) == 1
    winner = lm.obstacles()[0]
    assert winner.kind == "circle"
    assert lm.counters()["replaced"] == 1
    assert np.all(signed_distance_many(winner, arc) <= 1e-9)


def test_a_shape_inside_a_stored_one_is_absorbed():
    lm = LocalMap()
    big = Box((0.0, 3.0), (2.0, 0.3), 0.0)
    lm.insert(big, face_points(-2, 2, 2.7), (0.0, 0.0))
    lm.insert(Circle((0.5, 3.0), 0.1), np.array([[0.5, 2.9]]), (0.0, 0.0))
    assert len(lm) == 1 and lm.obstacles()[0] is big
    assert lm.counters()["contained"] == 1


def test_small_shapes_whose_points_a_new_wall_holds_fold_into_it():
    lm = LocalMap()
    for x in (-1.0, 0.0, 1.0):  # lone returns along a wall seen at a grazing angle
        lm.insert(Circle((x, 1.6), 0.06), np.array([[x, 1.5]]), (0.0, 0.0))
    lm.insert(wall_piece(-2, 2), face_points(-2, 2, 1.5), (0.0, 0.0))
    assert len(lm) == 1 and lm.obstacles()[0].kind == "box"


def test_refit_box_ignores_an_early_tilt():
    tilted = Box((0.0, 1.65), (2.0, 0.15), math.radians(3))
    aligned = Box((1.0, 1.65), (2.0, 0.15), 0.0)
    pts = face_points(-2.0, 3.0, 1.5, n=60, noise=0.005)
    out = refit_box(tilted, aligned, pts, np.array([[0.0, 0.0]]), 0.005)
    assert abs(out.yaw % math.pi) < math.radians(0.5) or abs(out.yaw % math.pi - math.pi) < 0.01
    assert 2 * min(out.half) < 0.45  # not thickened by the tilted box's corners


def test_eviction_removes_only_far_obstacles():
    lm = LocalMap(evict_radius_m=5.0)
    near, far = Circle((2.0, 0.0), 0.2), Circle((9.0, 0.0), 0.2)
    lm.insert(near, near.polygon(8))
    lm.insert(far, far.polygon(8))
    assert lm.evict((0.0, 0.0)) == 1
    assert lm.obstacles() == [near]
    assert lm.last_evicted == [far]
    assert lm.evict((0.0, 0.0)) == 0 and lm.last_evicted == []
    # A long wall is kept while any part of it is near.
    lm.insert(Box((8.0, 2.0), (6.0, 0.1), 0.0))
    assert lm.evict((0.0, 0.0)) == 0


def test_explains():
    lm = LocalMap()
    lm.insert(Box((0.0, 1.65), (2.0, 0.15), 0.0), face_points(-2, 2, 1.5))
    assert lm.explains(face_points(-1, 1, 1.51))
    assert not lm.explains(face_points(-1, 3, 1.51))  # partly beyond the known wall
    assert lm.explained([face_points(-1, 1, 1.51), face_points(-1, 3, 1.51)]) == [True, False]
    assert not lm.explains(face_points(-1, 1, 1.7), band_m=0.05)  # deep inside: no fit


def test_bad_construction():
    try:
        LocalMap(cell_m=0.0)
    except LocalMapError:
        pass
    else:
        raise AssertionError("expected LocalMapError")


# -- free-space clearing -------------------------------------------------------------------

MARGIN, CHORD = 0.1, 0.02  # the perception defaults


def crossings(shape, origin, direction, free_m, depth_m=0.0, chord_m=CHORD) -> int:
    """ray_crossings of one ray (unit ``direction``) free for ``free_m``."""
    d = np.asarray(direction, float)
    return ray_crossings(
        shape,
        np.array([origin], float),
        np.array([d / np.hypot(*d)]),
        np.array([free_m]),
        MARGIN,
        chord_m,
        depth_m,
    )


def test_ray_crossings_box():
    box = Box((3.0, 0.0), (0.5, 0.5), 0.0)  # x 2.5..3.5, y -0.5..0.5
    east = (1.0, 0.0)
    assert crossings(box, (0.0, 0.0), east, 6.0) == 1  # through the middle, back wall behind
    assert crossings(box, (0.0, 0.0), east, 3.0) == 0  # stops inside it
    assert crossings(box, (0.0, 0.0), east, 3.55) == 0  # ends on its far side (within margin)
    assert crossings(box, (0.0, 0.0), east, 3.65) == 1  # ... and just past the margin
    assert crossings(box, (0.0, 0.8), east, 6.0) == 0  # passes beside it
    assert crossings(box, (0.0, 0.6), east, 6.0) == 0  # parallel to a face, just outside
    assert crossings(box, (6.0, 0.0), (-1.0, 0.0), 6.0) == 1  # from the other side
    assert crossings(box, (4.0, 0.0), east, 6.0) == 0  # behind the ray's origin
    # Across the corner (2.5, 0.5) on y = x - 2.01: in at x = 2.5, out at x = 2.51 (1.4 cm).
    assert crossings(box, (2.01, 0.0), (1.0, 1.0), 5.0) == 0
    assert crossings(box, (2.01, 0.0), (1.0, 1.0), 5.0, chord_m=0.01) == 1
    # Turned 45 degrees: a diamond whose corners along x lie 0.7071 m either side of 3.
    diamond = Box((3.0, 0.0), (0.5, 0.5), math.pi / 4)
    assert crossings(diamond, (0.0, 0.0), east, 3.8) == 0  # 3.7071 is not 0.1 before 3.8
    assert crossings(diamond, (0.0, 0.0), east, 3.9) == 1


def test_ray_crossings_only_count_rays_through_the_core():
    # A ray along the box's right face, 5 cm inside it, the whole height: a long chord, but
    # only through the rim a fit guesses (here the grow margin a real wall end is fitted with).
    box = Box((3.0, 0.0), (0.5, 0.5), 0.0)
    north = (0.0, 1.0)
    assert crossings(box, (3.45, -2.0), north, 5.0) == 1
    assert crossings(box, (3.45, -2.0), north, 5.0, depth_m=0.04) == 1
    assert crossings(box, (3.45, -2.0), north, 5.0, depth_m=0.1) == 0
    assert crossings(box, (3.0, -2.0), north, 5.0, depth_m=0.1) == 1  # through the middle
    # A shape thinner than twice the depth has no core.
    assert crossings(Box((3.0, 0.0), (0.5, 0.05), 0.0), (3.0, -2.0), north, 5.0, depth_m=0.1) == 0


def test_ray_crossings_circle():
    c = Circle((3.0, 0.0), 0.5)
    east = (1.0, 0.0)
    assert crossings(c, (0.0, 0.0), east, 6.0) == 1  # in at 2.5, out at 3.5
    assert crossings(c, (0.0, 0.0), east, 3.0) == 0  # stops inside
    assert crossings(c, (0.0, 0.0), east, 3.45) == 0  # ends within the margin past it
    assert crossings(c, (0.0, 0.6), east, 6.0) == 0  # beside
    assert crossings(c, (0.0, 0.4999), east, 6.0) == 0  # a 2 cm graze (chord 0.01999)
    assert crossings(c, (0.0, 0.49), east, 6.0) == 1  # chord 0.199
    assert crossings(c, (0.0, 0.45), east, 6.0, depth_m=0.1) == 0  # misses the 0.4 m core
    assert crossings(c, (0.0, 0.35), east, 6.0, depth_m=0.1) == 1
    assert crossings(c, (3.0, 0.0), east, 6.0) == 0  # from inside it
    assert crossings(c, (3.4, 0.0), (-1.0, 0.0), 6.0) == 0  # from inside, across the centre


def test_ray_crossings_polygon():
    tri = Triangle(np.array([[2.0, -1.0], [4.0, 0.0], [2.0, 1.0]]))
    east = (1.0, 0.0)
    assert crossings(tri, (0.0, 0.0), east, 5.0) == 1  # in at x = 2, out at the apex x = 4
    assert crossings(tri, (0.0, 0.0), east, 4.05) == 0  # ends just past the apex
    assert crossings(tri, (0.0, 0.0), east, 3.0) == 0  # stops inside
    assert crossings(tri, (0.0, 0.5), east, 3.2) == 1  # out through the slanted face at x = 3
    assert crossings(tri, (0.0, 0.5), east, 3.05) == 0
    assert crossings(tri, (0.0, 1.2), east, 5.0) == 0  # above it
    assert crossings(tri, (3.0, 0.0), east, 5.0) == 0  # from inside


def test_crossing_counts_of_many_shapes_equal_one_by_one():
    # Mixed kinds and edge counts (padded together), rays from all sides including exactly
    # axis-parallel ones (whose zero components have either sign).
    rng = np.random.default_rng(3)
    shapes = [
        Circle((1.0, 1.0), 0.4),
        Box((-1.0, 0.5), (0.6, 0.2), 0.3),
        Box((0.0, -1.5), (1.0, 0.3), 0.0),
        Triangle(np.array([[1.5, -1.0], [2.5, -0.8], [2.0, 0.0]])),
        ConvexPolygon(convex_hull(rng.normal(0.0, 0.6, (12, 2)) + [-1.5, -1.0])),
    ]
    ang = rng.uniform(-math.pi, math.pi, 300)
    dirs = np.column_stack((np.cos(ang), np.sin(ang)))
    dirs[:40] = [[-1.0, -0.0], [0.0, -1.0], [1.0, 0.0], [-0.0, 1.0]] * 10
    origins = rng.uniform(-4.0, 4.0, (300, 2))
    free = rng.uniform(0.5, 8.0, 300)
    for depth in (0.0, 0.1):
        many = crossing_counts(shapes, origins, dirs, free, MARGIN, CHORD, depth)
        one = [ray_crossings(s, origins, dirs, free, MARGIN, CHORD, depth) for s in shapes]
        assert many.tolist() == one
        assert min(one) > 0


def test_clear_crossed_removes_what_rays_see_through():
    lm = LocalMap()
    phantom, big = Circle((2.0, 0.0), 0.25), Circle((0.0, 30.0), 2.0)
    wall = Box((4.1, 0.0), (0.1, 2.0), 0.0)
    for s in (phantom, big, wall):
        lm.insert(s, None)
    assert lm.max_bounding_radius > 2.0
    ang = np.radians(np.arange(-10.0, 10.5, 1.0))
    dirs = np.column_stack((np.cos(ang), np.sin(ang)))
    origins = np.zeros((len(ang), 2))
    free = 4.0 / np.cos(ang)  # every ray ends on the wall's face x = 4
    args = (origins, dirs, free, 2, MARGIN, CHORD, 0.1)
    assert lm.clear_crossed(*args) == 1
    assert lm.obstacles() == [big, wall] and lm.counters()["cleared"] == 1
    assert lm.query((2.0, 0.0), 0.1) == []
    # Far things are untouched by rays that cannot reach them; a removal keeps the largest
    # bounding radius right.
    up = np.array([[0.0, 1.0]] * 3)
    assert (
        lm.clear_crossed(
            np.array([[0.0, 26.0], [0.1, 26.0], [-0.1, 26.0]]),
            up,
            np.full(3, 7.0),
            2,
            MARGIN,
            CHORD,
            0.1,
        )
        == 1
    )  # out at 6
    assert lm.obstacles() == [wall] and lm.max_bounding_radius == wall.bounding_radius
    assert lm.clear_crossed(*args) == 0


def test_clear_crossed_keeps_a_shape_the_scan_also_hit():
    # A real object fitted too large: rays cross its free part, but returns lie on it.
    lm = LocalMap()
    fat = Box((2.0, 0.3), (0.3, 0.6), 0.0)  # the object is only y < 0.3
    lm.insert(fat, None)
    origins = np.zeros((3, 2))
    dirs = np.array([[math.cos(a), math.sin(a)] for a in (0.3, 0.32, 0.0)])
    free = np.array([5.0, 5.0, 1.7])  # two rays pass above the object, one hits its face
    returns = origins[2:] + free[2:, None] * dirs[2:]
    assert lm.clear_crossed(origins, dirs, free, 2, MARGIN, CHORD, 0.1, returns) == 0
    assert lm.obstacles() == [fat]
    assert lm.clear_crossed(origins, dirs, free, 2, MARGIN, CHORD, 0.1) == 1
    with pytest.raises(LocalMapError):
        lm.clear_crossed(origins, dirs, free, 0, MARGIN, CHORD)
    with pytest.raises(LocalMapError):
        crossing_counts([fat], origins, dirs, free[:2], MARGIN, CHORD)


# -- queries against brute force -----------------------------------------------------------

coord = st.floats(-20.0, 20.0, allow_nan=False)
shape_st = st.one_of(
    st.builds(lambda x, y, r: Circle((x, y), r), coord, coord, st.floats(0.05, 2.0)),
    st.builds(
        lambda x, y, hx, hy, yaw: Box((x, y), (hx, hy), yaw),
        coord,
        coord,
        st.floats(0.05, 4.0),
        st.floats(0.05, 1.0),
        st.floats(-math.pi, math.pi),
    ),
)


@settings(max_examples=60, deadline=None)
@given(
    shapes=st.lists(shape_st, min_size=0, max_size=25),
    px=coord,
    py=coord,
    radius=st.floats(0.0, 15.0),
    k=st.integers(1, 8),
    cell=st.sampled_from([0.5, 1.0, 3.0]),
)
def test_query_and_nearest_equal_brute_force(shapes, px, py, radius, k, cell):
    lm = LocalMap(cell_m=cell)
    for s in shapes:
        lm.insert(s, None)
    stored = lm.obstacles()
    p = np.array([px, py])
    got = {id(o) for o in lm.query(p, radius)}
    want = {id(o) for o in stored if signed_distance(o, p) <= radius}
    assert got == want
    dist = sorted(signed_distance(o, p) for o in stored)
    near = [signed_distance(o, p) for o in lm.nearest(p, k)]
    np.testing.assert_allclose(near, dist[:k], atol=1e-12)
    assert len(lm) == len(stored)
