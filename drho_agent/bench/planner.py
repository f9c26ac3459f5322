"""Planner benchmark: per-phase timings on representative problems (``drho-agent bench-planner``).

Each row is one problem family: ``neighbours`` moving robots (straight lines across the robot's
way, broadcasting anonymous states that go through the real ``Tracker``), ``obstacles`` random
map obstacles (boxes, circles, triangles) around the route, planning order ``n`` and safety mode.
The robot runs its planner in closed loop with an ideal integrator for ``cycles`` cycles (25 Hz),
so the regions are built along real previous plans (the RTI preparation) and the QPs are the ones
the planner meets in motion. Phases, in wall ms:

- preparation: static regions along the last plan (``planner.prepare_regions``);
- feedback: association + prediction + contraction + QP build + PIQP solve (the latency that
  matters: between a new state and the trajectory planned from it); also as process CPU time
  (``feedback_cpu_ms``), which, unlike wall time, does not count waiting for a busy machine;
- each phase separately, and the same QPs solved by a second solver (daqp, a dual active-set
  method) for comparison, with the time ratio.

Pure computation (no Zenoh); numbers depend on the machine and its load.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from drho_agent.planning.planner import (
    Planner,
    PlannerConfig,
    WaypointQueue,
    prepare_regions,
    sample_times,
)
from drho_agent.tracking.association import Tracker
from protocol import State, Waypoint, evaluate
from protocol.geometry import Box, Circle, Triangle

MODELS = {
    # n = 2: a holonomic disc robot; n = 4: an AscTec Firefly-like multirotor (DESIGN §4).
    2: dict(
        order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, j_max_mps3=None, sensing_range_m=5.0
    ),
    4: dict(
        order=4, radius_m=0.3, v_max_mps=1.5, a_max_mps2=2.5, j_max_mps3=8.0, sensing_range_m=5.0
    ),
}
PLAN_PERIOD_S = 0.04


@dataclass
class Problem:
    obstacles: list
    start: np.ndarray
    goal: np.ndarray
    nb_start: np.ndarray  # N x 2
    nb_vel: np.ndarray  # N x 2
    nb_size: list


def make_problem(n_neighbours: int, n_obstacles: int, seed: int = 0) -> Problem:
    """Robot from (0, 0) to (12, 0); obstacles scattered around the route, off the start and the
    goal; neighbours crossing the route at random angles."""
    rng = np.random.default_rng(seed)
    start, goal = np.array([0.0, 0.0]), np.array([12.0, 0.0])
    obstacles: list = []
    tries = 0
    while len(obstacles) < n_obstacles and tries < 10_000:
        tries += 1
        c = np.array([rng.uniform(-1.0, 13.0), rng.uniform(-4.0, 4.0)])
        if min(np.hypot(*(c - start)), np.hypot(*(c - goal))) < 1.2:
            continue
        if any(np.hypot(*(c - o.centre)) < o.bounding_radius + 0.8 for o in obstacles):
            continue
        kind = rng.integers(3)
        if kind == 0:
            obstacles.append(Circle(c, rng.uniform(0.15, 0.5)))
        elif kind == 1:
            obstacles.append(Box(c, rng.uniform(0.1, 0.5, 2), rng.uniform(0, np.pi)))
        else:
            th = rng.uniform(0, 2 * np.pi) + np.array([0.0, 2.1, 4.2])
            r = rng.uniform(0.2, 0.5)
            obstacles.append(Triangle(c + r * np.c_[np.cos(th), np.sin(th)]))
    nb_start, nb_vel, sizes = [], [], []
    for i in range(n_neighbours):
        # Each neighbour crosses the route at x_cross, around the time the robot gets there.
        x_cross = 2.0 + 10.0 * (i + 0.5) / max(n_neighbours, 1) + rng.uniform(-0.5, 0.5)
        ang = rng.uniform(0.3, np.pi - 0.3) * (1 if rng.random() < 0.5 else -1)
        speed = rng.uniform(0.3, 0.8)
        vel = speed * np.array([np.cos(ang), np.sin(ang)])
        t_cross = x_cross / 0.8
        nb_start.append(np.array([x_cross, 0.0]) - vel * t_cross)
        nb_vel.append(vel)
        sizes.append([0.2] if i % 2 == 0 else [0.14, 0.18, 0.19])
    return Problem(
        obstacles,
        start,
        goal,
        np.array(nb_start).reshape(-1, 2),
        np.array(nb_vel).reshape(-1, 2),
        sizes,
    )


def _stats(xs) -> dict:
    a = np.asarray(xs, float)
    if a.size == 0:
        return {"p50": None, "p95": None, "max": None}
    return {
        "p50": round(float(np.percentile(a, 50)), 4),
        "p95": round(float(np.percentile(a, 95)), 4),
        "max": round(float(a.max()), 4),
    }


def _daqp_solve(qp):
    """The same QP through daqp (equalities as sense 5); returns (ms, status)."""
    import daqp

    A = np.vstack([qp.A, qp.G])
    bu = np.r_[qp.b, qp.h_u]
    bl = np.r_[qp.b, qp.h_l]
    bl = np.where(np.isinf(bl), -1e30, bl)
    bu = np.where(np.isinf(bu), 1e30, bu)
    sense = np.r_[np.full(len(qp.b), 5), np.zeros(len(qp.h_u))].astype(np.int32)
    t0 = time.perf_counter()
    _, _, exitflag, _ = daqp.solve(qp.P, qp.c, A, bu, bl, sense)
    return (time.perf_counter() - t0) * 1e3, int(exitflag)


def run_row(
    n_neighbours: int,
    n_obstacles: int,
    order: int,
    safety: str,
    cycles: int = 40,
    seed: int = 0,
    other: bool = True,
    overrides: dict | None = None,
) -> dict:
    """Closed-loop run of one problem family; per-phase statistics (wall ms). ``overrides``:
    changes to the planner config, nested as ``PlannerConfig.updated`` takes them."""
    cfg = PlannerConfig(**MODELS[order]).updated({"safety": {"mode": safety}, **(overrides or {})})
    pb = make_problem(n_neighbours, n_obstacles, seed)
    planner = Planner(cfg)
    tracker = Tracker()
    queue = WaypointQueue([Waypoint(p=pb.goal)], tol_m=0.1)
    p, v, a = pb.start.copy(), np.zeros(2), np.zeros(2)
    t = 0.0
    phases = {
        k: []
        for k in (
            "preparation",
            "feedback",
            "feedback_cpu",
            "association",
            "prediction",
            "contraction",
            "build",
            "solve",
            "other_solve",
        )
    }
    sizes, iters, fallbacks, other_status = [], [], {}, []
    n_vars = 0
    for _ in range(cycles):
        # Preparation: regions along the last plan for this cycle's sample times.
        t_p = time.perf_counter()
        times = sample_times(t, cfg)
        pts = (
            evaluate(planner.last, times)
            if planner.last is not None
            else np.tile(p, (len(times), 1))
        )
        centre = pts.mean(axis=0)
        reach = float(np.max(np.linalg.norm(pts - centre, axis=1))) + cfg.sensing_range_m
        cand = [
            o for o in pb.obstacles if np.hypot(*(o.centre - centre)) - o.bounding_radius <= reach
        ]
        regions = prepare_regions(times, pts, cand, t, cfg)
        phases["preparation"].append((time.perf_counter() - t_p) * 1e3)
        # Feedback: states of the neighbours at this time, then plan.
        t_f = time.perf_counter()
        c_f = time.process_time()
        states = [
            State(stamp=t, p=s + vel * t, v=vel, a=np.zeros(2), size=np.asarray(sz, float))
            for s, vel, sz in zip(pb.nb_start, pb.nb_vel, pb.nb_size, strict=True)
        ]
        tracker.update(states, t)
        t_a = time.perf_counter()
        res = planner.plan(t, p, v, a, queue, regions, tracker.tracks, static_times=times)
        t_end = time.perf_counter()
        phases["feedback_cpu"].append((time.process_time() - c_f) * 1e3)
        phases["feedback"].append((t_end - t_f) * 1e3)
        phases["association"].append((t_a - t_f) * 1e3)
        for k in ("prediction", "contraction", "build", "solve"):
            phases[k].append(res.timings_ms[k])
        sizes.append(res.qp_rows)
        iters.append(res.iterations)
        n_vars = max(n_vars, res.qp_vars)
        fallbacks[res.fallback] = fallbacks.get(res.fallback, 0) + 1
        if other and planner.last_qp is not None and res.fallback == "none":
            ms, st = _daqp_solve(planner.last_qp)
            phases["other_solve"].append(ms)
            other_status.append(st)
        t += PLAN_PERIOD_S
        p, v, a = (evaluate(res.traj, t, r) for r in range(3))
    row = {
        "neighbours": n_neighbours,
        "obstacles": n_obstacles,
        "order": order,
        "safety": safety,
        "variables": n_vars,
        "constraints": int(np.median(sizes)) if sizes else 0,
        "constraints_max": int(max(sizes)) if sizes else 0,
        "iterations": int(np.median(iters)) if iters else 0,
        "iterations_max": int(max(iters)) if iters else 0,
        "feedback_ms": _stats(phases["feedback"]),
        "feedback_cpu_ms": _stats(phases["feedback_cpu"]),
        "preparation_ms": _stats(phases["preparation"]),
        "solve_ms": _stats(phases["solve"]),
        "association_ms": _stats(phases["association"]),
        "prediction_ms": _stats(phases["prediction"]),
        "contraction_ms": _stats(phases["contraction"]),
        "build_ms": _stats(phases["build"]),
        "other_solver": "daqp" if other else None,
        "other_solve_ms": _stats(phases["other_solve"]),
        "other_solved": int(sum(1 for s in other_status if s == 1)),
        "fallbacks": fallbacks,
    }
    o50, s50 = row["other_solve_ms"]["p50"], row["solve_ms"]["p50"]
    row["solve_ratio_piqp_over_other"] = round(s50 / o50, 2) if o50 and s50 else None
    return row


def default_grid() -> list[tuple]:
    return [
        (nb, ob, n, s)
        for n in (2, 4)
        for s in ("samples", "hull")
        for nb in (0, 4, 8, 16)
        for ob in (0, 10, 30)
    ]


def run_bench(
    cycles: int = 25, seed: int = 0, grid=None, other: bool = True, overrides: dict | None = None
) -> dict:
    rows = [
        run_row(nb, ob, n, s, cycles=cycles, seed=seed, other=other, overrides=overrides)
        for nb, ob, n, s in (grid or default_grid())
    ]
    return {"rows": rows}


def bench_json(result: dict, cycles: int, seed: int) -> dict:
    """``{"bench": "planner", "machine", "commit", "cycles", "seed", "rows": [...]}`` from
    ``run_bench``'s result and the settings it ran with."""
    from protocol.provenance import provenance

    return {"bench": "planner", **provenance(), "cycles": cycles, "seed": seed, **result}


