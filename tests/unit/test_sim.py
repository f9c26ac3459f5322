"""SimWorld: tracking in pymunk, braking when stale, collisions, goals, odom/truth, LiDAR timing."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from drho_world.bench.world import bench_one, fit_trajectory, format_table, straight_trajectory
from drho_world.sim.control import PlanReference
from drho_world.sim.world import STALE_AFTER_S, SimError, SimWorld
from protocol import Goal, Trajectory, Waypoint, evaluate
from protocol.scenario import load_scenario, parse_scenario
from tests.unit.test_control import ramp_path, tracking_error


def one_robot(model="disc", start=(0.0, 0.0), yaw_deg=0.0, goal=(3.0, 0.0), extra="", obstacles=""):
    return parse_scenario(
        f"""{extra}
{obstacles}
[[robots]]
name = "a"
model = "{model}"
start = [{start[0]}, {start[1]}]
yaw_deg = {yaw_deg}
goal = [{goal[0]}, {goal[1]}]
""",
        "test.toml",
    )


def restamped(traj: Trajectory, stamp: float) -> Trajectory:
    return Trajectory(
        stamp=stamp, t0=traj.t0, dt_knot=traj.dt_knot, degree=traj.degree, ctrl=traj.ctrl
    )


def follow(world, name, traj, until_s, every=8, log=None):
    """Step the world, re-sending ``traj`` at 25 Hz (as an agent would) until ``until_s``."""
    while world.t < until_s - 1e-9:
        if world.steps % every == 0:
            world.set_trajectory(name, restamped(traj, world.t))
        world.step()
        if log is not None:
            log.append((world.t, *world.pose(name)[0], world.pose(name)[1]))


CASES = [
    ("burger", "line", 0.20, 1.0, 6.0),
    ("burger", "arc", 0.20, 1.0, 6.0),
    ("waffle", "line", 0.24, 1.0, 6.0),
    ("waffle", "arc", 0.24, 1.0, 6.0),
    ("firefly", "arc", 1.2, 2.0, 3.0),
    ("neo", "arc", 1.0, 2.0, 3.0),
    ("disc", "arc", 0.8, 1.5, 3.0),
    ("disc", "line", 0.9, 1.5, 3.0),
]


@pytest.mark.parametrize("name,shape,speed,radius,settle", CASES)
def test_tracks_in_the_physics_world(name, shape, speed, radius, settle):
    """Same tolerances as the pure controllers (max 10 mm, RMS 5 mm after settling)."""
    world = SimWorld(one_robot(name, start=(0.1, -0.1), yaw_deg=math.degrees(0.3)), lidar=False)
    traj = fit_trajectory(*ramp_path(shape, speed, 14.0, radius))
    log = []
    follow(world, "a", traj, 14.0, log=log)
    log = np.array(log)
    refs = PlanReference(traj)
    ref_p = np.array([refs.at(t).p for t in log[:, 0]])
    e_max, e_rms = tracking_error(log[:, 0], log[:, 1:3], ref_p, settle)
    print(f"sim {name} {shape}: max {1e3 * e_max:.2f} mm, RMS {1e3 * e_rms:.2f} mm")
    assert e_max < 0.010 and e_rms < 0.005


@pytest.mark.parametrize("model", ["disc", "burger", "firefly"])
def test_stale_trajectory_brakes_within_limits_and_holds(model):
    world = SimWorld(one_robot(model, goal=(9.0, 0.0)), lidar=False)
    spec = world.scenario.robot("a").model
    traj = straight_trajectory(np.zeros(2), np.array([20.0, 0.0]), spec.v_max_mps * 0.9, 0.0, 0.0)
    follow(world, "a", traj, 3.0)
    last_sent = world.t - world.physics_dt_s * (world.steps % 8 or 8)
    assert np.hypot(*world.odom("a").v) > 0.8 * spec.v_max_mps
    world.pop_events()
    speeds, events = [], []
    while world.t < last_sent + STALE_AFTER_S + 6.0:
        world.step()
        speeds.append((world.t, np.hypot(*world.odom("a").v)))
        events += world.pop_events()
    speeds = np.array(speeds)
    # Still following until the plan is 0.5 s old, then braking.
    assert speeds[speeds[:, 0] < last_sent + STALE_AFTER_S - 0.01, 1].min() > 0.8 * spec.v_max_mps
    decel = -np.diff(speeds[:, 1]) / world.physics_dt_s
    assert decel.max() <= spec.a_max_mps2 * (1 + 1e-6) + 1e-9
    assert speeds[-200:, 1].max() < 1e-3
    p_end = world.pose("a")[0]
    for _ in range(100):
        world.step()
    assert np.hypot(*(world.pose("a")[0] - p_end)) < 1e-4  # holds
    assert [e.kind for e in events] == ["robot_stopped"] and events[0].a == "a"


def test_no_trajectory_at_all_means_standing_still():
    world = SimWorld(one_robot("firefly"), lidar=False)
    for _ in range(200):
        world.step()
    assert np.hypot(*world.pose("a")[0]) == 0.0
    assert world.pop_events() == []


@pytest.mark.parametrize(
    "mutate,match",
    [
        (lambda t: setattr(t, "degree", 0), "degree"),
        (lambda t: setattr(t, "degree", 12), "degree"),
        (lambda t: setattr(t, "ctrl", t.ctrl[:2]), "ctrl"),
        (lambda t: setattr(t, "ctrl", np.full_like(t.ctrl, np.nan)), "ctrl"),
        (lambda t: setattr(t, "ctrl", t.ctrl + 1e9), "ctrl"),
        (lambda t: setattr(t, "dt_knot", 0.0), "dt_knot"),
        (lambda t: setattr(t, "t0", math.inf), "t0"),
    ],
)
def test_unusable_trajectory_is_rejected_without_changing_state(mutate, match):
    good = straight_trajectory(np.zeros(2), np.array([2.0, 0.0]), 0.5, 0.0, 0.0)
    a = SimWorld(one_robot(), lidar=False)
    b = SimWorld(one_robot(), lidar=False)
    a.set_trajectory("a", good)
    b.set_trajectory("a", good)
    for _ in range(40):
        a.step()
        b.step()
    bad = straight_trajectory(np.zeros(2), np.array([0.0, 2.0]), 0.5, 0.0, a.t)
    mutate(bad)
    with pytest.raises(SimError, match=match):
        a.set_trajectory("a", bad)
    for _ in range(40):
        a.step()
        b.step()
    np.testing.assert_array_equal(a.pose("a")[0], b.pose("a")[0])


def test_unknown_robot_and_older_plans():
    world = SimWorld(one_robot(), lidar=False)
    traj = straight_trajectory(np.zeros(2), np.array([1.0, 0.0]), 0.5, 0.0, 1.0)
    with pytest.raises(SimError, match="unknown robot"):
        world.set_trajectory("zz", traj)
    with pytest.raises(SimError, match="unknown robot"):
        world.odom("zz")
    world.set_trajectory("a", traj)
    older = straight_trajectory(np.zeros(2), np.array([0.0, 1.0]), 0.5, 0.0, 0.5)
    world.set_trajectory("a", older)  # out of order: ignored, the latest stamp wins
    for _ in range(100):
        world.step()
    p = world.pose("a")[0]
    assert p[0] > 0.05 and abs(p[1]) < 1e-9


def test_forced_collisions_give_begin_and_end_events_with_depth():
    sc = parse_scenario("""
