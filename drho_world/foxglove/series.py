"""The time series a user plots without set-up: their values from drho messages, and the JSON
Schemas of the two per-robot series topics (pure: no I/O, no threads).

``/robot/<name>/motion`` (from ``world/truth``): speed (m/s), clearance to the nearest robot and
to the nearest obstacle (surface to surface, m; negative = overlap), whether the robot is at its
final goal. ``/robot/<name>/planner`` (from ``robot/<name>/diag``): feedback latency, QP solve
time and phase durations (ms of wall time), the QP outcome, and the fallbacks used so far.
"""

from __future__ import annotations

import math

import numpy as np

from protocol import geometry

# Fallbacks that count as one: what `drho-world inspect` counts (yield and hold are by design).
NOT_FALLBACKS = ("none", "yield", "hold")


def _num(desc: str) -> dict:
    return {"type": ["number", "null"], "description": desc}


MOTION_SCHEMA = {
    "title": "drho.RobotMotion",
    "type": "object",
    "properties": {
        "stamp_s": {"type": "number", "description": "sim time, s"},
        "robot": {"type": "string"},
        "speed_mps": _num("speed, m/s (truth)"),
        "clearance_robot_m": _num("gap to the nearest other robot, m (null: no other)"),
        "clearance_obstacle_m": _num("gap to the nearest map obstacle, m (null: none)"),
        "reached": {"type": "boolean", "description": "at its final goal (truth)"},
    },
}

PLANNER_SCHEMA = {
    "title": "drho.PlannerCycle",
    "type": "object",
    "properties": {
        "stamp_s": {"type": "number", "description": "sim time of the cycle, s"},
        "robot": {"type": "string"},
        "latency_ms": _num("new odometry received -> trajectory published, ms wall"),
        "solve_ms": _num("QP solve time, ms wall"),
        "feedback_ms": _num("feedback phase, ms wall"),
        "preparation_ms": _num("last preparation phase, ms wall"),
        "qp_status": {"type": "integer", "description": "solver status (1 solved, 0 no QP)"},
        "iterations": {"type": "integer", "description": "QP iterations"},
        "fallback": {"type": "string", "description": "fallback used this cycle"},
        "fallbacks": {"type": "integer", "description": "fallbacks used so far (as inspect)"},
        "tracks": {"type": "integer", "description": "neighbour tracks"},
        "obstacles": {"type": "integer", "description": "obstacles in the local map"},
    },
}


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def obstacle_shapes(obstacles) -> list:
    """The geometry of each complete map ``Obstacle`` record (built once per map)."""
    return [geometry.from_message(ob) for ob in obstacles if geometry.is_complete(ob)]


def clearances(p: np.ndarray, radius: np.ndarray, shapes: list) -> tuple[np.ndarray, np.ndarray]:
    """Per robot, the gap (m) to the nearest other robot and to the nearest obstacle.

    ``p`` (n, 2) positions, ``radius`` (n,) collision radii (m; NaN: unknown, its gaps are NaN),
    ``shapes`` the map's obstacles (``obstacle_shapes``). A robot with no other robot (or no
    obstacle) gets +inf. Same definition as inspect's ``min_clearance_m`` (its minimum over
    robots and time).
    """
    p = np.asarray(p, float).reshape(-1, 2)
    r = np.asarray(radius, float).reshape(-1)
    n = len(p)
    to_robot = np.full(n, np.inf)
    if n >= 2:
        gap = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1) - (r[:, None] + r[None, :])
        np.fill_diagonal(gap, np.inf)
        to_robot = np.min(gap, axis=1)
    to_obstacle = np.full(n, np.inf)
    for shape in shapes:
        to_obstacle = np.minimum(to_obstacle, geometry.signed_distance_many(shape, p) - r)
    return to_robot, to_obstacle


def motion_sample(
    stamp_s: float,
    name: str,
    v: np.ndarray,
    to_robot_m: float,
    to_obstacle_m: float,
    reached: bool,
) -> dict:
    """One ``/robot/<name>/motion`` message (JSON-able)."""
    return {
        "stamp_s": float(stamp_s),
        "robot": name,
        "speed_mps": _finite(float(np.hypot(*np.asarray(v, float)))),
        "clearance_robot_m": _finite(to_robot_m),
        "clearance_obstacle_m": _finite(to_obstacle_m),
        "reached": bool(reached),
    }


def planner_sample(name: str, diag, fallbacks: int) -> dict:
    """One ``/robot/<name>/planner`` message (JSON-able) from a ``Diag``; ``fallbacks`` is the
    running count including this cycle."""
    return {
        "stamp_s": float(diag.stamp),
        "robot": name,
        "latency_ms": _finite(diag.latency_ms),
        "solve_ms": _finite(diag.solve_ms),
        "feedback_ms": _finite(diag.feedback_ms),
        "preparation_ms": _finite(diag.preparation_ms),
        "qp_status": int(diag.qp_status),
        "iterations": int(diag.iterations),
        "fallback": str(diag.fallback),
        "fallbacks": int(fallbacks),
        "tracks": int(diag.tracks),
        "obstacles": int(diag.obstacles),
    }


def is_fallback(fallback: str) -> bool:
    return fallback not in NOT_FALLBACKS
