"""Safe regions: static (preparation) and contracted by neighbours (feedback)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from drho_agent.planning.regions import (
    SRC_NEIGHBOUR,
    SRC_OBSTACLE,
    SRC_RANGE,
    Region,
    RegionSet,
    brake_starts,
    build_corridor_regions,
    build_static_regions,
    contract,
    hold_at_contact,
    polygon,
)
from drho_agent.tracking.robot_size import Footprint, footprint
from protocol.geometry import Box, Circle, ConvexPolygon, Triangle

RANGE = 5.0


def boundary_points(obs, n: int = 240) -> np.ndarray:
    if isinstance(obs, Circle):
        th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        return obs.centre + obs.radius * np.c_[np.cos(th), np.sin(th)]
    v = obs.vertices
    w = np.roll(v, -1, axis=0)
    s = np.linspace(0.0, 1.0, max(2, n // len(v)), endpoint=False)[:, None, None]
    return (v + s * (w - v)).reshape(-1, 2)


def footprint_points(fp: Footprint, c: np.ndarray, n: int = 240) -> np.ndarray:
    if fp.kind == "circle":
        return boundary_points(Circle(c, fp.half_m), n)
    return boundary_points(Box(c, [fp.half_m, fp.half_m]), n)


def assert_excludes(reg: Region, obs, clearance: float = 0.0, safe: bool = False) -> None:
    """The region (unshrunk, or the shrunk one with ``safe``) keeps ``clearance`` from ``obs``."""
    b = reg.b_safe if safe else reg.b
    poly = polygon(reg.A, b, reg.p)
    assert len(poly) >= 3, "empty region"
    region = ConvexPolygon(poly)
    d = region.signed_distance_many(boundary_points(obs))
    assert d.min() >= clearance - 1e-6, f"{obs!r} within {d.min():.4f} of the region"
    # ... and the obstacle does not swallow the region either.
    assert np.all([obs.signed_distance(v) >= -1e-6 for v in poly])


circles = st.builds(
    lambda x, y, r: Circle([x, y], r),
    st.floats(-4, 4),
    st.floats(-4, 4),
    st.floats(0.1, 1.0),
)
boxes = st.builds(
    lambda x, y, hx, hy, yaw: Box([x, y], [hx, hy], yaw),
    st.floats(-4, 4),
    st.floats(-4, 4),
    st.floats(0.05, 1.0),
    st.floats(0.05, 1.0),
    st.floats(0, np.pi),
)
triangles = st.builds(
    lambda x, y, r, a0: Triangle(
        np.array([x, y])
        + r * np.c_[np.cos(a0 + np.array([0, 2.2, 4.1])), np.sin(a0 + np.array([0, 2.2, 4.1]))]
    ),
    st.floats(-4, 4),
    st.floats(-4, 4),
    st.floats(0.15, 1.0),
    st.floats(0, 2 * np.pi),
)
obstacle_lists = st.lists(st.one_of(circles, boxes, triangles), min_size=1, max_size=12)
points = st.tuples(st.floats(-4, 4), st.floats(-4, 4))


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(obstacle_lists, st.lists(points, min_size=1, max_size=4))
def test_static_regions_contain_the_point_and_exclude_every_obstacle(obstacles, pts):
    pts = np.array(pts, float)
    assume(all(o.signed_distance(p) > 1e-3 for o in obstacles for p in pts))
    # Inside the range box (one touching its edge is excluded by the box row, not its own).
    assume(
        all(np.max(np.abs(boundary_points(o) - p)) < RANGE - 0.1 for o in obstacles for p in pts)
    )
    regions = build_static_regions(pts, [obstacles] * len(pts), RANGE)
    assert len(regions) == len(pts)
    for p, reg in zip(pts, regions, strict=True):
        assert reg.contains(p, safe=False)
        assert np.allclose(np.linalg.norm(reg.A, axis=1), 1.0)
        assert set(reg.src.tolist()) <= {SRC_OBSTACLE, SRC_RANGE}
        for obs in obstacles:
            assert_excludes(reg, obs)
        # Nearest first: the first obstacle row belongs to the nearest obstacle.
        if np.any(reg.src == SRC_OBSTACLE):
            nearest = min(obstacles, key=lambda o: o.signed_distance(p))
            a0, b0 = reg.A[0], reg.b[0]
            assert np.all(boundary_points(nearest) @ a0 >= b0 - 1e-6)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(obstacle_lists, points, st.floats(0.1, 0.4))
def test_shrunk_regions_keep_the_robot_radius_from_obstacles(obstacles, p, r_own):
    p = np.array(p, float)
    assume(all(o.signed_distance(p) > r_own + 1e-3 for o in obstacles))
    (reg,) = contract(
        build_static_regions(p[None], [obstacles], RANGE), np.zeros((0, 1, 2)), [], r_own
    )
    assert reg.contains(p)
    for obs in obstacles:
        assert_excludes(reg, obs, clearance=r_own, safe=True)


def test_obstacle_cap_keeps_regions_safe():
    rng = np.random.default_rng(3)
    obstacles = [Circle(c, 0.15) for c in rng.uniform(-3, 3, size=(60, 2)) if np.hypot(*c) > 0.5]

    (reg,) = build_static_regions(np.zeros((1, 2)), [obstacles], RANGE, max_obstacles=3)
    assert np.sum(reg.src == SRC_OBSTACLE) <= 3
    assert reg.contains(np.zeros(2), safe=False)
    for obs in obstacles:
        assert_excludes(reg, obs)


def test_point_inside_an_obstacle_is_handled():
    obstacles = [Box([0.0, 0.0], [1.0, 0.5]), Circle([3.0, 0.0], 1.0)]
    pts = np.array([[0.9, 0.1], [3.2, 0.1], [5.0, 0.0]])
    regions = build_static_regions(pts, [obstacles] * 3, RANGE)
    for p, reg in zip(pts, regions, strict=True):
        assert reg.contains(p, safe=False)
        assert len(polygon(reg.A, reg.b, reg.p)) >= 3
    # Inside the box near its right face: the plan may leave through that face, not go deeper.
    r0 = regions[0]
    assert r0.contains([1.2, 0.1], safe=False) and not r0.contains([0.5, 0.1], safe=False)


def test_per_sample_candidate_lists():
    a, b = Circle([2.0, 0.0], 0.5), Circle([-2.0, 0.0], 0.5)
    pts = np.zeros((2, 2))
    regions = build_static_regions(pts, [[a], [b]], RANGE)
    assert regions[0].contains([-2.0, 0.0], safe=False)  # b not a candidate at sample 0
    assert not regions[0].contains([2.0, 0.0], safe=False)
    assert regions[1].contains([2.0, 0.0], safe=False)
    assert not regions[1].contains([-2.0, 0.0], safe=False)


fps = st.one_of(
    st.floats(0.1, 0.5).map(lambda r: footprint([r])),
    st.tuples(st.floats(0.1, 0.6), st.floats(0.1, 0.6)).map(
        lambda lw: footprint([lw[0], lw[1], 0.2])
    ),
)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    st.lists(st.one_of(circles, boxes), max_size=6),
    st.lists(st.tuples(points, fps), min_size=1, max_size=6),
    points,
    st.floats(0.1, 0.4),
)
def test_contraction_separates_the_point_from_every_inflated_neighbour(obstacles, nbs, p, r_own):
    p = np.array(p, float)
    assume(all(o.signed_distance(p) > r_own + 1e-3 for o in obstacles))
    centres = np.array([c for c, _ in nbs], float)
    feet = [f for _, f in nbs]
    # Non-conflicting configurations: each neighbour's footprint at least r_own from p.
    assume(
        all(
            np.min(np.linalg.norm(footprint_points(f, c) - p, axis=1)) > r_own + 1e-3
            and not _inside(f, c, p)
            for c, f in zip(centres, feet, strict=True)
        )
    )
    static = build_static_regions(p[None], [obstacles], RANGE)
    (reg,) = contract(static, centres[:, None, :], feet, r_own)
    assert reg.contains(p)
    safe = ConvexPolygon(polygon(reg.A, reg.b_safe, reg.p))
    for c, f in zip(centres, feet, strict=True):
        d = safe.signed_distance_many(footprint_points(f, c))
        assert d.min() >= r_own - 1e-6
    for obs in obstacles:
        assert_excludes(reg, obs, clearance=r_own, safe=True)


def _inside(f: Footprint, c, p) -> bool:
    d = np.asarray(p) - c
    return np.hypot(*d) <= f.half_m if f.kind == "circle" else bool(np.all(np.abs(d) <= f.half_m))


def test_contraction_skips_neighbours_outside_the_region():
    wall = Box([1.0, 0.0], [0.1, 2.0])
    static = build_static_regions(np.zeros((1, 2)), [[wall]], RANGE)
    behind = np.array([[[2.0, 0.0]]])  # behind the wall: the wall row already separates it
    (reg,) = contract(static, behind, [footprint([0.2])], 0.2)
    assert not np.any(reg.src == SRC_NEIGHBOUR)
    ahead = np.array([[[-1.0, 0.0]]])
    (reg,) = contract(static, ahead, [footprint([0.2])], 0.2)
    assert np.sum(reg.src == SRC_NEIGHBOUR) == 1


def test_overlapping_robots_split_the_difference():
    # Two robots of radius 0.2 whose centres are 0.3 apart: overlap 0.1, each yields 0.05.
    static = build_static_regions(np.zeros((1, 2)), [[]], RANGE)
    (reg,) = contract(static, np.array([[[0.3, 0.0]]]), [footprint([0.2])], 0.2)
    row = reg.src == SRC_NEIGHBOUR
    assert row.sum() == 1
    assert np.allclose(reg.A[row][0], [1.0, 0.0])
    assert reg.b_safe[row][0] == pytest.approx(-0.05)
    assert len(polygon(reg.A, reg.b_safe, reg.p)) >= 3
    # The other robot, by the same rule, yields the other half: together they separate.
    (other,) = contract(
        build_static_regions(np.array([[0.3, 0.0]]), [[]], RANGE),
        np.zeros((1, 1, 2)),
        [footprint([0.2])],
        0.2,
    )
    row_o = other.src == SRC_NEIGHBOUR
    assert other.b_safe[row_o][0] - other.A[row_o][0] @ [0.3, 0.0] == pytest.approx(-0.05)


def test_conflict_that_would_empty_the_region_falls_back_through_the_point():
    # Squeezed between two neighbours closer than the robot's size on both sides.
    static = build_static_regions(np.zeros((1, 2)), [[]], RANGE)
    centres = np.array([[[0.25, 0.0]], [[-0.25, 0.0]]])
    (reg,) = contract(static, centres, [footprint([0.2]), footprint([0.2])], 0.2)
    assert reg.contains(np.zeros(2))
    assert len(polygon(reg.A, reg.b_safe, reg.p)) >= 3


def test_neighbour_exactly_at_the_point_does_not_crash():
    static = build_static_regions(np.array([[1.0, 1.0]]), [[]], RANGE)
    (reg,) = contract(static, np.array([[[1.0, 1.0]]]), [footprint([0.2])], 0.2)
    assert np.all(np.isfinite(reg.A)) and np.all(np.isfinite(reg.b_safe))
    assert len(polygon(reg.A, reg.b_safe, reg.p)) >= 3


def test_tilt_turns_the_neighbour_row_clockwise():
    static = build_static_regions(np.zeros((1, 2)), [[]], RANGE)
    (plain,) = contract(static, np.array([[[1.0, 0.0]]]), [footprint([0.2])], 0.2)
    (tilted,) = contract(static, np.array([[[1.0, 0.0]]]), [footprint([0.2])], 0.2, 0.3)
    a = tilted.A[tilted.src == SRC_NEIGHBOUR][0]
    assert np.allclose(plain.A[plain.src == SRC_NEIGHBOUR][0], [1.0, 0.0])
    assert a[1] < 0 and np.isclose(np.arctan2(a[1], a[0]), -0.3)
    # Still excludes the neighbour and contains the point.
    assert tilted.contains(np.zeros(2))
    safe = ConvexPolygon(polygon(tilted.A, tilted.b_safe, tilted.p))
    assert (
        safe.signed_distance_many(footprint_points(footprint([0.2]), np.array([1.0, 0]))).min()
        >= 0.2 - 1e-6
    )


def test_neighbour_rows_only_up_to_the_neighbour_horizon():
    # Ten samples 0.1 s apart, a neighbour 1 m ahead at every one: with until_s = 0.45 s only
    # the first five regions get its row; the later ones keep their static rows alone.
    times = 0.1 * np.arange(10)
    static = build_static_regions(np.zeros((10, 2)), [[]] * 10, RANGE, times_s=times)
    ahead = np.tile([1.0, 0.0], (1, 10, 1))
    regs = contract(static, ahead, [footprint([0.2])], 0.2, until_s=0.45)
    counts = [int(np.sum(reg.src == SRC_NEIGHBOUR)) for reg in regs]
    assert counts == [1] * 5 + [0] * 5
    assert all(
        np.sum(reg.src != SRC_NEIGHBOUR) == np.sum(st.src != SRC_NEIGHBOUR)
        for reg, st in zip(regs, static, strict=True)
    )
    # Regions without a time (NaN) count as within the horizon.
    untimed = build_static_regions(np.zeros((2, 2)), [[]] * 2, RANGE)
    assert np.all(np.isnan(RegionSet.from_regions(untimed).t))
    regs = contract(untimed, np.tile([1.0, 0.0], (1, 2, 1)), [footprint([0.2])], 0.2, until_s=0.0)
    assert [int(np.sum(reg.src == SRC_NEIGHBOUR)) for reg in regs] == [1, 1]


def test_tilt_per_neighbour_turns_only_that_neighbours_row():
    static = build_static_regions(np.zeros((1, 2)), [[]], RANGE)
    centres = np.array([[[1.0, 0.0]], [[-1.0, 0.0]]])
    (reg,) = contract(
        static, centres, [footprint([0.2]), footprint([0.2])], 0.2, np.array([0.3, 0.0])
    )
    rows = reg.A[reg.src == SRC_NEIGHBOUR]
    assert len(rows) == 2
    angles = sorted(np.arctan2(rows[:, 1], rows[:, 0]))
    assert np.allclose(angles, [-0.3, np.pi]) or np.allclose(angles, [-np.pi, -0.3])


def test_region_set_behaves_like_a_list_of_regions():
    obstacles = [Circle([1.5, 0.0], 0.3)]
    pts = np.array([[0.0, 0.0], [0.5, 0.0], [1.0, 1.0]])
    rs = build_static_regions(pts, [obstacles] * 3, RANGE, times_s=np.array([0.0, 0.1, 0.2]))
    assert isinstance(rs, RegionSet) and len(rs) == 3
    regs = list(rs)
    assert [r.t_s for r in regs] == [0.0, 0.1, 0.2]
    back = RegionSet.from_regions(regs)
    for r1, r2 in zip(back, regs, strict=True):
        assert np.allclose(r1.A, r2.A) and np.allclose(r1.b, r2.b)
        assert (r1.src == r2.src).all()
    assert rs[-1].t_s == 0.2
    contracted = contract(regs, np.zeros((0, 3, 2)), [], 0.2)
    assert np.allclose(contracted[0].b - contracted[0].b_safe, 0.2)


def test_previous_plan_through_a_neighbour_keeps_the_robot_on_its_side():
    # The previous plan drives straight through a parked neighbour: after it would have passed,
    # the rows still face the way the robot came from (no jump to the far side).
    pts = np.c_[np.linspace(-1.45, 1.55, 31), np.zeros(31)]
    static = build_static_regions(pts, [[]] * 31, RANGE)
    parked = np.zeros((1, 31, 2))
    regs = contract(static, parked, [footprint([0.2])], 0.2)
    for k, reg in enumerate(regs):
        row = reg.src == SRC_NEIGHBOUR
        assert row.sum() == 1
        assert np.allclose(reg.A[row][0], [1.0, 0.0]), f"sample {k}"
        assert not reg.contains([0.5, 0.0]) and not reg.contains([1.5, 0.0])


def test_previous_plan_beside_a_neighbour_passes_on_that_side():
    # Slightly below the neighbour's centre: the rows turn through "stay below it".
    pts = np.c_[np.linspace(-1.45, 1.55, 31), np.zeros(31)]
    static = build_static_regions(pts, [[]] * 31, RANGE)
    parked = np.tile([0.0, 0.05], (1, 31, 1))
    regs = contract(static, parked, [footprint([0.2])], 0.2)
    normals = np.array([reg.A[reg.src == SRC_NEIGHBOUR][0] for reg in regs])
    assert np.all(normals[:, 1] >= -1e-9)  # always pointing up at it: the robot stays below
    assert normals[0, 0] > 0.99 and normals[-1, 0] < -0.99


def test_packed_rows_match_the_regions_one_by_one():
    # Regions of different row counts (padded slots must not leak into the packed rows).
    pts = np.array([[0.0, 0.0], [1.0, 0.2], [2.0, 0.5]])
    obs = [[Circle(np.array([0.5, 1.5]), 0.3)], [], [Box(np.array([2.5, -1.0]), (0.4, 0.4), 0.3)]]
    rs = build_static_regions(pts, obs, 3.0)
    assert len({len(r) for r in rs}) > 1
    counts, rows, src = rs.packed()
    assert counts.tolist() == [len(r) for r in rs]
    want = np.vstack([np.c_[r.A, r.b] for r in rs])
    np.testing.assert_array_equal(rows, want)
    np.testing.assert_array_equal(src, np.concatenate([r.src for r in rs]))


def _old_plan(start, vel, wait_s=0.0, n=41, t0=20.0):
    times = t0 + 0.1 * np.arange(n)
    moving = np.maximum(times - t0 - wait_s, 0.0)
    return times, np.asarray(start, float) + moving[:, None] * np.asarray(vel, float)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(obstacle_lists, points, st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
def test_corridor_regions_exclude_every_obstacle(obstacles, start, vel):
    times, pts = _old_plan(start, vel)
    assume(all(o.signed_distance(p) > 1e-3 for o in obstacles for p in pts))
    regions = build_corridor_regions(pts, obstacles, RANGE, times, times[0], 1.0)
    assert len(regions) == len(pts)
    for reg in regions:
        assert np.allclose(np.linalg.norm(reg.A, axis=1), 1.0)
        # Obstacle-free: every obstacle lies beyond one of the rows.
        for obs in obstacles:
            beyond = [
                np.all(boundary_points(obs) @ a >= bb - 1e-6)
                for a, bb in zip(reg.A, reg.b, strict=True)
            ]
            assert any(beyond), f"{obs!r} not excluded"


def test_corridor_regions_hold_the_whole_segment_and_reach_through_a_gap():
    # The measured stall: a plan waiting 1 s west of the gap between a circle and a box, then
    # going east through it. The point rule's region ends at the apex of the two tangents (about
    # 0.5 m from the point); the corridor of each segment holds every old point of that segment
    # (plus the lead) and reaches through the gap.
    obs = [Circle([0.2, 3.6], 0.5), Box([0.8, 1.2], [0.35, 0.35], np.pi / 4)]
    times, pts = _old_plan([-0.53, 2.89], [0.9, -0.3], wait_s=1.0)
    corr = build_corridor_regions(pts, obs, 3.5, times, times[0], 1.0)
    point = build_static_regions(pts, [obs] * len(pts), 3.5, times_s=times)
    seg = np.floor((times - times[0]) / 1.0 + 1e-9).astype(int)
    for k, reg in enumerate(corr):
        seed = np.flatnonzero(seg == seg[k])
        seed = np.arange(seed[0], min(len(pts), seed[-1] + 3))
        assert np.all(pts[seed] @ reg.A.T <= reg.b + 1e-9)
        assert np.array_equal(reg.A, corr[seed[0]].A)  # one region per segment

    def reach(reg, p, d):
        ad = reg.A @ d
        room = reg.b - 0.3 - reg.A @ p  # after a 0.3 m radius shrink
        return np.min(np.where(ad > 1e-9, room / np.where(ad > 1e-9, ad, 1.0), np.inf))

    east = np.array([0.95, -0.32])
    assert reach(corr[10], pts[10], east) > 2 * reach(point[10], pts[10], east)
    assert reach(corr[20], pts[20], east) > 2.0 > reach(point[20], pts[20], east)


def test_corridor_regions_fall_back_to_the_point_rule_past_the_obstacle_cap():
    obs = [Circle([x, 1.0], 0.2) for x in (-1.0, 0.0, 1.0, 2.0)]
    times, pts = _old_plan([-1.0, 0.0], [0.5, 0.0])
    corr = build_corridor_regions(pts, obs, 3.0, times, times[0], 1.0, max_obstacles=2)
    point = build_static_regions(pts, [obs] * len(pts), 3.0, max_obstacles=2, times_s=times)
    for c, p in zip(corr, point, strict=True):
        np.testing.assert_allclose(c.A, p.A)
        np.testing.assert_allclose(c.b, p.b)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(obstacle_lists, points, st.floats(0.1, 0.4), st.floats(0.01, 0.1))
def test_map_margin_keeps_that_much_more_from_obstacles_only(obstacles, p, r_own, margin):
    p = np.array(p, float)
    assume(all(o.signed_distance(p) > r_own + margin + 1e-3 for o in obstacles))
    # Inside the range box: one touching its edge is excluded by the box row (no margin: the box
    # is the sensing limit, not a wall).
    assume(all(np.max(np.abs(boundary_points(o) - p)) < RANGE - 0.1 for o in obstacles))
    static = build_static_regions(p[None], [obstacles], RANGE)
    (reg,) = contract(static, np.zeros((0, 1, 2)), [], r_own, map_margin_m=margin)
    assert reg.contains(p)
    for obs in obstacles:
        assert_excludes(reg, obs, clearance=r_own + margin, safe=True)
    rng = reg.src == SRC_RANGE
    np.testing.assert_allclose(reg.shrink[rng], r_own)  # the range box is not a wall


def test_contract_takes_one_share_per_neighbour():
    # Two discs on either side of the robot, 2 m away: the row toward each sits at its share of
    # the free gap (2 - 0.2 own - 0.3 neighbour = 1.5 m) from the robot.
    static = build_static_regions(np.zeros((1, 2)), [[]], RANGE)
    centres = np.array([[[2.0, 0.0]], [[-2.0, 0.0]]])
    fps = [footprint([0.3]), footprint([0.3])]
    (reg,) = contract(static, centres, fps, 0.2, share=np.array([0.8, 0.2]))
    nb = reg.src == SRC_NEIGHBOUR
    b = {int(np.sign(a[0])): bb for a, bb in zip(reg.A[nb], reg.b[nb], strict=True)}
    assert b[1] == pytest.approx(0.2 + 0.8 * 1.5)
    assert b[-1] == pytest.approx(0.2 + 0.2 * 1.5)


def test_a_neighbour_running_at_the_robot_is_held_where_it_would_first_touch():
    # Robot standing at the origin; a neighbour (radius 0.2) driving at it along x at 1 m/s.
    t = np.arange(11) * 0.2
    pts = np.zeros((11, 2))
    C = np.stack([np.c_[2.0 - t, np.zeros(11)]])  # 1 x 11 x 2
    held = hold_at_contact(C, [Footprint("circle", 0.2)], pts, 0.2)
    touch = int(np.argmax(2.0 - t < 0.4))  # first sample closer than the two radii
    np.testing.assert_allclose(held[0, :touch], C[0, :touch])
    np.testing.assert_allclose(held[0, touch:], np.tile(C[0, touch - 1], (11 - touch, 1)))
    assert np.all(np.linalg.norm(held[0], axis=1) >= 0.4)  # never inside the robot
    np.testing.assert_allclose(C[0, -1], [0.0, 0.0])  # the input is not modified


def test_neighbours_passing_beside_or_already_overlapping_keep_their_prediction():
    t = np.arange(11) * 0.2
    pts = np.zeros((11, 2))
    beside = np.c_[2.0 - 2.0 * t, np.full(11, 0.5)]  # passes 0.5 m off: never touches
    overlapping = np.c_[0.3 - 0.1 * t, np.zeros(11)]  # inside from the first sample
    C = np.stack([beside, overlapping])
    held = hold_at_contact(C, [Footprint("circle", 0.2)] * 2, pts, 0.2)
    np.testing.assert_allclose(held, C)
    assert hold_at_contact(np.zeros((0, 11, 2)), [], pts, 0.2).shape == (0, 11, 2)


def test_brake_starts_follow_a_stop_at_the_given_deceleration_along_the_path():
    # A neighbour predicted at 1 m/s along x: braking at 2 m/s^2 from the first sample it covers
    # t - t^2 (m) until it stops, 0.25 m on, at 0.5 s.
    t = 3.0 + np.arange(21) * 0.1
    C = np.stack([np.c_[t - t[0], np.zeros(21)]])
    S = brake_starts(C, t, 2.0)
    dt = t - t[0]
    expect = np.where(dt < 0.5, dt - dt * dt, 0.25)
    np.testing.assert_allclose(S[0, :, 0], expect, atol=1e-9)
    np.testing.assert_allclose(S[0, :, 1], 0.0)
    assert np.all(S[0, :, 0] <= C[0, :, 0] + 1e-12)  # never ahead of the prediction
    # Beyond the window the prediction itself; no deceleration: no sweep at all.
    W = brake_starts(C, t, 2.0, window_s=0.3)
    np.testing.assert_allclose(W[0, :4, 0], expect[:4], atol=1e-9)
    np.testing.assert_allclose(W[0, 4:], C[0, 4:])
    np.testing.assert_allclose(brake_starts(C, t, 0.0), C)


def test_brake_starts_follow_a_bend_and_leave_a_standing_neighbour_in_place():
    # Along an L-shaped predicted path (0.2 m per 0.1 s: 2 m/s), braking at 4 m/s^2 stops after
    # 0.5 m, round the corner at (0.4, 0).
    t = np.arange(7) * 0.1
    path = np.array([[0, 0], [0.2, 0], [0.4, 0], [0.4, 0.2], [0.4, 0.4], [0.4, 0.6], [0.4, 0.8]])
    S = brake_starts(np.stack([path, np.full((7, 2), 5.0)]), t, 4.0)
    np.testing.assert_allclose(S[0, -1], [0.4, 0.1], atol=1e-9)
    np.testing.assert_allclose(S[0, 2], [0.32, 0.0], atol=1e-9)  # 2 t - 2 t^2 at 0.2 s
    np.testing.assert_allclose(S[1], 5.0)


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.filter_too_much])
@given(
    st.lists(st.tuples(points, points, fps), min_size=1, max_size=5), points, st.floats(0.1, 0.4)
)
def test_swept_contraction_keeps_the_robot_off_the_whole_swept_footprint(nbs, p, r_own):
    p = np.array(p, float)
    ends = np.array([[a, b] for a, b, _ in nbs], float)  # N x 2 (start, centre) x 2
    feet = [f for _, _, f in nbs]

    def centres_along(e):  # every 5 mm from start to centre
        n = max(2, int(np.ceil(np.hypot(*(e[1] - e[0])) / 0.005)) + 1)
        return e[0] + np.linspace(0.0, 1.0, n)[:, None] * (e[1] - e[0])

    def distance(f, xs):  # from p to the footprint at each of the centres xs
        d = np.abs(p - xs)
        if f.kind == "circle":
            return np.hypot(d[:, 0], d[:, 1]) - f.half_m
        return np.hypot(*np.maximum(d - f.half_m, 0.0).T)

    assume(
        all(
            distance(f, centres_along(e)).min() > r_own + 0.01
            for e, f in zip(ends, feet, strict=True)
        )
    )
    static = build_static_regions(p[None], [[]], RANGE)
    (reg,) = contract(static, ends[:, 1:2], feet, r_own, starts=ends[:, 0:1])
    assert reg.contains(p)
    safe = ConvexPolygon(polygon(reg.A, reg.b_safe, reg.p))
    for e, f in zip(ends, feet, strict=True):
        for x in centres_along(e)[::4]:
            assert safe.signed_distance_many(footprint_points(f, x, 60)).min() >= r_own - 1e-6


def test_a_robot_passing_behind_a_braking_neighbour_keeps_off_its_stretch_of_path():
    # The neighbour (radius 0.2) is predicted 1 m up the y axis from where it is now; the robot's
    # reference point sits on the axis, 0.5 m along: against the prediction alone (centre at
    # y = 1) its row lets it stand there; swept back to the start (y = 0) the robot must keep
    # r_own + 0.2 off the axis.
    static = build_static_regions(np.array([[0.5, 0.5]]), [[]], RANGE)
    centre, start = np.array([[[0.0, 1.0]]]), np.array([[[0.0, 0.0]]])
    (plain,) = contract(static, centre, [footprint([0.2])], 0.2)
    (swept,) = contract(static, centre, [footprint([0.2])], 0.2, starts=start)
    on_axis_near = np.array([0.1, 0.5])
    assert plain.contains(on_axis_near)
    assert not swept.contains(on_axis_near)
    assert swept.contains([0.5, 0.5])


def test_a_robot_inside_a_swept_square_is_asked_out_away_from_its_path():
    # A square neighbour (half 0.2) swept from (0, 0) to (2, 0); the robot's point (1.0, 0.1)
    # lies inside the swept shape though outside both end squares. Its row must point at the
    # path (the robot yields away from it, +y), as for a point inside one square.
    static = build_static_regions(np.array([[1.0, 0.1]]), [[]], RANGE)
    fp = Footprint("square", 0.2)
    (reg,) = contract(static, np.array([[[2.0, 0.0]]]), [fp], 0.1, starts=np.zeros((1, 1, 2)))
    row = reg.src == SRC_NEIGHBOUR
    assert row.sum() == 1
    np.testing.assert_allclose(reg.A[row][0], [0.0, -1.0], atol=1e-9)
    assert reg.contains([1.0, 0.5], safe=False)
    assert not reg.contains([1.0, 0.0], safe=False)
