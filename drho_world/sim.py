"""``SimWorld``: the robots' bodies and their environment, stepped one physics step at a time.

No Zenoh, no threads: the world node (``drho_world.node``) owns time and transport and drives this
class. One ``step()`` is: each robot's tracking controller computes a command from its latest
trajectory, pymunk advances ``physics_dt_s``, contact episodes become events, goals are checked,
odometry filters update and the LiDAR rays due in the step are cast.

Time is ``t = k * physics_dt_s`` (an integer step count, so it never drifts).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drho_world import lidar as lidar_mod
from drho_world.control import (
    AerialState,
    DiffState,
    PlanReference,
    track_aerial,
    track_diff,
    track_holonomic,
    wrap_angle,
)
from drho_world.physics import ContactTracker, RobotBody, add_obstacles, add_robot, drive, new_space
from drho_world.scenario import RobotSpec, Scenario
from protocol import Event, Goal, Map, Odom, RobotInfo, Scan, Trajectory, Truth

# A trajectory whose stamp is older than this (sim s) is stale: the robot brakes and holds.
STALE_AFTER_S = 0.5
# Odometry acceleration: finite difference of velocity through a first-order low-pass.
ODOM_ACC_TAU_S = 0.05
# Plans further out than this (m) are not plans but garbage.
MAX_COORD_M = 1e6


class SimError(ValueError):
    """A request the world cannot carry out (unknown robot, unusable trajectory)."""


@dataclass
class _Robot:
    spec: RobotSpec
    rb: RobotBody
    ctrl: object  # DiffState | AerialState | None
    waypoints: tuple
    goal: np.ndarray
    goal_armed: bool = True
    traj: Trajectory | None = None
    plan: PlanReference | None = None
    stopped_reported: bool = True  # nothing to report before the first trajectory
    prev_p: np.ndarray = field(default_factory=lambda: np.zeros(2))
    prev_yaw: float = 0.0
    prev_v: np.ndarray = field(default_factory=lambda: np.zeros(2))
    acc: np.ndarray = field(default_factory=lambda: np.zeros(2))
    # LiDAR revolution in progress
    scan_stamp: float = 0.0
    scan_next: int = 0
    scan_ranges: np.ndarray | None = None
    scan_angles: tuple[float, float] = (0.0, 0.0)  # (angle_min, angle_inc), rad


class SimWorld:
    """The simulated world of one scenario. All times are sim seconds from 0.0."""

    def __init__(self, scenario: Scenario, *, seed: int | None = None, lidar: bool = True,
                 physics_dt_s: float = 0.005) -> None:
        if not (0.0 < physics_dt_s <= 0.05):
            raise SimError(f"physics_dt_s: expected 0 < dt <= 0.05 s, got {physics_dt_s}")
        self.scenario = scenario
        self.physics_dt_s = float(physics_dt_s)
        self.lidar_enabled = bool(lidar)
        self.rng = np.random.default_rng(scenario.seed if seed is None else seed)
        self.steps = 0
        self.space = new_space()
        add_obstacles(self.space, scenario.obstacles)
        self.contacts = ContactTracker()
        self.contacts.install(self.space)
        self._robots: dict[str, _Robot] = {}
        for i, spec in enumerate(scenario.robots):
            rb = add_robot(self.space, spec.name, spec.model.radius_m, spec.model.mass_kg,
                           spec.start_xy, spec.start_yaw_rad, group=i + 1)
            kind = spec.model.kind
            ctrl = (DiffState(ref_yaw_rad=spec.start_yaw_rad) if kind == "diff"
                    else AerialState() if kind == "aerial" else None)
            r = _Robot(spec=spec, rb=rb, ctrl=ctrl, waypoints=tuple(spec.waypoints),
                       goal=spec.final_goal)
            r.prev_p = np.array(spec.start_xy, float)
            r.prev_yaw = float(spec.start_yaw_rad)
            r.scan_ranges = np.full(spec.model.lidar.n_rays, np.inf)
            # Real scanners are not synchronised: stagger the first revolution by the robot's
            # index, so the fleet's scans (and the agents' perception work) spread over time.
            r.scan_stamp = (i / len(scenario.robots)) / spec.model.lidar.rate_hz
            r.scan_angles = lidar_mod.sensor_angles(spec.model.lidar.n_rays,
                                                    spec.model.lidar.fov_rad)
            self._robots[spec.name] = r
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
        for r in self._robots.values():
            self._control(r, t_now, dt)
            r.prev_p = np.array(r.rb.body.position)
            r.prev_yaw = float(r.rb.body.angle)
            r.prev_v = np.array(r.rb.body.velocity)
        self.contacts.now_s = t_now + dt
        self.space.step(dt)
        self.steps += 1
        t_new = self.t
        began, ended = self.contacts.drain()
        for ep in began:
            self._events.append(Event(stamp=t_new, kind="collision_begin", a=ep.a, b=ep.b,
                                      depth=ep.depth_m))
        for ep in ended:
            self._events.append(Event(stamp=t_new, kind="collision_end", a=ep.a, b=ep.b,
                                      depth=ep.depth_m))
        alpha = 1.0 - math.exp(-dt / ODOM_ACC_TAU_S)
        for r in self._robots.values():
            v = np.array(r.rb.body.velocity)
            r.acc += alpha * ((v - r.prev_v) / dt - r.acc)
            self._check_goal(r, t_new)
            if not r.stopped_reported and r.plan is None and float(np.hypot(*v)) < 1e-3:
                r.stopped_reported = True
                self._events.append(Event(stamp=t_new, kind="robot_stopped", a=r.spec.name))
            if self.lidar_enabled:
                self._lidar(r, t_new)

    def _control(self, r: _Robot, t_s: float, dt_s: float) -> None:
        if r.plan is not None and t_s - r.traj.stamp > STALE_AFTER_S:
            r.plan = None  # stale: brake and hold (reported once stopped)
        ref = r.plan.at(t_s) if r.plan is not None else None
        body = r.rb.body
        model = r.spec.model
        if model.kind == "diff":
            r.ctrl, cmd = track_diff(model, r.ctrl, np.array(body.position), body.angle, ref,
                                     dt_s)
            # pymunk moves the body with this velocity during the *next* step, while the heading
            # turns at the commanded rate: aim along the heading at the middle of that step.
            yaw = body.angle + 1.5 * cmd.yaw_rate_rps * dt_s
            v_xy = (cmd.speed_mps * math.cos(yaw), cmd.speed_mps * math.sin(yaw))
            drive(r.rb, v_xy, cmd.yaw_rate_rps, dt_s)
        elif model.kind == "aerial":
            r.ctrl, cmd = track_aerial(model, r.ctrl, np.array(body.position),
                                       np.array(body.velocity), ref, dt_s)
            drive(r.rb, cmd.v_xy, 0.0, dt_s)
        else:
            cmd = track_holonomic(model, np.array(body.position), np.array(body.velocity), ref,
                                  dt_s)
            drive(r.rb, cmd.v_xy, 0.0, dt_s)

    def _check_goal(self, r: _Robot, t_s: float) -> None:
        if r.goal_armed and self._dist_to_goal(r) <= r.spec.goal_tol_m:
            r.goal_armed = False
            self._events.append(Event(stamp=t_s, kind="goal_reached", a=r.spec.name))

    @staticmethod
    def _dist_to_goal(r: _Robot) -> float:
        x, y = r.rb.body.position
        return math.hypot(x - r.goal[0], y - r.goal[1])

    def _lidar(self, r: _Robot, t_s: float) -> None:
        """Cast the rays of the current revolution whose times fall in (t - dt, t]."""
        spec = r.spec.model.lidar
        n = spec.n_rays
        ray_dt = spec.ray_dt_s
        while True:
            # Rays i with stamp + i*ray_dt <= t (a tiny slack absorbs float rounding).
            due = min(n, int(math.floor((t_s - r.scan_stamp) / ray_dt + 1e-9)) + 1)
            if due > r.scan_next:
                self._cast(r, r.scan_next, due, t_s)
                r.scan_next = due
            if r.scan_next < n:
                return
            self._finish_scan(r)

    def _cast(self, r: _Robot, i0: int, i1: int, t_s: float) -> None:
        spec = r.spec.model.lidar
        dt = self.physics_dt_s
        idx = np.arange(i0, i1)
        t_ray = r.scan_stamp + idx * spec.ray_dt_s
        # The body moved linearly from prev to now during the step (pymunk's integrator), so the
        # pose at each ray's own time is an exact interpolation.
        f = np.clip((t_ray - (t_s - dt)) / dt, 0.0, 1.0)
        p1 = np.array(r.rb.body.position)
        yaw1 = float(r.rb.body.angle)
        origins = r.prev_p[None, :] + f[:, None] * (p1 - r.prev_p)[None, :]
        yaws = r.prev_yaw + f * (yaw1 - r.prev_yaw)
        angle_min, angle_inc = r.scan_angles
        ranges = lidar_mod.cast_rays(self.space, origins, yaws + angle_min + idx * angle_inc,
                                     spec.range_max_m, spec.range_min_m, r.rb.lidar_filter)
        sigma = self.scenario.lidar_noise_m
        if sigma > 0:
            hit = np.isfinite(ranges)
            ranges[hit] += self.rng.normal(0.0, sigma, int(hit.sum()))
            ranges[hit & (ranges > spec.range_max_m)] = np.inf
            ranges[hit] = np.maximum(ranges[hit], spec.range_min_m)
        r.scan_ranges[i0:i1] = ranges

    def _finish_scan(self, r: _Robot) -> None:
        spec = r.spec.model.lidar
        angle_min, angle_inc = r.scan_angles
        self._scans.append((r.spec.name, Scan(
            stamp=r.scan_stamp, dt=spec.ray_dt_s, angle_min=angle_min, angle_inc=angle_inc,
            range_min=spec.range_min_m, range_max=spec.range_max_m,
            ranges=r.scan_ranges.copy())))
        # The next revolution starts exactly one period later (no drift from float sums).
        r.scan_stamp = r.scan_stamp + spec.n_rays * spec.ray_dt_s
        r.scan_next = 0
        r.scan_ranges = np.full(spec.n_rays, np.inf)

    # -- inputs --------------------------------------------------------------------------------

    def _robot(self, name: str) -> _Robot:
        try:
            return self._robots[name]
        except KeyError:
            raise SimError(f"unknown robot {name!r}") from None

    def set_trajectory(self, name: str, traj: Trajectory) -> None:
        """Hand a robot its new plan; the latest stamp wins (an older one is ignored).

        Raises ``SimError`` (and changes nothing) for an unknown robot or an unusable plan.
        """
        r = self._robot(name)
        check_trajectory(traj)
        if r.traj is not None and traj.stamp < r.traj.stamp:
            return
        r.plan = PlanReference(traj)
        r.traj = traj
        r.stopped_reported = False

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
        r.goal_armed = True

    # -- outputs -------------------------------------------------------------------------------

    def odom(self, name: str) -> Odom:
        """The robot's own state estimate (position noise per the scenario's ``odom_noise_m``)."""
        r = self._robot(name)
        body = r.rb.body
        p = np.array(body.position)
        sigma = self.scenario.odom_noise_m
        if sigma > 0:
            p = p + self.rng.normal(0.0, sigma, 2)
        return Odom(stamp=self.t, p=p, v=np.array(body.velocity), a=r.acc.copy(),
                    yaw=wrap_angle(float(body.angle)), yaw_rate=float(body.angular_velocity))

    def pop_scans(self) -> list[tuple[str, Scan]]:
        """LiDAR revolutions completed since the last call, as (robot name, scan)."""
        out, self._scans = self._scans, []
        return out

    def pop_events(self) -> list[Event]:
        out, self._events = self._events, []
        return out

    def truth(self) -> Truth:
        rs = list(self._robots.values())
        return Truth(
            stamp=self.t,
            names=tuple(self.robot_names),
            p=np.array([r.rb.body.position for r in rs], float).reshape(-1, 2),
            v=np.array([r.rb.body.velocity for r in rs], float).reshape(-1, 2),
            yaw=np.array([wrap_angle(r.rb.body.angle) for r in rs], float),
            goal=np.array([r.goal for r in rs], float).reshape(-1, 2),
            reached=np.array([self._dist_to_goal(r) <= r.spec.goal_tol_m for r in rs], np.uint8),
        )

    def map_message(self) -> Map:
        infos = tuple(
            RobotInfo(name=r.spec.name, model=r.spec.model.name, radius=r.spec.model.radius_m,
                      goal_tol=r.spec.goal_tol_m, v_max=r.spec.model.v_max_mps,
                      start=np.array(r.spec.start_xy, float))
            for r in self._robots.values()
        )
        return Map(stamp=self.t, scenario=self.scenario.name,
                   obstacles=tuple(self.scenario.obstacles), robots=infos)

    def all_reached(self) -> bool:
        """Every robot within its tolerance of its final goal right now."""
        return all(self._dist_to_goal(r) <= r.spec.goal_tol_m for r in self._robots.values())

    def final_goal(self, name: str) -> np.ndarray:
        return self._robot(name).goal.copy()

    def waypoints(self, name: str) -> tuple:
        """The robot's current waypoint list (from the scenario or its latest Goal)."""
        return self._robot(name).waypoints

    def pose(self, name: str) -> tuple[np.ndarray, float]:
        """Ground-truth position (m) and heading (rad)."""
        body = self._robot(name).rb.body
        return np.array(body.position), float(body.angle)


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
        raise SimError(f"trajectory.ctrl: expected at least {degree + 1} x 2 control points, "
                       f"got shape {ctrl.shape}")
    if not np.all(np.isfinite(ctrl)) or np.max(np.abs(ctrl)) > MAX_COORD_M:
        raise SimError(f"trajectory.ctrl: expected finite points within {MAX_COORD_M:g} m")
    if not (math.isfinite(t0) and math.isfinite(stamp) and math.isfinite(dt) and dt > 0):
        raise SimError("trajectory: t0, stamp and dt_knot must be finite, dt_knot > 0")
