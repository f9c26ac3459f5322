"""``SimWorld``: the robots' bodies and their environment, stepped one physics step at a time.

No Zenoh, no threads: the world node (``drho_world.node``) owns time and transport and drives this
class. One ``step()`` is: each robot's tracking controller computes a command from its latest
trajectory, pymunk advances ``physics_dt_s``, contact episodes become events, goals are checked,
odometry filters update and the LiDAR rays due in the step are cast.

Time is ``t = k * physics_dt_s`` (an integer step count, so it never drifts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drho_world.sim import lidar as lidar_mod
from drho_world.sim.control import (
    PlanReference,
    aerial_step,
    diff_step,
    holonomic_step,
    hypot2,
    wrap_angle,
)
from drho_world.sim.physics import ContactTracker, RobotBody, add_obstacles, add_robot, new_space
from protocol import Event, Goal, Map, Odom, RobotInfo, Scan, Trajectory, Truth
from protocol.scenario import RobotSpec, Scenario

# A trajectory that took effect (its stamp or its later t0) longer ago than this (sim s) is
# stale: the robot brakes and holds.
STALE_AFTER_S = 0.5
# Odometry acceleration: finite difference of velocity through a first-order low-pass.
ODOM_ACC_TAU_S = 0.05
# Plans further out than this (m) are not plans but garbage.
MAX_COORD_M = 1e6
# A plan must pass within this of where the robot is now (m, plus how far it can have moved since
# the plan's stamp), and stay within this multiple of its model's top speed: a plan that would
# teleport or outrun the robot is not its agent's (plans from the robot's own state start on it
# and keep within its limits at the samples).
MAX_PLAN_JUMP_M = 1.0
MAX_PLAN_SPEED_FACTOR = 1.5


class SimError(ValueError):
    """A request the world cannot carry out (unknown robot, unusable trajectory)."""


@dataclass
class _Lidar:
    """One robot's scanner, precomputed: per-ray time and angle offsets within a revolution."""

    n: int
    ray_dt: float
    angle_min: float
    angle_inc: float
    range_min: float
    range_max: float
    off: np.ndarray  # (n, 2): i * ray_dt (s), i * angle_inc (rad)
    flt: object  # lidar_mod.ray_filter of the robot's own-shape-blind filter


@dataclass
class _Robot:
    spec: RobotSpec
    rb: RobotBody
    kind: str
    waypoints: tuple
    goal: np.ndarray
    lid: _Lidar
    goal_armed: bool = True
    traj: Trajectory | None = None
    plan: PlanReference | None = None
    # A plan that starts later than now (planned ahead for its latency), followed from its t0.
    pending: tuple[PlanReference, Trajectory] | None = None
    plan_since: float = -1.0  # sim time the newest plan was received
    stopped_reported: bool = True  # nothing to report before the first trajectory
    # controller state: diff (speed, yaw rate, reference heading); aerial (achieved accel.)
    ctrl_v: float = 0.0
    ctrl_w: float = 0.0
    ctrl_ref_yaw: float = 0.0
    ctrl_ax: float = 0.0
    ctrl_ay: float = 0.0
    # body state before the step being taken: x, y, yaw, vx, vy
    prev: tuple = (0.0, 0.0, 0.0, 0.0, 0.0)
    acc_x: float = 0.0
    acc_y: float = 0.0
    goal_x: float = 0.0
    goal_y: float = 0.0
    # LiDAR revolution in progress
    scan_stamp: float = 0.0
    scan_next: int = 0
    scan_ranges: np.ndarray | None = None