[[obstacles]]
kind = "wall"
from = [-1.0, 2.0]
to = [1.0, 2.0]
[[robots]]
name = "left"
model = "disc"
start = [-1.5, 0.0]
[[robots]]
name = "right"
model = "disc"
start = [1.5, 0.0]
[[robots]]
name = "up"
model = "disc"
start = [0.0, 1.2]
""")
    world = SimWorld(sc, lidar=False, check_plans=False)  # scripted plans push into contact
    plans = {
        "left": straight_trajectory(np.array([-1.5, 0.0]), np.array([1.5, 0.0]), 0.8, 0.0, 0.0),
        "right": straight_trajectory(np.array([1.5, 0.0]), np.array([-1.5, 0.0]), 0.8, 0.0, 0.0),
        "up": straight_trajectory(np.array([0.0, 1.2]), np.array([0.0, 3.0]), 0.5, 0.0, 0.0),
    }
    events = []
    while world.t < 4.0:
        if world.steps % 8 == 0:
            for n, tr in plans.items():
                world.set_trajectory(n, restamped(tr, world.t))
        world.step()
        events += world.pop_events()
    # Back every robot off where it is, so each episode ends.
    for n in plans:
        p = world.pose(n)[0]
        away = {"left": [-1.0, 0.0], "right": [1.0, 0.0], "up": [0.0, -0.5]}[n]
        plans[n] = straight_trajectory(p, p + np.array(away), 0.5, world.t, world.t)
    while world.t < 6.0:
        if world.steps % 8 == 0:
            for n, tr in plans.items():
                world.set_trajectory(n, restamped(tr, world.t))
        world.step()
        events += world.pop_events()
    pairs = {(e.kind, e.a, e.b) for e in events if e.kind.startswith("collision")}
    assert ("collision_begin", "left", "right") in pairs
    assert ("collision_end", "left", "right") in pairs
    assert ("collision_begin", "up", "obstacle:0") in pairs
    assert ("collision_end", "up", "obstacle:0") in pairs
    ends = [e for e in events if e.kind == "collision_end"]
    assert all(e.depth is not None and 0.0 <= e.depth < 0.03 for e in ends)
    begin_t = {(e.a, e.b): e.stamp for e in events if e.kind == "collision_begin"}
    end_t = {(e.a, e.b): e.stamp for e in ends}
    assert all(begin_t[k] < end_t[k] for k in end_t)
    # The bodies did not pass through each other.
    assert world.pose("left")[0][0] < world.pose("right")[0][0]


def test_goal_reached_once_and_rearmed_by_a_new_goal():
    world = SimWorld(one_robot(goal=(1.0, 0.0)), lidar=False)
    assert not world.all_reached()
    np.testing.assert_array_equal(world.final_goal("a"), [1.0, 0.0])
    traj = straight_trajectory(np.zeros(2), np.array([1.0, 0.0]), 0.5, 0.0, 0.0)
    events = []
    for _ in range(2):
        follow(world, "a", traj, world.t + 2.0)
        events += world.pop_events()
    assert [e.kind for e in events] == ["goal_reached"]
    # Reached when first inside the tolerance (0.1 m for a disc): at 0.5 m/s, near t = 1.8 s.
    assert events[0].stamp == pytest.approx(0.9 / 0.5, abs=0.1)
    assert world.all_reached() and world.truth().reached.tolist() == [1]
    world.set_goal("a", Goal(stamp=world.t, waypoints=(Waypoint(p=np.array([0.0, 1.0])),)))
    np.testing.assert_array_equal(world.final_goal("a"), [0.0, 1.0])
    assert not world.all_reached() and world.truth().reached.tolist() == [0]
    np.testing.assert_array_equal(world.truth().goal, [[0.0, 1.0]])
    back = straight_trajectory(world.pose("a")[0], np.array([0.0, 1.0]), 0.5, world.t, world.t)
    follow(world, "a", back, world.t + 4.0)
    assert [e.kind for e in world.pop_events()] == ["goal_reached"]
    assert world.waypoints("a")[0].p.tolist() == [0.0, 1.0]


def test_odom_matches_truth_and_estimates_acceleration():
    world = SimWorld(one_robot("disc", goal=(5.0, 0.0)), lidar=False)
    # Constant 1 m/s^2 along x from rest: p = t^2 / 2 (a quadratic is exact in a B-spline).
    ts = np.linspace(0.0, 1.0, 101)
    traj = fit_trajectory(ts, np.c_[0.5 * ts**2, 0 * ts], degree=3, dt_knot_s=0.5)
    follow(world, "a", traj, 0.8)
    o, tr = world.odom("a"), world.truth()
    assert o.stamp == tr.stamp == world.t
    np.testing.assert_array_equal(o.p, tr.p[0])
    np.testing.assert_array_equal(o.v, tr.v[0])
    assert o.yaw == tr.yaw[0] == 0.0 and tr.names == ("a",)
    assert o.a == pytest.approx([1.0, 0.0], abs=0.05)
    assert o.v[0] == pytest.approx(0.8, abs=0.02)


def test_diff_drive_odom_yaw_and_rate():
    world = SimWorld(one_robot("burger", goal=(0.5, 0.5)), lidar=False)
    traj = fit_trajectory(*ramp_path("arc", 0.2, 8.0, 0.5))
    follow(world, "a", traj, 6.0)
    o = world.odom("a")
    assert -math.pi <= o.yaw < math.pi
    assert o.yaw_rate == pytest.approx(0.2 / 0.5, abs=0.02)  # v / R on the arc
    vel_heading = math.atan2(o.v[1], o.v[0])
    assert abs(math.remainder(vel_heading - o.yaw, 2 * math.pi)) < 0.02  # moves along heading


def test_diff_drive_backs_up_in_the_physics_world():
    # A reference leaving along -x while the burger faces +x: in pymunk too it drives backward,
    # heading kept, odometry velocity against the heading, and tracks the reference.
    world = SimWorld(one_robot("burger", goal=(-2.0, 0.0)), lidar=False)
    traj = fit_trajectory(*ramp_path("line", 0.15, 14.0, heading_rad=math.pi))
    log = []
    follow(world, "a", traj, 14.0, log=log)
    log = np.array(log)
    o = world.odom("a")
    assert np.abs(log[:, 3]).max() < 0.1  # heading never turned round
    assert o.v[0] < -0.1
    refs = PlanReference(traj)
    ref_p = np.array([refs.at(t).p for t in log[:, 0]])
    assert tracking_error(log[:, 0], log[:, 1:3], ref_p, 6.0)[0] < 0.010


def test_odom_noise_is_gaussian_and_seeded():
    sc = one_robot(extra="odom_noise_m = 0.05")
    errs = []
    world = SimWorld(sc, lidar=False, seed=3)
    for _ in range(2000):
        errs.append(world.odom("a").p - world.truth().p[0])
    errs = np.array(errs)
    assert np.std(errs) == pytest.approx(0.05, rel=0.1) and abs(np.mean(errs)) < 0.005
    again = SimWorld(sc, lidar=False, seed=3)
    other = SimWorld(sc, lidar=False, seed=4)
    np.testing.assert_array_equal(again.odom("a").p, world.truth().p[0] + errs[0])
    assert not np.array_equal(other.odom("a").p, again.odom("a").p)


ROOM = "\n".join(
    f"""
