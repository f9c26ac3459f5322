"""Headless crowd: every robot of an obstacle-free scenario plans in one process, in lockstep.

Each robot has its own ``Planner`` and ``Tracker`` and knows the others only through the
anonymous ``State``s they would broadcast; it is where its plan says (an ideal integrator: no
world, no tracking error, no LiDAR, no network). So a fleet's planner behaviour (makespan,
separation, yields) is measured in a fraction of a fleet run's time and deterministically: the
quick loop for tuning the neighbour contraction, before a fleet run confirms it.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drho_agent.association import Tracker
from drho_agent.config import planner_config_for
from drho_agent.planner import Planner, PlannerConfig, WaypointQueue
from protocol import State, evaluate


class CrowdError(ValueError):
    """A scenario the headless crowd cannot run (it has obstacles, or no robots)."""


@dataclass
class CrowdResult:
    """Times in sim s, distances in m. ``min_separation_m``: smallest surface-to-surface distance
    between two robots' footprints (as circles of the planner radius) over the run, checked at
    four points per cycle; < 0 is an overlap."""

    scenario: str
    robots: int
    reached: int
    makespan_s: float | None
    mean_arrival_s: float | None
    min_separation_m: float
    sim_s: float
    cpu_s: float
    fallbacks: dict = field(default_factory=dict)
    arrivals_s: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def run_crowd(scenario, configs: list[PlannerConfig] | None = None,
              duration_s: float | None = None, period_s: float = 0.04,
              progress: Callable[[float, int], None] | None = None) -> CrowdResult:
    """Run ``scenario`` (a loaded ``drho_world.scenario.Scenario``) until every robot is at its
    final goal (within its tolerance, below 0.1 m/s) or ``duration_s`` (default: the scenario's).
    ``configs``: one ``PlannerConfig`` per robot (default: each model's, as ``drho-agent run``
    builds it). ``progress(t_s, reached)`` is called about once per simulated second."""
    if scenario.obstacles:
        raise CrowdError(f"{scenario.name}: has {len(scenario.obstacles)} obstacles; the headless "
                         "crowd has no map (use `drho-world bench` for scenes with obstacles)")
    robots = scenario.robots
    if not robots:
        raise CrowdError(f"{scenario.name}: no robots")
    if configs is None:
        configs = [planner_config_for(r) for r in robots]
    if len(configs) != len(robots):
        raise CrowdError(f"{scenario.name}: {len(configs)} configs for {len(robots)} robots")
    planners = [Planner(cfg) for cfg in configs]
    queues = [WaypointQueue(list(r.waypoints), tol_m=r.goal_tol_m) for r in robots]
    trackers = [Tracker() for _ in robots]
    n = len(robots)
    radius = np.array([pl.cfg.radius_m for pl in planners])
    size = [np.array([r]) for r in radius]
    goal = np.array([r.final_goal for r in robots], float)
    tol = np.array([r.goal_tol_m for r in robots])
    P = np.array([r.start_xy for r in robots], float)
    V = np.zeros((n, 2))
    A = np.zeros((n, 2))
    end = float(duration_s if duration_s is not None else scenario.duration_s)
    arrival: list[float | None] = [None] * n
    fallbacks: Counter = Counter()
    min_sep = np.inf
    sum_r = radius[:, None] + radius[None, :]
    off_diag = ~np.eye(n, dtype=bool)
    cpu0 = time.process_time()
    t, step, next_report = 0.0, 0, 1.0
    while t < end - 1e-9 and not all(a is not None for a in arrival):
        states = [State(stamp=t, p=P[i].copy(), v=V[i].copy(), a=A[i].copy(), size=size[i])
                  for i in range(n)]
        trajs = []
        for i in range(n):
            trackers[i].update([s for j, s in enumerate(states) if j != i], t)
            res = planners[i].plan(t, P[i], V[i], A[i], queues[i], None, trackers[i].tracks)
            fallbacks[res.fallback] += 1
            trajs.append(res.traj)
        step += 1
        t_next = step * period_s  # no drift from adding periods up
        within = t + period_s * np.arange(1, 5) / 4.0
        X = np.stack([evaluate(tr, within) for tr in trajs])  # n x 4 x 2
        if n > 1:
            gap = np.linalg.norm(X[:, None] - X[None, :], axis=-1).min(axis=-1) - sum_r
            min_sep = min(min_sep, float(gap[off_diag].min()))
        t = t_next
        P = np.stack([evaluate(tr, t) for tr in trajs])
        V = np.stack([evaluate(tr, t, 1) for tr in trajs])
        A = np.stack([evaluate(tr, t, 2) for tr in trajs])
        near = (np.hypot(*(P - goal).T) < tol) & (np.hypot(*V.T) < 0.1)
        for i in np.flatnonzero(near):
            if arrival[i] is None:
                arrival[i] = t
        if progress is not None and t >= next_report - 1e-9:
            progress(t, sum(a is not None for a in arrival))
            next_report += 1.0
    done = [a for a in arrival if a is not None]
    return CrowdResult(
        scenario=scenario.name, robots=n, reached=len(done),
        makespan_s=max(done) if len(done) == n else None,
        mean_arrival_s=float(np.mean(done)) if done else None,
        min_separation_m=float(min_sep) if n > 1 else float("inf"),
        sim_s=t, cpu_s=time.process_time() - cpu0, fallbacks=dict(fallbacks),
        arrivals_s={r.name: a for r, a in zip(robots, arrival, strict=True)},
    )


def format_result(r: CrowdResult) -> str:
    def f(x, unit="s"):
        return "-" if x is None else f"{x:.2f} {unit}"

    lines = [
        f"scenario          {r.scenario} (headless: ideal tracking, no map, lockstep)",
        f"robots reached    {r.reached} / {r.robots}",
        f"makespan          {f(r.makespan_s)}",
        f"mean arrival      {f(r.mean_arrival_s)}",
        f"min separation    {r.min_separation_m:.3f} m",
        "fallbacks         " + ", ".join(f"{k} {v}" for k, v in sorted(r.fallbacks.items())),
        f"sim / cpu         {r.sim_s:.1f} s sim in {r.cpu_s:.1f} CPU s",
    ]
    return "\n".join(lines)