def format_table(result: dict) -> str:
    head = (
        f"{'nb':>3} {'obs':>3} {'n':>2} {'safety':>7} {'vars':>4} {'rows':>4} {'it':>3} "
        f"{'feedback p50/p95/max':>22} {'cpu50':>5} {'prep p50/p95':>13} {'pred':>5} "
        f"{'contr':>5} "
        f"{'build':>5} {'solve p50/p95':>13} {'daqp p50':>8} {'ratio':>5}  fallbacks"
    )
    lines = [head, "-" * len(head)]
    for r in result["rows"]:
        f, pr, s = r["feedback_ms"], r["preparation_ms"], r["solve_ms"]
        fb = ",".join(f"{k}:{v}" for k, v in sorted(r["fallbacks"].items()))
        lines.append(
            f"{r['neighbours']:>3} {r['obstacles']:>3} {r['order']:>2} {r['safety']:>7} "
            f"{r['variables']:>4} {r['constraints']:>4} {r['iterations']:>3} "
            f"{f['p50']:>6.2f}/{f['p95']:>6.2f}/{f['max']:>6.2f}  "
            f"{r['feedback_cpu_ms']['p50']:>5.2f} "
            f"{pr['p50']:>5.2f}/{pr['p95']:>6.2f} {r['prediction_ms']['p50']:>5.2f} "
            f"{r['contraction_ms']['p50']:>5.2f} {r['build_ms']['p50']:>5.2f} "
            f"{s['p50']:>5.2f}/{s['p95']:>6.2f} "
            f"{(r['other_solve_ms']['p50'] or float('nan')):>8.3f} "
            f"{(r['solve_ratio_piqp_over_other'] or float('nan')):>5.1f}  {fb}"
        )
    return "\n".join(lines)