[[obstacles]]
kind = "box"
center = [{x}, {y}]
size = [{w}, {h}]
"""
    for x, y, w, h in [
        (0, 1.9, 4.0, 0.2),
        (0, -1.9, 4.0, 0.2),
        (1.9, 0, 0.2, 4.0),
        (-1.9, 0, 0.2, 4.0),
    ]
)  # inner faces at +-1.8 m


def room_range(x, y, phi, half=1.8, range_max=math.inf):
    """Range from (x, y) inside the square room |x|, |y| < half along world angle phi."""
    c, s = math.cos(phi), math.sin(phi)
    ts = []
    if abs(c) > 1e-12:
        ts.append(((half if c > 0 else -half) - x) / c)
    if abs(s) > 1e-12:
        ts.append(((half if s > 0 else -half) - y) / s)
    t = min(ts)
    return t if t <= range_max else math.inf


def interp_pose(log, t):
    """Pose at time t by linear interpolation of a per-step log (t, x, y, yaw)."""
    return tuple(np.interp(t, log[:, 0], log[:, k]) for k in (1, 2, 3))


@pytest.mark.parametrize("model,shape,speed", [("disc", "line", 0.9), ("burger", "arc", 0.2)])
def test_scan_rays_come_from_the_pose_at_their_own_time(model, shape, speed):
    """Motion distortion: ray i is measured from the pose at stamp + i*dt (translation and, for
    the turning burger, rotation), in direction yaw(t_i) + angle_min + i*angle_inc."""
    sc = one_robot(model, start=(-1.0, -0.3), goal=(0.0, 0.0), obstacles=ROOM)
    world = SimWorld(sc)
    path_t, path_xy = ramp_path(shape, speed, 6.0, 0.6, t_ramp_s=0.5)
    traj = fit_trajectory(path_t, path_xy + np.array([-1.0, -0.3]))
    log = [(0.0, -1.0, -0.3, 0.0)]
    follow(world, "a", traj, 2.5, log=log)
    log = np.array(log)
    scans = world.pop_scans()
    spec = sc.robot("a").model.lidar
    assert len(scans) == int(2.5 * spec.rate_hz) and {n for n, _ in scans} == {"a"}
    assert scans[0][1].stamp == 0.0  # the first robot's scanner starts at once
    stamps = np.array([s.stamp for _, s in scans])
    np.testing.assert_allclose(np.diff(stamps), 1.0 / spec.rate_hz, atol=1e-12)
    name, scan = scans[-1]
    assert scan.dt == pytest.approx(1.0 / (spec.rate_hz * spec.n_rays))
    assert len(scan.ranges) == spec.n_rays and scan.range_max == spec.range_max_m
    i = np.arange(spec.n_rays)
    t_i = scan.stamp + i * scan.dt
    want, frozen = [], []
    x0, y0, yaw0 = interp_pose(log, scan.stamp)
    for k in range(spec.n_rays):
        x, y, yaw = interp_pose(log, t_i[k])
        want.append(
            room_range(x, y, yaw + scan.angle_min + k * scan.angle_inc, 1.8, spec.range_max_m)
        )
        frozen.append(
            room_range(x0, y0, yaw0 + scan.angle_min + k * scan.angle_inc, 1.8, spec.range_max_m)
        )
    want, frozen = np.array(want), np.array(frozen)
    ok = np.isfinite(want)
    assert ok.sum() > 0.8 * spec.n_rays
    np.testing.assert_array_equal(np.isfinite(scan.ranges[ok]), True)
    assert np.max(np.abs(scan.ranges[ok] - want[ok])) < 1e-6
    # ... and the distortion is real: the pose at the scan's stamp would be centimetres off.
    both = ok & np.isfinite(frozen)
    assert np.max(np.abs(scan.ranges[both] - frozen[both])) > 0.01


def test_other_robots_visible_own_shape_not():
    sc = parse_scenario("""