class SimWorld:
    """The simulated world of one scenario. All times are sim seconds from 0.0."""

    def __init__(
        self,
        scenario: Scenario,
        *,
        seed: int | None = None,
        lidar: bool = True,
        physics_dt_s: float = 0.005,
        check_plans: bool = True,
    ) -> None:
        """``check_plans``: refuse plans that would teleport or outrun a robot (off only for
        scripted plans, as tests that force collisions use)."""
        if not (0.0 < physics_dt_s <= 0.05):
            raise SimError(f"physics_dt_s: expected 0 < dt <= 0.05 s, got {physics_dt_s}")
        self.scenario = scenario
        self.physics_dt_s = float(physics_dt_s)
        self.lidar_enabled = bool(lidar)
        self.check_plans = bool(check_plans)
        self.rng = np.random.default_rng(scenario.seed if seed is None else seed)
        self.steps = 0
        self.space = new_space()
        add_obstacles(self.space, scenario.obstacles)
        self.contacts = ContactTracker()
        self.contacts.install(self.space)
        self._robots: dict[str, _Robot] = {}
        for i, spec in enumerate(scenario.robots):
            rb = add_robot(
                self.space,
                spec.name,
                spec.model.radius_m,
                spec.model.mass_kg,
                spec.start_xy,
                spec.start_yaw_rad,
                group=i + 1,
            )
            ls = spec.model.lidar
            angle_min, angle_inc = lidar_mod.sensor_angles(ls.n_rays, ls.fov_rad)
            idx = np.arange(ls.n_rays)
            lid = _Lidar(
                n=ls.n_rays,
                ray_dt=ls.ray_dt_s,
                angle_min=angle_min,
                angle_inc=angle_inc,
                range_min=ls.range_min_m,
                range_max=ls.range_max_m,
                off=np.stack([idx * ls.ray_dt_s, idx * angle_inc], axis=1),
                flt=lidar_mod.ray_filter(rb.lidar_filter),
            )
            r = _Robot(
                spec=spec,
                rb=rb,
                kind=spec.model.kind,
                waypoints=tuple(spec.waypoints),
                goal=spec.final_goal,
                lid=lid,
                ctrl_ref_yaw=float(spec.start_yaw_rad),
            )
            r.goal_x, r.goal_y = float(r.goal[0]), float(r.goal[1])
            r.scan_ranges = np.full(ls.n_rays, np.inf)
            # Real scanners are not synchronised: stagger the first revolution by the robot's
            # index, so the fleet's scans (and the agents' perception work) spread over time.
            r.scan_stamp = (i / len(scenario.robots)) / ls.rate_hz
            self._robots[spec.name] = r
        self._robot_list: list[_Robot] = list(self._robots.values())
        self.robot_names: list[str] = list(self._robots)
        self._scans: list[tuple[str, Scan]] = []
        self._events: list[Event] = []

    # -- time ----------------------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Sim time, s."""
        return self.steps * self.physics_dt_s

    def step(self) -> None:
        """One physics step: controllers, physics, contact events, goals, odometry, LiDAR rays."""
        dt = self.physics_dt_s
        t_now = self.t
        for r in self._robot_list:
            state = r.rb.state()  # controls change force and spin, not position or velocity
            self._control(r, t_now, dt, state)
            r.prev = state
        self.contacts.now_s = t_now + dt
        self.space.step(dt)
        self.steps += 1
        t_new = self.t
        began, ended = self.contacts.drain()
        for ep in began:
            self._events.append(
                Event(stamp=t_new, kind="collision_begin", a=ep.a, b=ep.b, depth=ep.depth_m)
            )
        for ep in ended:
            self._events.append(
                Event(stamp=t_new, kind="collision_end", a=ep.a, b=ep.b, depth=ep.depth_m)
            )
        alpha = 1.0 - math.exp(-dt / ODOM_ACC_TAU_S)
        rays: list[tuple] = []
        for r in self._robot_list:
            x, y, yaw, vx, vy = state = r.rb.state()
            pvx, pvy = r.prev[3], r.prev[4]
            r.acc_x += alpha * ((vx - pvx) / dt - r.acc_x)
            r.acc_y += alpha * ((vy - pvy) / dt - r.acc_y)
            if r.goal_armed and math.hypot(x - r.goal_x, y - r.goal_y) <= r.spec.goal_tol_m:
                r.goal_armed = False
                self._events.append(Event(stamp=t_new, kind="goal_reached", a=r.spec.name))
            if not r.stopped_reported and r.plan is None and hypot2(vx, vy) < 1e-3:
                r.stopped_reported = True
                self._events.append(Event(stamp=t_new, kind="robot_stopped", a=r.spec.name))
            if self.lidar_enabled:
                self._lidar(r, t_new, state, rays)
        if rays:
            self._cast(rays, t_new)

    def _control(self, r: _Robot, t_s: float, dt_s: float, state: tuple) -> None:
        if r.pending is not None and t_s >= r.pending[1].t0 - 1e-9:
            (r.plan, r.traj), r.pending = r.pending, None
        if r.plan is not None and t_s - max(r.traj.stamp, r.traj.t0) > STALE_AFTER_S:
            r.plan = None  # stale: brake and hold (reported once stopped)
        kind = r.kind
        # p, v, a for the disc and diff-drive laws; the multirotor's feeds the jerk forward too
        ref = r.plan.at_xy(t_s, 4 if kind == "aerial" else 3) if r.plan is not None else None
        x, y, yaw, vx, vy = state
        model = r.spec.model
        if kind == "diff":
            v, w, r.ctrl_ref_yaw = diff_step(
                model, r.ctrl_v, r.ctrl_w, r.ctrl_ref_yaw, x, y, yaw, ref, dt_s
            )
            r.ctrl_v, r.ctrl_w = v, w
            # pymunk moves the body with this velocity during the *next* step, while the heading
            # turns at the commanded rate: aim along the heading at the middle of that step.
            aim = yaw + 1.5 * w * dt_s
            r.rb.command(v * math.cos(aim), v * math.sin(aim), w, dt_s, vx, vy)
        elif kind == "aerial":
            r.ctrl_ax, r.ctrl_ay, cvx, cvy = aerial_step(
                model, r.ctrl_ax, r.ctrl_ay, x, y, vx, vy, ref, dt_s
            )
            r.rb.command(cvx, cvy, 0.0, dt_s, vx, vy)
        else:
            cvx, cvy = holonomic_step(model, x, y, vx, vy, ref, dt_s)
            r.rb.command(cvx, cvy, 0.0, dt_s, vx, vy)

    @staticmethod
    def _dist_to_goal(r: _Robot) -> float:
        x, y = r.rb.state()[:2]
        return math.hypot(x - r.goal_x, y - r.goal_y)

    def _lidar(self, r: _Robot, t_s: float, state: tuple, rays: list) -> None:
        """Queue the rays of the current revolution whose times fall in (t - dt, t] (cast by
        ``_cast`` for all robots at once); a completed revolution is queued as a Scan whose
        ranges ``_cast`` fills in before the step returns."""
        lid = r.lid
        n, ray_dt = lid.n, lid.ray_dt
        while True:
            # Rays i with stamp + i*ray_dt <= t (a tiny slack absorbs float rounding).
            due = min(n, int(math.floor((t_s - r.scan_stamp) / ray_dt + 1e-9)) + 1)
            if due > r.scan_next:
                rays.append((r, r.scan_next, due, r.scan_stamp, r.scan_ranges, state))
                r.scan_next = due
            if r.scan_next < n:
                return
            self._finish_scan(r)

    def _cast(self, rays: list, t_s: float) -> None:
        """Cast the queued rays ``(robot, i0, i1, revolution stamp, ranges, state after the step)``
        of every robot in one batch (the arithmetic is ``cast_rays``' and the original per-robot
        interpolation's, ray by ray, so the ranges do not depend on the batching)."""
        dt = self.physics_dt_s
        offs, par, filters = [], [], []
        for r, i0, i1, stamp, _, (x1, y1, yaw1, _, _) in rays:
            lid = r.lid
            x0, y0, yaw0 = r.prev[:3]
            offs.append(lid.off[i0:i1])
            # x0, y0, x1 - x0, y1 - y0 first: the columns the origins are computed from.
            par.append(
                (
                    x0,
                    y0,
                    x1 - x0,
                    y1 - y0,
                    stamp,
                    yaw0,
                    yaw1 - yaw0,
                    lid.angle_min,
                    lid.range_max,
                    lid.range_min,
                )
            )
            filters.append((lid.flt, i1 - i0))
        counts = [c for _, c in filters]
        off = np.concatenate(offs)  # (m, 2): i * ray_dt, i * angle_inc
        par = np.repeat(np.array(par), counts, axis=0)
        stamp, yaw0, dyaw, angle_min, rmax, rmin = par[:, 4:].T
        # The body moved linearly from prev to now during the step (pymunk's integrator), so the
        # pose at each ray's own time is an exact interpolation.
        f = np.minimum(np.maximum(((stamp + off[:, 0]) - (t_s - dt)) / dt, 0.0), 1.0)
        seg = np.empty((len(f), 4))  # x0, y0, x1, y1 of each ray
        seg[:, :2] = par[:, :2] + f[:, None] * par[:, 2:4]
        ang = (yaw0 + f * dyaw) + angle_min + off[:, 1]
        seg[:, 2] = seg[:, 0] + rmax * np.cos(ang)
        seg[:, 3] = seg[:, 1] + rmax * np.sin(ang)
        ranges = lidar_mod.cast_segments(self.space, seg, filters)
        ranges *= rmax
        ranges[ranges < rmin] = np.inf
        sigma = self.scenario.lidar_noise_m
        if sigma > 0:
            hit = np.isfinite(ranges)
            ranges[hit] += self.rng.normal(0.0, sigma, int(hit.sum()))
            ranges[hit & (ranges > rmax)] = np.inf
            ranges[hit] = np.maximum(ranges[hit], rmin[hit])
        k = 0
        for (_, i0, i1, _, buf, _), c in zip(rays, counts, strict=True):
            buf[i0:i1] = ranges[k : k + c]
            k += c

    def _finish_scan(self, r: _Robot) -> None:
        lid = r.lid
        # The ranges array is handed over (a fresh one takes its place): rays of it still queued
        # in this step are written into it by ``_cast``.
        self._scans.append(
            (
                r.spec.name,
                Scan(
                    stamp=r.scan_stamp,
                    dt=lid.ray_dt,
                    angle_min=lid.angle_min,
                    angle_inc=lid.angle_inc,
                    range_min=lid.range_min,
                    range_max=lid.range_max,
                    ranges=r.scan_ranges,
                ),
            )
        )
        # The next revolution starts exactly one period later (no drift from float sums).
        r.scan_stamp = r.scan_stamp + lid.n * lid.ray_dt
        r.scan_next = 0
        r.scan_ranges = np.full(lid.n, np.inf)

    # -- inputs --------------------------------------------------------------------------------

    def _robot(self, name: str) -> _Robot:
        try:
            return self._robots[name]
        except KeyError:
            raise SimError(f"unknown robot {name!r}") from None

    def drop_plan(self, name: str) -> None:
        """Brake ``name`` to a stop now: its agent is gone, and its last plan is a blind one."""
        r = self._robot(name)
        r.plan = r.pending = None

    def set_trajectory(self, name: str, traj: Trajectory) -> None:
        """Hand a robot its new plan; the latest stamp wins (an older one is ignored). A plan
        whose span starts after now (its agent planned ahead of its latency) waits until its
        ``t0``; the robot follows the one before until then.

        Raises ``SimError`` (and changes nothing) for an unknown robot or an unusable plan.
        """
        r = self._robot(name)
        check_trajectory(traj)
        newest = r.pending[1] if r.pending is not None else r.traj
        if newest is not None and traj.stamp < newest.stamp:
            return
        plan = PlanReference(traj)
        if self.check_plans:
            check_feasible(
                plan, traj.stamp, r.rb.state()[:2], max(self.t, traj.t0), r.spec.model.v_max_mps
            )
        r.stopped_reported = False
        r.plan_since = self.t
        if traj.t0 > self.t + 1e-9 and r.plan is not None:
            r.pending = (plan, traj)
            return
        r.plan, r.traj, r.pending = plan, traj, None

    def set_goal(self, name: str, goal: Goal) -> None:
        """Replace a robot's waypoints; its goal-reached event re-arms for the new final one."""
        r = self._robot(name)
        if not goal.waypoints:
            raise SimError("goal: expected at least one waypoint")
        last = np.asarray(goal.waypoints[-1].p, float).reshape(2)
        if not np.all(np.isfinite(last)):
            raise SimError("goal: waypoint positions must be finite")
        r.waypoints = tuple(goal.waypoints)
        r.goal = last.copy()
        r.goal_x, r.goal_y = float(last[0]), float(last[1])
        r.goal_armed = True

    # -- outputs -------------------------------------------------------------------------------

    def odom(self, name: str) -> Odom:
        """The robot's own state estimate (position noise per the scenario's ``odom_noise_m``)."""
        r = self._robot(name)
        x, y, yaw, vx, vy = r.rb.state()
        p = np.array((x, y))
        sigma = self.scenario.odom_noise_m
        if sigma > 0:
            p = p + self.rng.normal(0.0, sigma, 2)
        return Odom(
            stamp=self.t,
            p=p,
            v=np.array((vx, vy)),
            a=np.array((r.acc_x, r.acc_y)),
            yaw=wrap_angle(yaw),
            yaw_rate=float(r.rb.body.angular_velocity),
            plan_stamp=_newest_stamp(r),
            plan_since=r.plan_since,
        )

    def pop_scans(self) -> list[tuple[str, Scan]]:
        """LiDAR revolutions completed since the last call, as (robot name, scan)."""
        out, self._scans = self._scans, []
        return out

    def pop_events(self) -> list[Event]:
        out, self._events = self._events, []
        return out

    def truth(self) -> Truth:
        rs = self._robot_list
        st = [r.rb.state() for r in rs]
        return Truth(
            stamp=self.t,
            names=tuple(self.robot_names),
            p=np.array([s[:2] for s in st], float).reshape(-1, 2),
            v=np.array([s[3:] for s in st], float).reshape(-1, 2),
            yaw=np.array([wrap_angle(s[2]) for s in st], float),
            goal=np.array([r.goal for r in rs], float).reshape(-1, 2),
            reached=np.array(
                [
                    math.hypot(s[0] - r.goal_x, s[1] - r.goal_y) <= r.spec.goal_tol_m
                    for r, s in zip(rs, st, strict=True)
                ],
                np.uint8,
            ),
        )

    def map_message(self) -> Map:
        infos = tuple(
            RobotInfo(
                name=r.spec.name,
                model=r.spec.model.name,
                radius=r.spec.model.radius_m,
                goal_tol=r.spec.goal_tol_m,
                v_max=r.spec.model.v_max_mps,
                start=np.array(r.spec.start_xy, float),
            )
            for r in self._robots.values()
        )
        return Map(
            stamp=self.t,
            scenario=self.scenario.name,
            obstacles=tuple(self.scenario.obstacles),
            robots=infos,
        )

    def all_reached(self) -> bool:
        """Every robot within its tolerance of its final goal right now."""
        return all(self._dist_to_goal(r) <= r.spec.goal_tol_m for r in self._robot_list)

    def final_goal(self, name: str) -> np.ndarray:
        return self._robot(name).goal.copy()

    def waypoints(self, name: str) -> tuple:
        """The robot's current waypoint list (from the scenario or its latest Goal)."""
        return self._robot(name).waypoints

    def pose(self, name: str) -> tuple[np.ndarray, float]:
        """Ground-truth position (m) and heading (rad)."""
        body = self._robot(name).rb.body
        return np.array(body.position), float(body.angle)


