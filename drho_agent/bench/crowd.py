"""Headless crowd: every robot of a scenario plans in one process, in lockstep.

Each robot has its own ``Planner`` and ``Tracker`` and knows the others only through the
anonymous ``State``s they would broadcast; it is where its plan says (an ideal integrator: no
world, no tracking error, no LiDAR, no network). So a fleet's planner behaviour (makespan,
separation, yields) is measured in a fraction of a fleet run's time and deterministically: the
quick loop for tuning the neighbour contraction, before a fleet run confirms it.

Obstacles are known exactly (the scenario's shapes, as if the local map were perfect and
complete): each cycle builds the static regions along the robot's last plan from the shapes within
reach, as the runtime's preparation thread does from its map, and a robot stalled off its goal
(standing still, or coming no closer to its waypoint) aims at the guide point around them, as the
runtime does. What a fleet run adds is the
LiDAR's view (occlusion, shape fitting) and tracking error.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from drho_agent.planning.config import PlannerConfig, planner_config_for
from drho_agent.planning.planner import prepare_regions, sample_times
from drho_agent.planning.step import PlanStep
from drho_agent.tracking.association import Tracker
from protocol import State, evaluate
from protocol.geometry import from_message, signed_distance


class _KnownMap:
    """The scenario's obstacles as the planner's shapes, queried like ``LocalMap.query``."""

    def __init__(self, obstacles) -> None:
        self.shapes = [from_message(o) for o in obstacles]
        self._c = np.array([s.centre for s in self.shapes], float).reshape(-1, 2)
        self._br = np.array([s.bounding_radius for s in self.shapes], float)

    def query(self, p, radius_m: float) -> list:
        """Shapes within ``radius_m`` of ``p`` (signed distance)."""
        if not self.shapes:
            return []
        near = np.hypot(*(self._c - p).T) - self._br <= radius_m
        return [
            self.shapes[i]
            for i in np.flatnonzero(near)
            if signed_distance(self.shapes[i], p) <= radius_m
        ]

    def clearance(self, pts, radii_m) -> float:
        """Smallest distance (m) from the circles at ``pts`` (n x 2) of ``radii_m`` to a shape."""
        return float(min((s.signed_distance_many(pts) - radii_m).min() for s in self.shapes))

    def static_regions(self, step: PlanStep, t_s: float, p) -> tuple:
        """``(times, regions)`` for a cycle at ``t_s``: built along the last plan (at ``p``
        before the first), from the shapes within its reach plus the sensing range."""
        cfg = step.cfg
        times = sample_times(t_s, cfg)
        pts = evaluate(step.last, times) if step.last is not None else np.tile(p, (len(times), 1))
        centre = pts.mean(axis=0)
        reach = float(np.max(np.linalg.norm(pts - centre, axis=1)))
        cands = self.query(centre, reach + cfg.sensing_range_m)
        return times, prepare_regions(times, pts, cands, t_s, cfg)


class CrowdError(ValueError):
    """A scenario the headless crowd cannot run (no robots, or a config per robot missing)."""


@dataclass
class CrowdResult:
    """Times in sim s, distances in m. ``min_separation_m``: smallest surface-to-surface distance
    between two robots' footprints (as circles of the planner radius) over the run, checked at
    four points per cycle; < 0 is an overlap. ``min_obstacle_clearance_m``: the same between a
    robot and an obstacle (inf without obstacles)."""

    scenario: str
    robots: int
    reached: int
    makespan_s: float | None
    mean_arrival_s: float | None
    min_separation_m: float
    min_obstacle_clearance_m: float
    sim_s: float
    cpu_s: float
    fallbacks: dict = field(default_factory=dict)
    arrivals_s: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def run_crowd(
    scenario,
    configs: list[PlannerConfig] | None = None,
    duration_s: float | None = None,
    period_s: float = 0.04,
    progress: Callable[[float, int], None] | None = None,
    on_plan: Callable | None = None,
) -> CrowdResult:
    """Run ``scenario`` (a loaded ``protocol.scenario.Scenario``) until every robot is at its
    final goal (within its tolerance, below 0.1 m/s) or ``duration_s`` (default: the scenario's).
    ``configs``: one ``PlannerConfig`` per robot (default: each model's, as ``drho-agent run``
    builds it). ``progress(t_s, reached)`` is called about once per simulated second;
    ``on_plan(index, t_s, heard, result)`` after every robot's plan step, with the states it
    heard from the others (``State``) and its ``PlanResult``."""
    robots = scenario.robots
    if not robots:
        raise CrowdError(f"{scenario.name}: no robots")
    if configs is None:
        configs = [planner_config_for(r) for r in robots]
    if len(configs) != len(robots):
        raise CrowdError(f"{scenario.name}: {len(configs)} configs for {len(robots)} robots")
    steps = [
        PlanStep(cfg, r.waypoints, r.goal_tol_m) for cfg, r in zip(configs, robots, strict=True)
    ]
    trackers = [Tracker() for _ in robots]
    world = _KnownMap(scenario.obstacles)
    n = len(robots)
    radius = np.array([s.cfg.radius_m for s in steps])
    size = [np.array([r]) for r in radius]
    goal = np.array([r.final_goal for r in robots], float)
    tol = np.array([r.goal_tol_m for r in robots])
    P = np.array([r.start_xy for r in robots], float)
    V = np.zeros((n, 2))
    A = np.zeros((n, 2))
    end = float(duration_s if duration_s is not None else scenario.duration_s)
    arrival: list[float | None] = [None] * n
    fallbacks: Counter = Counter()
    min_sep = min_obs = np.inf
    sum_r = radius[:, None] + radius[None, :]
    off_diag = ~np.eye(n, dtype=bool)
    cpu0 = time.process_time()
    t, step, next_report = 0.0, 0, 1.0
    while t < end - 1e-9 and not all(a is not None for a in arrival):
        states = [
            State(stamp=t, p=P[i].copy(), v=V[i].copy(), a=A[i].copy(), size=size[i])
            for i in range(n)
        ]
        trajs = []
        for i in range(n):
            heard = [s for j, s in enumerate(states) if j != i]
            trackers[i].update(heard, t)
            tracks = trackers[i].tracks
            # As the runtime's preparation thread: the guide point, then the regions.
            steps[i].guide(t, P[i], world.query, tracks)
            static = world.static_regions(steps[i], t, P[i]) if world.shapes else None
            res = steps[i].cycle(t, P[i], V[i], A[i], tracks, static=static)
            if on_plan is not None:
                on_plan(i, t, heard, res)
            fallbacks[res.fallback] += 1
            trajs.append(res.traj)
        step += 1
        t_next = step * period_s  # no drift from adding periods up
        within = t + period_s * np.arange(1, 5) / 4.0
        X = np.stack([evaluate(tr, within) for tr in trajs])  # n x 4 x 2
        if n > 1:
            gap = np.linalg.norm(X[:, None] - X[None, :], axis=-1).min(axis=-1) - sum_r
            min_sep = min(min_sep, float(gap[off_diag].min()))
        if world.shapes:
            min_obs = min(min_obs, world.clearance(X.reshape(-1, 2), np.repeat(radius, 4)))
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
        scenario=scenario.name,
        robots=n,
        reached=len(done),
        makespan_s=max(done) if len(done) == n else None,
        mean_arrival_s=float(np.mean(done)) if done else None,
        min_separation_m=float(min_sep) if n > 1 else float("inf"),
        min_obstacle_clearance_m=float(min_obs),
        sim_s=t,
        cpu_s=time.process_time() - cpu0,
        fallbacks=dict(fallbacks),
        arrivals_s={r.name: a for r, a in zip(robots, arrival, strict=True)},
    )


def summarize(results: Sequence[CrowdResult]) -> dict:
    """Figures over repeated runs of one scene (``--jitter``): ``runs``; ``all_reached``, the
    runs in which every robot reached; makespan ``mean``, ``median``, ``min`` and ``max`` (s)
    over the runs with a makespan, with ``makespan_unfinished`` counting the others (the duration
    ran out first); ``mean_arrival_s``, the mean of the runs' mean arrivals; and
    ``min_separation_m``, the smallest of any run (< 0: some run had an overlap)."""
    spans = np.array([r.makespan_s for r in results if r.makespan_s is not None], float)
    arrivals = [r.mean_arrival_s for r in results if r.mean_arrival_s is not None]

    def stat(fn) -> float | None:
        return float(fn(spans)) if len(spans) else None

    return {
        "runs": len(results),
        "all_reached": sum(r.reached == r.robots for r in results),
        "makespan_mean_s": stat(np.mean),
        "makespan_median_s": stat(np.median),
        "makespan_min_s": stat(np.min),
        "makespan_max_s": stat(np.max),
        "makespan_unfinished": len(results) - len(spans),
        "mean_arrival_s": float(np.mean(arrivals)) if arrivals else None,
        "min_separation_m": min((r.min_separation_m for r in results), default=float("inf")),
    }


def bench_json(result: CrowdResult, planner_config: str | None = None) -> dict:
    """One run: ``{"bench": "crowd", "machine", "commit", "planner_config", **result}`` (the
    planner override file it ran with, or None)."""
    from protocol.provenance import provenance

    return {
        "bench": "crowd",
        **provenance(),
        "planner_config": planner_config,
        **result.as_dict(),
    }


def jittered_json(
    scenario: str,
    jitter_m: float,
    results: Sequence[CrowdResult],
    stopped: bool = False,
    failure: str | None = None,
    planner_config: str | None = None,
) -> dict:
    """Jittered layouts: ``{"bench": "crowd", "machine", "commit", "planner_config",
    "scenario", "jitter_m", "stopped", "failure", "runs": [...], "summary": summarize(runs)}``."""
    from protocol.provenance import provenance

    return {
        "bench": "crowd",
        **provenance(),
        "planner_config": planner_config,
        "scenario": scenario,
        "jitter_m": jitter_m,
        "stopped": stopped,
        "failure": failure,
        "runs": [r.as_dict() for r in results],
        "summary": summarize(results),
    }


def format_run_line(r: CrowdResult) -> str:
    """One run as one line (``--jitter`` prints one per run before the summary)."""
    span = "-" if r.makespan_s is None else f"{r.makespan_s:.2f} s"
    arr = "-" if r.mean_arrival_s is None else f"{r.mean_arrival_s:.2f} s"
    return (
        f"{r.scenario:22s} reached {r.reached:3d}/{r.robots:<3d} makespan {span:>8s}  "
        f"mean arrival {arr:>8s}  min separation {r.min_separation_m:6.3f} m  "
        f"{r.cpu_s:5.1f} CPU s"
    )


def format_summary(s: dict) -> str:
    def f(x):
        return "-" if x is None else f"{x:.2f} s"

    lines = [
        f"runs              {s['runs']}, every robot reached in {s['all_reached']}",
        f"makespan          mean {f(s['makespan_mean_s'])}, median {f(s['makespan_median_s'])}, "
        f"{f(s['makespan_min_s'])} to {f(s['makespan_max_s'])}"
        + (f"; {s['makespan_unfinished']} unfinished" if s["makespan_unfinished"] else ""),
        f"mean arrival      {f(s['mean_arrival_s'])} (mean over the runs)",
        f"min separation    {s['min_separation_m']:.3f} m (smallest of any run)",
    ]
    return "\n".join(lines)


def format_result(r: CrowdResult) -> str:
    def f(x, unit="s"):
        return "-" if x is None else f"{x:.2f} {unit}"

    lines = [
        f"scenario          {r.scenario} (headless: ideal tracking, known map, lockstep)",
        f"robots reached    {r.reached} / {r.robots}",
        f"makespan          {f(r.makespan_s)}",
        f"mean arrival      {f(r.mean_arrival_s)}",
        f"min separation    {r.min_separation_m:.3f} m",
        f"min obstacle gap  {r.min_obstacle_clearance_m:.3f} m",
        "fallbacks         " + ", ".join(f"{k} {v}" for k, v in sorted(r.fallbacks.items())),
        f"sim / cpu         {r.sim_s:.1f} s sim in {r.cpu_s:.1f} CPU s",
    ]
    return "\n".join(lines)