[[robots]]
name = "a"
model = "disc"
start = [0.0, 0.0]
[[robots]]
name = "b"
model = "neo"
start = [2.0, 0.0]
""")
    world = SimWorld(sc)
    for _ in range(int(0.2 / world.physics_dt_s) + 1):
        world.step()
    scans = dict(world.pop_scans())  # the last revolution of each
    a, b = scans["a"], scans["b"]
    k = int(round((0.0 - a.angle_min) / a.angle_inc))  # ray straight along +x
    assert a.ranges[k] == pytest.approx(2.0 - 0.4, abs=1e-6)
    assert np.isinf(a.ranges).sum() > 300  # nothing else around, and not its own disc
    k = int(round((math.pi - b.angle_min) / b.angle_inc)) % len(b.ranges)
    assert b.ranges[k] == pytest.approx(2.0 - 0.2, abs=1e-6)


def test_scanners_are_staggered_across_the_fleet():
    world = SimWorld(load_scenario("circle-4"))
    for _ in range(int(0.2 / world.physics_dt_s)):
        world.step()
    first = {}
    for name, scan in world.pop_scans():
        first.setdefault(name, scan.stamp)
    assert [first[n] for n in world.robot_names] == pytest.approx([0.0, 0.025, 0.05, 0.075])


def test_lidar_noise_and_switch():
    sc = one_robot(extra="lidar_noise_m = 0.02", obstacles=ROOM, start=(0.0, 0.0))
    world = SimWorld(sc, seed=1)
    for _ in range(int(1.0 / world.physics_dt_s)):
        world.step()
    scans = world.pop_scans()
    assert world.pop_scans() == []  # popped once
    r = np.concatenate([s.ranges for _, s in scans])
    x = np.concatenate(
        [
            [room_range(0.0, 0.0, s.angle_min + k * s.angle_inc) for k in range(len(s.ranges))]
            for _, s in scans
        ]
    )
    assert np.std(r - x) == pytest.approx(0.02, rel=0.15)
    quiet = SimWorld(sc, lidar=False)
    for _ in range(int(0.5 / quiet.physics_dt_s)):
        quiet.step()
    assert quiet.pop_scans() == []


def test_map_message_and_time_base():
    sc = parse_scenario(
        """
