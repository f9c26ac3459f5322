"""World cost per simulated second, for fleets of 8 and 32 robots, with and without LiDAR.

The scene is ``circle-N`` (discs to their antipodes) with scripted straight-line trajectories,
re-sent at the agents' 25 Hz as a real run would, so the robots move, meet and push each other in
the middle. What is timed is everything the world does for one sim second except transport:
physics steps (controllers, contacts, LiDAR rays), taking the plans in, and building and encoding
the messages it publishes (odom and truth at 50 Hz, every finished scan, events). The real-time
factor it allows is 1 / (wall s per sim s), on one core.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import numpy as np

from drho_world.sim.world import SimWorld
from protocol import Trajectory, collocation, encode
from protocol.scenario import circle_scenario

PLAN_PERIOD_S = 0.04
PUBLISH_PERIOD_S = 0.02


def straight_trajectory(
    p0: np.ndarray, p1: np.ndarray, speed_mps: float, t0_s: float, stamp_s: float, degree: int = 3
) -> Trajectory:
    """A uniform B-spline moving from ``p0`` at ``t0_s`` to ``p1`` at constant speed.

    Control points on the line at the knots' Greville abscissae reproduce linear motion exactly
    over the valid span; after it the plan holds ``p1``.
    """
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    dist = float(np.hypot(*(p1 - p0)))
    duration = max(dist / speed_mps, 1e-3)
    n_seg = max(1, math.ceil(duration / 1.0))
    dt_knot = duration / n_seg
    m = n_seg + degree
    knots = t0_s + (np.arange(m + degree + 1) - degree) * dt_knot
    grev = np.array([knots[i + 1 : i + degree + 1].mean() for i in range(m)])
    frac = (grev - t0_s) / duration
    ctrl = p0[None, :] + frac[:, None] * (p1 - p0)[None, :]
    return Trajectory(stamp=stamp_s, t0=t0_s, dt_knot=dt_knot, degree=degree, ctrl=ctrl)


def fit_trajectory(
    t_s: np.ndarray,
    xy_m: np.ndarray,
    degree: int = 5,
    dt_knot_s: float = 0.25,
    stamp_s: float = 0.0,
) -> Trajectory:
    """Least-squares uniform B-spline through samples ``xy_m`` (k x 2) at times ``t_s`` (k,).

    The valid span starts at ``t_s[0]`` and covers the samples; used to script test and
    benchmark motions (a real plan comes from an agent).
    """
    t = np.asarray(t_s, float)
    n_seg = max(1, math.ceil((t[-1] - t[0]) / dt_knot_s - 1e-9))
    m = n_seg + degree
    b = collocation(t, t[0], dt_knot_s, m, degree)
    ctrl = np.linalg.lstsq(b, np.asarray(xy_m, float), rcond=None)[0]
    return Trajectory(stamp=stamp_s, t0=float(t[0]), dt_knot=dt_knot_s, degree=degree, ctrl=ctrl)


@dataclass
class BenchRow:
    robots: int
    lidar: bool
    sim_s: float
    wall_step_s: float
    wall_total_s: float
    rays: int
    scans: int
    contacts: int

    @property
    def step_s_per_sim_s(self) -> float:
        return self.wall_step_s / self.sim_s

    @property
    def total_s_per_sim_s(self) -> float:
        return self.wall_total_s / self.sim_s

    @property
    def rtf_max(self) -> float:
        return self.sim_s / self.wall_total_s

    def as_dict(self) -> dict:
        d = asdict(self)
        d.update(
            step_s_per_sim_s=self.step_s_per_sim_s,
            total_s_per_sim_s=self.total_s_per_sim_s,
            rtf_max=self.rtf_max,
        )
        return d


def bench_one(
    n_robots: int,
    lidar: bool,
    sim_seconds: float,
    physics_dt_s: float = 0.005,
    speed_mps: float = 0.9,
) -> BenchRow:
    """Run ``circle-N`` for ``sim_seconds`` and time it."""
    sc = circle_scenario(n_robots)
    world = SimWorld(sc, lidar=lidar, physics_dt_s=physics_dt_s)
    goals = {r.name: np.asarray(r.final_goal, float) for r in sc.robots}
    steps = int(round(sim_seconds / physics_dt_s))
    plan_every = max(1, int(round(PLAN_PERIOD_S / physics_dt_s)))
    pub_every = max(1, int(round(PUBLISH_PERIOD_S / physics_dt_s)))
    wall_step = wall_script = 0.0
    scans = contacts = 0
    t_begin = time.perf_counter()
    for k in range(steps):
        if k % plan_every == 0:
            t0 = time.perf_counter()
            # Agents re-plan from "now" and from where the robot is (the world refuses a plan
            # that starts over a metre away, as the old line does once robots push each other).
            fresh = {
                name: straight_trajectory(world.pose(name)[0], goal, speed_mps, world.t, world.t)
                for name, goal in goals.items()
            }
            wall_script += time.perf_counter() - t0  # the agents' part: not the world's cost
            for name, tr in fresh.items():
                world.set_trajectory(name, tr)
        t0 = time.perf_counter()
        world.step()
        wall_step += time.perf_counter() - t0
        if k % pub_every == 0:
            for name in world.robot_names:
                encode(world.odom(name))
            encode(world.truth())
        for _, scan in world.pop_scans():
            encode(scan)
            scans += 1
        for ev in world.pop_events():
            encode(ev)
            contacts += ev.kind == "collision_begin"
    wall_total = time.perf_counter() - t_begin - wall_script
    rays = scans * sc.robots[0].model.lidar.n_rays
    return BenchRow(
        robots=n_robots,
        lidar=lidar,
        sim_s=steps * physics_dt_s,
        wall_step_s=wall_step,
        wall_total_s=wall_total,
        rays=rays,
        scans=scans,
        contacts=contacts,
    )


def run_bench(
    sim_seconds: float = 5.0, sizes: tuple[int, ...] = (8, 32), physics_dt_s: float = 0.005
) -> list[BenchRow]:
    return [
        bench_one(n, lidar, sim_seconds, physics_dt_s) for n in sizes for lidar in (False, True)
    ]


def format_table(rows: list[BenchRow], physics_dt_s: float) -> str:
    head = (
        f"world cost per simulated second (physics {1 / physics_dt_s:.0f} Hz, "
        f"circle-N discs, scripted straight trajectories, one core)\n"
        f"{'robots':>6} {'lidar':>5} {'sim s':>6} {'step s/sim s':>13} "
        f"{'total s/sim s':>14} {'max RTF':>8} {'rays/sim s':>11} {'contacts':>8}"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"{r.robots:>6} {'on' if r.lidar else 'off':>5} {r.sim_s:>6.1f} "
            f"{r.step_s_per_sim_s:>13.3f} {r.total_s_per_sim_s:>14.3f} {r.rtf_max:>8.2f} "
            f"{r.rays / r.sim_s:>11.0f} {r.contacts:>8d}"
        )
    lines.append(
        "total = steps + taking 25 Hz plans + building and encoding odom/truth (50 Hz), "
        "scans and events; max RTF = 1 / total"
    )
    return "\n".join(lines)


def bench_json(rows: list[BenchRow], physics_dt_s: float) -> dict:
    """``{"bench": "world", "machine", "commit", "physics_dt_s", "rows": [row, ...]}``."""
    from protocol.provenance import provenance

    return {
        "bench": "world",
        **provenance(),
        "physics_dt_s": physics_dt_s,
        "rows": [r.as_dict() for r in rows],
    }
