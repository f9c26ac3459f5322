"""Scan -> clusters -> world points: gaps, range jumps, the seam, motion compensation,
neighbour removal, free-space clearing, and the whole update_map step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_agent.perception.local_map import LocalMap, ray_crossings
from drho_agent.perception.pose_history import PoseHistory
from drho_agent.perception.scan import (
    PerceptionError,
    PerceptionParams,
    extract_clusters,
    free_rays,
    scan_to_clusters,
    update_map,
)
from drho_world.sim.lidar import cast_rays
from drho_world.sim.physics import static_space
from protocol import Obstacle, Scan
from protocol.geometry import Box, Circle, signed_distance_many

N = 360
INC = 2 * math.pi / N


def make_scan(ranges, stamp=1.0, dt=0.1 / N) -> Scan:
    return Scan(
        stamp=stamp,
        dt=dt,
        angle_min=-math.pi,
        angle_inc=INC,
        range_min=0.05,
        range_max=5.0,
        ranges=np.asarray(ranges, dtype=np.float32),
    )


def still(xy=(0.0, 0.0), yaw=0.0) -> PoseHistory:
    h = PoseHistory()
    h.add(0.0, xy, yaw)
    h.add(5.0, xy, yaw)
    return h


def ray_index(angle_rad: float) -> int:
    return int(round((angle_rad + math.pi) / INC)) % N


def test_clusters_split_at_no_return_gaps():
    r = np.full(N, np.inf)
    r[10:20] = 2.0
    r[21:30] = 2.0  # one no-return ray between: two clusters (the paper)
    clusters = scan_to_clusters(make_scan(r), still())
    assert [len(c) for c in clusters] == [10, 9]
    for c in clusters:
        np.testing.assert_allclose(np.hypot(c[:, 0], c[:, 1]), 2.0, atol=1e-5)


def test_range_jump_splits_objects_overlapping_in_angle():
    r = np.full(N, np.inf)
    r[100:120] = 1.5
    r[120:140] = 3.0  # same angular run, 1.5 m behind
    assert [len(c) for c in scan_to_clusters(make_scan(r), still())] == [20, 20]


def test_jump_threshold_grows_with_range():
    # A wall face-on 4.5 m away: neighbouring points ~8 cm apart, still one cluster; a 20 cm
    # step at 0.5 m (no further from the last point than those 8 cm, relative to range) is a
    # break, and so is a 1 m step at 4.5 m.
    wall = [Obstacle("box", c=np.array([4.6, 0.0]), half=np.array([0.1, 1.0]), yaw=0.0)]
    ang = -math.pi + INC * np.arange(N)
    r = cast_rays(static_space(wall), np.zeros(2), ang, 5.0)
    assert len(scan_to_clusters(make_scan(r), still())) == 1
    near = np.full(N, np.inf)
    near[50:60], near[60:70] = 0.5, 0.7
    assert len(scan_to_clusters(make_scan(near), still())) == 2
    far = np.full(N, np.inf)
    far[50:60], far[60:70] = 3.5, 4.5
    assert len(scan_to_clusters(make_scan(far), still())) == 2


def test_grazing_wall_stays_one_cluster():
    # A long wall 0.8 m to the side: far along it the points spread past the jump threshold,
    # but they continue one straight line.
    wall = [Obstacle("box", c=np.array([0.0, 0.95]), half=np.array([10.0, 0.15]), yaw=0.0)]
    ang = -math.pi + INC * np.arange(N)
    r = cast_rays(static_space(wall), np.zeros(2), ang, 5.0)
    clusters = scan_to_clusters(make_scan(r), still())
    assert len(clusters) == 1
    assert np.ptp(clusters[0][:, 0]) > 8.0


def test_cluster_across_the_seam_is_one():
    r = np.full(N, np.inf)
    r[:5] = 2.0
    r[-5:] = 2.0
    clusters = extract_clusters(make_scan(r), still())
    assert len(clusters) == 1 and len(clusters[0].points) == 10
    # Ordered along the scan: the last rays, then the first ones.
    ang = np.arctan2(clusters[0].points[:, 1], clusters[0].points[:, 0])
    assert np.all(np.diff(np.unwrap(ang)) > 0)


def test_ranges_outside_limits_are_no_returns():
    r = np.full(N, np.inf)
    r[10:20] = 2.0
    r[15] = 0.01  # under range_min
    r[30:40] = 5.0  # at range_max
    r[50:52] = np.nan
    assert [len(c) for c in scan_to_clusters(make_scan(r), still())] == [5, 4]


def moving_wall_scan(yaw_rate: float, speed: float):
    """Scan of a wall x = 3 by a robot moving along +y and turning, ray by ray."""
    wall = [Obstacle("box", c=np.array([3.15, 0.0]), half=np.array([0.15, 20.0]), yaw=0.0)]
    space = static_space(wall)
    dt = 0.1 / N
    t = np.arange(N) * dt
    xy = np.column_stack((np.zeros(N), speed * t))
    yaw = yaw_rate * t
    r = cast_rays(space, xy, yaw - math.pi + INC * np.arange(N), 5.0)
    h = PoseHistory()
    for ts in np.arange(-0.1, 0.3, 0.02):  # 50 Hz odometry of the same motion
        h.add(1.0 + ts, (0.0, speed * ts), yaw_rate * ts)
    return make_scan(r, stamp=1.0, dt=dt), h


@pytest.mark.parametrize("mode,tol", [("ray", 0.005), ("cluster", 0.15), ("none", 1.0)])
def test_motion_compensation(mode, tol):
    scan, poses = moving_wall_scan(yaw_rate=2.0, speed=1.0)
    pts = np.vstack(scan_to_clusters(scan, poses, (), PerceptionParams(compensation=mode)))
    err = np.abs(pts[:, 0] - 3.0).max()
    assert err <= tol
    if mode != "ray":
        ray = np.vstack(scan_to_clusters(scan, poses, (), PerceptionParams(compensation="ray")))
        assert err > np.abs(ray[:, 0] - 3.0).max()


class Disc:
    """A neighbour track: a disc moving at constant velocity."""

    def __init__(self, p0, v, radius_m):
        self.p0, self.v, self.radius_m = np.asarray(p0, float), np.asarray(v, float), radius_m

    def predict(self, t_s):
        return self.p0 + np.outer(np.asarray(t_s, float) - 1.0, self.v)


def test_points_on_a_neighbour_are_dropped():
    scene = [
        Obstacle("circle", c=np.array([2.0, 0.0]), r=0.2),
        Obstacle("box", c=np.array([4.0, 0.0]), half=np.array([0.1, 2.0]), yaw=0.0),
    ]
    ang = -math.pi + INC * np.arange(N)
    r = cast_rays(static_space(scene), np.zeros(2), ang, 5.0)
    scan = make_scan(r)
    before = scan_to_clusters(scan, still())
    robot = Disc((2.0, 0.0), (0.0, 0.0), 0.2)
    after = scan_to_clusters(scan, still(), [robot])
    near = lambda cs: sum(int(np.sum(np.hypot(c[:, 0] - 2, c[:, 1]) < 0.35)) for c in cs)  # noqa
    assert near(before) > 5 and near(after) == 0
    assert sum(len(c) for c in after) < sum(len(c) for c in before)
    # The wall behind is kept, split around the neighbour's shadow.
    assert sum(int(np.sum(np.abs(c[:, 0] - 3.9) < 0.05)) for c in after) > 20
    # A neighbour predicted elsewhere removes nothing; a broken prediction neither.
    moved = Disc((2.0, 3.0), (0.0, 0.0), 0.2)
    assert sum(map(len, scan_to_clusters(scan, still(), [moved]))) == sum(map(len, before))

    class Broken:
        radius_m = 0.2

        def predict(self, t_s):
            return np.full((len(t_s), 2), np.nan)

    assert sum(map(len, scan_to_clusters(scan, still(), [Broken()]))) == sum(map(len, before))


def test_neighbour_prediction_is_evaluated_at_ray_times():
    # The neighbour crosses the beam during the revolution: only its position at the time of
    # each ray matters.
    scene = [Obstacle("circle", c=np.array([2.0, 0.0]), r=0.2)]
    ang = -math.pi + INC * np.arange(N)
    scan = make_scan(cast_rays(static_space(scene), np.zeros(2), ang, 5.0))
    t_hit = scan.stamp + ray_index(0.0) * scan.dt
    passing = Disc((2.0, -(t_hit - 1.0) * 10.0), (0.0, 10.0), 0.2)  # at (2, 0) at t_hit
    assert scan_to_clusters(scan, still(), [passing]) == []


def test_update_map_builds_the_map_and_reports():
    scene = [
        Obstacle("box", c=np.array([2.5, 0.0]), half=np.array([0.3, 0.3]), yaw=0.3),
        Obstacle("circle", c=np.array([-2.0, 1.0]), r=0.3),
    ]
    ang = -math.pi + INC * np.arange(N)
    scan = make_scan(cast_rays(static_space(scene), np.zeros(2), ang, 5.0))
    lm = LocalMap()
    stats = update_map(lm, scan, still(), [], np.zeros(2), PerceptionParams())
    assert set(stats) >= {
        "clusters",
        "shapes",
        "inserted",
        "merged",
        "replaced",
        "evicted",
        "ms",
        "explained",
        "cleared",
    }
    assert stats["cleared"] == 0  # rays beside the box graze the rim its fit guesses
    assert stats["clusters"] == 2 and stats["inserted"] == 2 and len(lm) == 2
    kinds = sorted(o.kind for o in lm.obstacles())
    assert kinds == ["box", "circle"]
    # The same scan again: explained by the map, nothing new.
    again = update_map(lm, scan, still(), [], np.zeros(2), PerceptionParams())
    assert again["explained"] == 2 and again["inserted"] == 0 and len(lm) == 2
    box = next(o for o in lm.obstacles() if isinstance(o, Box))
    truth = Box(scene[0].c, scene[0].half, scene[0].yaw)
    assert np.all(signed_distance_many(box, truth.vertices) <= 0.0)


def test_update_map_without_odometry_skips_the_scan():
    r = np.full(N, np.inf)
    r[10:20] = 2.0
    lm = LocalMap()
    stats = update_map(lm, make_scan(r), PoseHistory(), [], np.zeros(2))
    assert stats["skipped"] == "no pose" and len(lm) == 0 and stats["cleared"] == 0


def test_bad_params():
    with pytest.raises(PerceptionError):
        PerceptionParams(compensation="magic")
    for bad in (
        {"clear_min_rays": 0},
        {"clear_min_rays": 1.5},
        {"clear_margin_m": -0.1},
        {"clear_min_chord_m": math.nan},
        {"clear_depth_m": math.inf},
        {"clear_free_space": "yes"},
    ):
        with pytest.raises(PerceptionError):
            PerceptionParams(**bad)
    assert scan_to_clusters(make_scan(np.full(N, np.inf)), still()) == []


# -- free-space clearing --------------------------------------------------------------------

WALL = Obstacle("box", c=np.array([4.0, 0.0]), half=np.array([0.1, 2.0]), yaw=0.0)


def scan_of(*scene, xy=(0.0, 0.0)) -> Scan:
    ang = -math.pi + INC * np.arange(N)
    return make_scan(cast_rays(static_space(list(scene)), np.asarray(xy, float), ang, 5.0))


def phantom_map(*shapes) -> LocalMap:
    """A map holding shapes nothing in the scans explains (e.g. robots mapped and gone)."""
    lm = LocalMap()
    for shape in shapes:
        lm.insert(shape, shape.polygon(8), (0.0, 0.0))
    return lm


def test_a_phantom_the_rays_pass_through_is_cleared():
    phantom = Circle((2.0, 0.0), 0.25)
    lm = phantom_map(phantom)
    stats = update_map(lm, scan_of(WALL), still(), [], np.zeros(2))
    assert stats["cleared"] == 1 and lm.counters()["cleared"] == 1
    assert all(o is not phantom for o in lm.obstacles())
    # The wall behind it, from this scan's own points.
    assert lm.query((3.9, 0.0), 0.05) and not lm.query((2.0, 0.0), 0.3)


def test_the_wall_the_rays_end_on_is_kept():
    lm = LocalMap()
    for xy in ((0.0, 0.0), (1.0, 1.5), (-1.0, -1.5)):  # face-on and oblique views
        update_map(lm, scan_of(WALL, xy=xy), still(xy), [], np.asarray(xy))
    walls = lm.obstacles()
    assert walls and all(o.signed_distance(np.array([3.9, 0.0])) < 0.05 for o in walls)
    lm.insert(Circle((2.0, 0.5), 0.25), None)
    for xy in ((0.0, 0.0), (1.0, 1.5), (-1.0, -1.5)):
        stats = update_map(lm, scan_of(WALL, xy=xy), still(xy), [], np.asarray(xy))
        assert stats["cleared"] == (1 if xy == (0.0, 0.0) else 0)
        assert stats["inserted"] == 0  # the wall was not cleared and refitted
    assert lm.obstacles() == walls


def test_a_shape_behind_a_wall_is_kept():
    near_wall = Obstacle("box", c=np.array([3.1, 0.0]), half=np.array([0.1, 2.0]), yaw=0.0)
    hidden = Circle((4.2, 0.0), 0.3)
    lm = phantom_map(hidden)
    stats = update_map(lm, scan_of(near_wall), still(), [], np.zeros(2))
    assert stats["cleared"] == 0 and any(o is hidden for o in lm.obstacles())


def test_one_ray_through_a_shape_is_not_enough_by_default():
    # Rays around +x end 0.5 m out; only the one along +x passes the circle at 2.5 m.
    r = np.full(N, np.inf)
    k = ray_index(0.0)
    r[k - 10 : k + 11] = 0.5
    r[k] = 4.0
    for min_rays, cleared in ((2, 0), (1, 1)):
        lm = phantom_map(Circle((2.5, 0.0), 0.3))
        stats = update_map(
            lm, make_scan(r), still(), [], np.zeros(2), PerceptionParams(clear_min_rays=min_rays)
        )
        assert stats["cleared"] == cleared
        assert bool(lm.query((2.5, 0.0), 0.0)) == (not cleared)


@pytest.mark.parametrize("fill,cleared", [(np.inf, 1), (5.0, 1), (7.0, 1), (np.nan, 1), (0.01, 0)])
def test_no_return_rays_clear_but_returns_under_range_min_do_not(fill, cleared):
    # No return (inf, at or past range_max; nan): free up to range_max. Under range_min:
    # nothing was measured, no evidence.
    lm = phantom_map(Circle((2.0, 0.0), 0.25))
    stats = update_map(lm, make_scan(np.full(N, fill)), still(), [], np.zeros(2))
    assert stats["cleared"] == cleared and len(lm) == 1 - cleared


def test_a_shape_the_robot_stands_in_is_not_cleared():
    for around in (Circle((0.1, 0.0), 0.6), Box((0.2, -0.1), (1.0, 0.5), 0.3)):
        lm = phantom_map(around, Circle((2.5, 0.0), 0.25))
        stats = update_map(lm, make_scan(np.full(N, np.inf)), still(), [], np.zeros(2))
        assert stats["cleared"] == 1  # only the disc ahead, though the rays cross both
        assert lm.obstacles() == [around]


def test_clearing_can_be_switched_off():
    lm = phantom_map(Circle((2.0, 0.0), 0.25))
    before = lm.obstacles()
    stats = update_map(
        lm,
        make_scan(np.full(N, np.inf)),
        still(),
        [],
        np.zeros(2),
        PerceptionParams(clear_free_space=False),
    )
    assert stats["cleared"] == 0 and lm.obstacles() == before
    assert lm.counters()["cleared"] == 0


def test_rays_ending_on_a_neighbour_clear_what_lies_before_it():
    # The neighbour now stands at (3, 0); the phantom of it at (1.5, 0) lies in front.
    robot = Obstacle("circle", c=np.array([3.0, 0.0]), r=0.3)
    for neighbours in ([], [Disc((3.0, 0.0), (0.0, 0.0), 0.3)]):
        lm = phantom_map(Circle((1.5, 0.0), 0.25))
        stats = update_map(lm, scan_of(robot), still(), neighbours, np.zeros(2))
        assert stats["cleared"] == 1


def test_free_rays_per_ray_pose_and_length():
    h = PoseHistory()
    h.add(0.0, (0.0, 0.0), 0.0)
    h.add(5.0, (5.0, 0.0), 0.5)  # 1 m/s along x, turning at 0.1 rad/s
    r = np.full(N, 3.0)
    r[0], r[1], r[2], r[3], r[4] = 0.01, 2.0, np.inf, np.nan, 5.0
    scan = make_scan(r)
    origins, dirs, free, returned = free_rays(scan, h)
    idx = np.arange(1, N)  # ray 0 is under range_min: left out
    xy, yaw = h.at(scan.stamp + idx * scan.dt)
    th = yaw + scan.angle_min + idx * scan.angle_inc
    np.testing.assert_allclose(origins, xy)
    np.testing.assert_allclose(dirs, np.column_stack((np.cos(th), np.sin(th))), atol=1e-12)
    np.testing.assert_allclose(free[:4], [2.0, 5.0, 5.0, 5.0])
    assert returned[:4].tolist() == [True, False, False, False] and returned[4:].all()
    # "none": every ray from the pose at the scan stamp.
    o2, d2, _, _ = free_rays(scan, h, PerceptionParams(compensation="none"))
    xy0, yaw0 = h.at(np.array([scan.stamp]))
    np.testing.assert_allclose(o2, np.broadcast_to(xy0, o2.shape))
    np.testing.assert_allclose(
        np.arctan2(d2[:, 1], d2[:, 0]), np.angle(np.exp(1j * (yaw0 + scan.angle_min + idx * INC)))
    )


def test_no_return_rays_prove_the_space_free_only_beyond_the_minimum_range():
    # A hit under range_min comes back as no return (inf), like a real scanner's: such a ray
    # proves nothing before range_min, so it counts only against shapes it enters beyond that.
    # Rays straight through a block 0.1 m ahead (entered at 0.1 m) and through a disc at 2.5 m.
    block, disc = Box((0.3, 0.0), (0.2, 0.5), 0.0), Circle((2.5, 0.0), 0.25)
    ang = np.radians(np.linspace(-5.0, 5.0, 11))
    origins, dirs = np.zeros((11, 2)), np.column_stack((np.cos(ang), np.sin(ang)))
    free = np.full(11, 5.0)
    entry = np.full(11, 0.05 + 0.1)  # range_min + margin, as perception passes for inf rays
    args = (origins, dirs, free, 0.1, 0.02, 0.1)
    assert ray_crossings(block, *args) == 11 and ray_crossings(disc, *args) > 0
    assert ray_crossings(block, *args, entry_m=entry) == 0
    assert ray_crossings(disc, *args, entry_m=entry) == ray_crossings(disc, *args)