[[obstacles]]
kind = "circle"
center = [3.0, 3.0]
radius = 0.5
[[robots]]
name = "w"
model = "waffle"
start = [0.0, 0.0]
goal = [1.0, 0.0]
""",
        "m.toml",
        default_name="m",
    )
    world = SimWorld(sc, physics_dt_s=0.01)
    for _ in range(7):
        world.step()
    assert world.t == pytest.approx(0.07) and world.robot_names == ["w"]
    m = world.map_message()
    assert m.scenario == "m" and len(m.obstacles) == 1 and m.obstacles[0].kind == "circle"
    (info,) = m.robots
    assert (info.name, info.model, info.v_max) == ("w", "waffle", 0.26)
    assert info.radius == sc.robot("w").model.radius_m
    assert info.goal_tol == pytest.approx(0.2077 / 2)
    np.testing.assert_array_equal(info.start, [0.0, 0.0])
    with pytest.raises(SimError):
        SimWorld(sc, physics_dt_s=0.0)


def test_straight_trajectory_is_exactly_linear():
    tr = straight_trajectory(np.array([1.0, 2.0]), np.array([4.0, 6.0]), 0.5, 3.0, 3.0)
    for t in np.linspace(3.0, tr.t_end, 17):
        frac = (t - 3.0) / 10.0
        np.testing.assert_allclose(evaluate(tr, t), [1 + 3 * frac, 2 + 4 * frac], atol=1e-12)
    assert tr.t_end == pytest.approx(13.0)


def test_bench_world_rows_and_cli(capsys):
    row = bench_one(3, True, 0.3)
    assert row.robots == 3 and row.lidar and row.sim_s == pytest.approx(0.3)
    # 10 Hz scanners staggered by a third of a period: 3 + 2 + 2 revolutions end by 0.3 s.
    assert row.scans == 7 and row.rays == row.scans * 360
    assert row.wall_total_s >= row.wall_step_s > 0 and row.rtf_max > 0
    assert "robots" in format_table([row], 0.005)
    from drho_world.cli import main

    assert main(["bench-world", "--json", "--sim-seconds", "0.1", "--robots", "2"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [(r["robots"], r["lidar"]) for r in out["rows"]] == [(2, False), (2, True)]
    assert main(["bench-world", "--sim-seconds", "0"]) == 2


def test_a_plan_that_would_teleport_or_outrun_the_robot_is_refused():
    sc = parse_scenario("""
