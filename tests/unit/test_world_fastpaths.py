"""The world's fast paths agree with the straightforward computations they replace: the batched
LiDAR cast (all robots' due rays in one call) with per-robot ``cast_rays``, the float evaluation
of a plan with its numpy coefficient tables, the direct Chipmunk body accessors with pymunk's."""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pytest

from drho_world.bench.world import fit_trajectory, straight_trajectory
from drho_world.sim.control import PlanReference, hypot2
from drho_world.sim.lidar import cast_rays, cast_segments, ray_filter, sensor_angles
from drho_world.sim.physics import add_robot, drive, new_space, static_space
from drho_world.sim.world import SimWorld
from protocol import Obstacle, Trajectory
from protocol.scenario import load_scenario


def _restamped(tr: Trajectory, stamp: float) -> Trajectory:
    return Trajectory(stamp=stamp, t0=tr.t0, dt_knot=tr.dt_knot, degree=tr.degree, ctrl=tr.ctrl)


def test_batched_scans_equal_each_robots_own_casts_bit_for_bit():
    """Every ray of every scan equals ``cast_rays`` from the pose interpolated within its step,
    cast robot by robot against the space as it is right after that step."""
    sc = load_scenario("default")
    world = SimWorld(sc)
    n_robots = len(sc.robots)
    lines = {
        r.name: straight_trajectory(r.start_xy, r.final_goal, 0.8 * r.model.v_max_mps, 0.0, 0.0)
        for r in sc.robots
    }
    dt = world.physics_dt_s
    state = []
    for i, r in enumerate(sc.robots):
        spec = r.model.lidar
        state.append(
            {
                "stamp": (i / n_robots) / spec.rate_hz,
                "next": 0,
                "ranges": np.full(spec.n_rays, np.inf),
            }
        )
    want, got = [], []
    for k in range(int(round(0.8 / dt))):
        if k % 8 == 0:
            for name, tr in lines.items():
                world.set_trajectory(name, _restamped(tr, world.t))
        before = [world.pose(r.name) for r in sc.robots]
        world.step()
        t = world.t
        for i, r in enumerate(sc.robots):
            spec, st = r.model.lidar, state[i]
            (p0, yaw0), (p1, yaw1) = before[i], world.pose(r.name)
            angle_min, angle_inc = sensor_angles(spec.n_rays, spec.fov_rad)
            while True:
                due = min(
                    spec.n_rays, int(math.floor((t - st["stamp"]) / spec.ray_dt_s + 1e-9)) + 1
                )
                if due > st["next"]:
                    idx = np.arange(st["next"], due)
                    f = np.clip((st["stamp"] + idx * spec.ray_dt_s - (t - dt)) / dt, 0.0, 1.0)
                    origins = p0[None, :] + f[:, None] * (p1 - p0)[None, :]
                    yaws = yaw0 + f * (yaw1 - yaw0)
                    st["ranges"][st["next"] : due] = cast_rays(
                        world.space,
                        origins,
                        yaws + angle_min + idx * angle_inc,
                        spec.range_max_m,
                        spec.range_min_m,
                        pymunk.ShapeFilter(group=i + 1),
                    )
                    st["next"] = due
                if st["next"] < spec.n_rays:
                    break
                want.append((r.name, st["stamp"], st["ranges"]))
                st["stamp"] += spec.n_rays * spec.ray_dt_s
                st["next"], st["ranges"] = 0, np.full(spec.n_rays, np.inf)
        got += world.pop_scans()
    assert len(want) == len(got) >= 2 * n_robots
    for (name, stamp, ranges), (got_name, scan) in zip(want, got, strict=True):
        assert (got_name, scan.stamp) == (name, stamp)
        np.testing.assert_array_equal(scan.ranges, ranges)
    assert sum(np.isfinite(s.ranges).sum() for _, s in got) > 1000  # the scans see things