def _newest_stamp(r: _Robot) -> float:
    """The stamp of the newest plan a robot has received, held or followed (-1: none): with the
    time it came (``plan_since``), its agent's measure of its plans' latency in sim time."""
    newest = r.pending[1] if r.pending is not None else r.traj
    return -1.0 if newest is None else float(newest.stamp)


def check_feasible(
    plan: PlanReference, stamp_s: float, p_now, t_s: float, v_max_mps: float
) -> None:
    """Raise ``SimError`` unless the plan passes within ``MAX_PLAN_JUMP_M`` (plus how far the
    robot can have moved since ``stamp_s``) of ``p_now`` (m) at ``t_s`` and keeps within
    ``MAX_PLAN_SPEED_FACTOR`` x ``v_max_mps``. Runs for every plan of every robot, so the speed is
    bounded by the derivative's control points (the convex hull holds the whole velocity curve)
    and sampled only when that bound is over the limit."""
    px, py = plan.at_xy(t_s)[:2]
    jump = math.hypot(px - float(p_now[0]), py - float(p_now[1]))
    allowed = MAX_PLAN_JUMP_M + v_max_mps * max(0.0, t_s - float(stamp_s))
    if jump > allowed:
        raise SimError(
            f"trajectory: {jump:.2f} m from where the robot is (at most {allowed:.2f} m)"
        )
    limit = MAX_PLAN_SPEED_FACTOR * v_max_mps
    if plan.speed_bound() <= limit:
        return
    span = plan.n_seg * plan.dt
    speed = max(math.hypot(*plan.at_xy(plan.t0 + span * i / 20)[2:4]) for i in range(21))
    if speed > limit:
        raise SimError(
            f"trajectory: {speed:.2f} m/s, over {MAX_PLAN_SPEED_FACTOR:g} x the model's "
            f"{v_max_mps:g} m/s"
        )