[[robots]]
name = "a"
model = "disc"
start = [0.0, 0.0]
""")
    world = SimWorld(sc, lidar=False)
    ok = straight_trajectory(np.zeros(2), np.array([2.0, 0.0]), 0.8, 0.0, 0.0)
    world.set_trajectory("a", ok)
    far = straight_trajectory(np.array([5.0, 5.0]), np.array([6.0, 5.0]), 0.8, 0.0, 0.1)
    with pytest.raises(SimError, match="from where the robot is"):
        world.set_trajectory("a", far)  # an impostor's plan elsewhere in the yard
    fast = straight_trajectory(np.zeros(2), np.array([20.0, 0.0]), 5.0, 0.0, 0.2)
    with pytest.raises(SimError, match="over 1.5 x"):
        world.set_trajectory("a", fast)
    assert world._robots["a"].traj is ok  # the robot keeps its own plan


def test_the_plan_speed_bound_holds_the_whole_velocity_curve():
    rng = np.random.default_rng(4)
    for degree in (2, 3, 5):
        ctrl = np.cumsum(rng.normal(0.0, 0.4, (degree + 5, 2)), axis=0)
        traj = Trajectory(stamp=0.0, t0=0.0, dt_knot=0.7, degree=degree, ctrl=ctrl)
        ts = np.linspace(0.0, traj.t_end, 400)
        sampled = float(np.max(np.hypot(*evaluate(traj, ts, 1).T)))
        bound = PlanReference(traj).speed_bound()
        assert sampled <= bound + 1e-9
    # Tight for a plan at constant speed, so the fast path passes what the agents send.
    line = straight_trajectory(np.zeros(2), np.array([3.0, 0.0]), 0.8, 0.0, 0.0)
    assert PlanReference(line).speed_bound() == pytest.approx(0.8)


def test_a_plan_that_starts_later_waits_for_its_t0_and_the_robot_follows_the_one_before():
    world = SimWorld(one_robot("disc", goal=(5.0, 0.0)), lidar=False)
    east = Trajectory(stamp=0.0, t0=0.0, dt_knot=1.0, degree=1, ctrl=[[0, 0], [0.5, 0], [1, 0]])
    world.set_trajectory("a", east)
    while world.t < 0.5 - 1e-9:
        world.step()
    # Planned ahead: answers the odometry of 0.5 s but starts at 0.8 s, heading north from
    # where the first plan puts the robot then.
    t0 = 0.8
    north = Trajectory(
        stamp=world.t, t0=t0, dt_knot=1.0, degree=1, ctrl=[[0.4, 0], [0.4, 0.5], [0.4, 1]]
    )
    world.set_trajectory("a", north)
    older = Trajectory(stamp=0.1, t0=0.1, dt_knot=1.0, degree=1, ctrl=[[0, 0], [0, -1], [0, -2]])
    world.set_trajectory("a", older)  # older than the held plan: ignored
    ys = []
    while world.t < 1.6 - 1e-9:
        world.step()
        ys.append((world.t, world.pose("a")[0][1]))
    before = [y for t, y in ys if t < t0 - 0.05]
    after = [y for t, y in ys if t0 + 0.3 < t <= t0 + STALE_AFTER_S]
    assert max(abs(y) for y in before) < 0.01  # still on the first plan, going east
    assert after and min(after) > 0.04  # then on the held one, going north