def test_cast_segments_runs_use_each_sensors_filter():
    space = static_space([Obstacle(kind="circle", c=np.array([3.0, 0.0]), r=0.5)])
    a = add_robot(space, "a", 0.2, 1.0, (0.0, 0.0), 0.0, group=1)
    b = add_robot(space, "b", 0.2, 1.0, (1.0, 0.0), 0.0, group=2)
    ang = np.linspace(-0.3, 0.3, 7)
    o_a, o_b = np.zeros(2), np.array([1.0, 0.0])
    sep = [
        cast_rays(space, o_a, ang, 5.0, 0.1, a.lidar_filter),
        cast_rays(space, o_b, ang, 5.0, 0.1, b.lidar_filter),
    ]
    seg = np.concatenate(
        [np.c_[np.tile(o, (7, 1)), o + 5.0 * np.c_[np.cos(ang), np.sin(ang)]] for o in (o_a, o_b)]
    )
    alpha = cast_segments(
        space, seg, [(ray_filter(a.lidar_filter), 7), (ray_filter(b.lidar_filter), 7)]
    )
    np.testing.assert_array_equal(
        np.where(alpha * 5.0 < 0.1, np.inf, alpha * 5.0), np.concatenate(sep)
    )
    assert sep[0][3] == pytest.approx(0.8)  # a sees b's disc ...
    assert sep[1][3] == pytest.approx(1.5)  # ... b sees the obstacle, not its own disc
    with pytest.raises(ValueError):
        cast_segments(space, seg, [(ray_filter(a.lidar_filter), 7)])


@pytest.mark.parametrize("degree", [1, 2, 3, 5, 7])
def test_plan_reference_floats_match_the_coefficient_tables(degree):
    rng = np.random.default_rng(degree)
    t = np.linspace(0.4, 3.4, 31)
    xy = np.c_[np.cos(t), np.sin(2 * t)] + 0.01 * rng.normal(size=(31, 2))
    plan = PlanReference(fit_trajectory(t, xy, degree, 0.25))
    for ts in rng.uniform(-0.5, 4.5, 300):
        got = plan.at(float(ts))
        s = (ts - plan.t0) / plan.dt
        outside = s < 0.0 or s > plan.n_seg
        s = min(max(s, 0.0), float(plan.n_seg))
        j = min(int(s), plan.n_seg - 1)
        pw = (s - j) ** np.arange(degree + 1)
        for r, vec in enumerate((got.p, got.v, got.a, got.j)):
            c = plan.coefs[r]
            if c is None or (outside and r > 0):
                assert not vec.any()
            else:
                np.testing.assert_allclose(vec, pw[: degree + 1 - r] @ c[j], rtol=1e-12, atol=1e-12)
        assert plan.at_xy(float(ts)) == tuple(np.concatenate([got.p, got.v, got.a, got.j]))
        for n in (1, 2, 3):  # fewer derivatives: the same leading numbers, zeros after
            part = plan.at_xy(float(ts), n)
            assert part[: 2 * n] == plan.at_xy(float(ts))[: 2 * n] and not any(part[2 * n :])


def test_hypot2_is_numpys_hypot_bit_for_bit():
    rng = np.random.default_rng(0)
    xy = rng.normal(size=(20000, 2)) * 10.0 ** rng.integers(-8, 8, size=(20000, 1))
    got = np.array([hypot2(x, y) for x, y in xy.tolist()])
    np.testing.assert_array_equal(got, np.hypot(xy[:, 0], xy[:, 1]))


def test_body_state_and_command_match_pymunk_attributes_and_drive():
    space = new_space()
    rb = add_robot(space, "a", 0.2, 1.7, (0.3, -0.4), 0.25, group=1)
    twin = add_robot(space, "b", 0.2, 1.7, (5.3, -0.4), 0.25, group=2)
    for k in range(20):
        x, y, yaw, vx, vy = rb.state()
        assert (x, y) == tuple(rb.body.position) and yaw == rb.body.angle
        assert (vx, vy) == tuple(rb.body.velocity)
        cmd = (0.5 * math.cos(0.1 * k), -0.2 + 0.01 * k)
        rb.command(cmd[0], cmd[1], 0.3, 0.005, vx, vy)
        drive(twin, cmd, 0.3, 0.005)
        assert tuple(rb.body.force) == tuple(twin.body.force)
        assert rb.body.angular_velocity == twin.body.angular_velocity == 0.3
        space.step(0.005)
    assert rb.body.velocity == twin.body.velocity