def check_trajectory(traj: Trajectory) -> None:
    """Raise ``SimError`` unless ``traj`` is a plan the controllers can follow."""
    try:
        degree = int(traj.degree)
        ctrl = np.asarray(traj.ctrl, float)
        t0, dt, stamp = float(traj.t0), float(traj.dt_knot), float(traj.stamp)
    except (TypeError, ValueError, AttributeError) as e:
        raise SimError(f"trajectory: malformed ({e})") from None
    if degree != traj.degree or not 1 <= degree <= 9:
        raise SimError(f"trajectory.degree: expected an integer in 1..9, got {traj.degree!r}")
    if ctrl.ndim != 2 or ctrl.shape[1] != 2 or ctrl.shape[0] < degree + 1:
        raise SimError(
            f"trajectory.ctrl: expected at least {degree + 1} x 2 control points, "
            f"got shape {ctrl.shape}"
        )
    if not np.abs(ctrl).max() <= MAX_COORD_M:  # also false for NaN or inf (max propagates NaN)
        raise SimError(f"trajectory.ctrl: expected finite points within {MAX_COORD_M:g} m")
    if not (math.isfinite(t0) and math.isfinite(stamp) and math.isfinite(dt) and dt > 0):
        raise SimError("trajectory: t0, stamp and dt_knot must be finite, dt_knot > 0")
