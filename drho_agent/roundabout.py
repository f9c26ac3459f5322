"""Roundabouts: a fleet-wide way round a place where several robots would meet (pure numpy).

The neighbour contraction settles conflicts pair by pair and late, a second or two ahead; a
crowd heading for one place (a circle swap, a crossing) then presses on that place from all
sides, each robot held by the rows of the ones in front of it, and the crowd winds itself into a
slow ring around it. This is issue #6's tie-breaker in the end cost, made early: when at least
``min_conflicts`` neighbours would come within ``clear_m`` of this robot's straight run to its
target within ``horizon_s``, the mean of those meeting points (the conflict centre) is kept on
the robot's right, on a ring that has room for everyone who meets there, and the plan is pulled
along the tangent to that ring. Every robot applies the same rule to the same anonymous states,
so all circle the centre the same way, clockwise: the contraction's tilt says the same (veer
left, pass on the right), so the two conventions never pull against each other.

The rule needs only what the fleet already shares: each neighbour's position, velocity and
size. It is not in the paper, whose experiments have no crowd of this kind.

Units: m, s, m/s.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np


def meeting_points(p, u, speed_mps: float, radius_m: float,
                   neighbours: Iterable[tuple[np.ndarray, np.ndarray, float]],
                   horizon_s: float, clear_m: float) -> np.ndarray:
    """Where this robot (at ``p``, running straight along unit ``u`` at ``speed_mps``) and each
    neighbour ``(p_j, v_j, radius_j)`` (at constant velocity, all at the same time) come within
    ``radius_m + radius_j + clear_m`` of each other within ``(0, horizon_s]``: the midpoint of
    the two at their closest approach, one row per such neighbour (k x 2)."""
    p = np.asarray(p, float).reshape(2)
    v_own = np.asarray(u, float).reshape(2) * speed_mps
    out = []
    for pj, vj, rj in neighbours:
        pj = np.asarray(pj, float).reshape(2)
        vj = np.asarray(vj, float).reshape(2)
        dp, dv = pj - p, vj - v_own
        q = float(dv @ dv)
        if q < 1e-12:
            continue  # no relative motion: they neither meet nor part
        tc = -float(dp @ dv) / q
        if tc <= 0.0:
            continue  # already parting
        # A meeting beyond the horizon is judged by where they are at its end (still closing).
        tc = min(tc, horizon_s)
        if float(np.hypot(*(dp + dv * tc))) < radius_m + rj + clear_m:
            out.append(0.5 * (p + v_own * tc + pj + vj * tc))
    return np.asarray(out, float).reshape(-1, 2)


def ring_radius_m(n_robots: int, radius_m: float, gap_m: float) -> float:
    """A ring around the conflict centre with room for ``n_robots`` discs of ``radius_m``
    side by side, ``gap_m`` apart; at least the robot's radius plus half the gap."""
    return max(n_robots * (2.0 * radius_m + gap_m) / (2.0 * math.pi), radius_m + 0.5 * gap_m)


def tangent_direction(p, target, centre, ring_m: float) -> np.ndarray | None:
    """The unit direction that keeps ``centre`` on the robot's right on a ring of ``ring_m``
    around it: the clockwise tangent from ``p`` outside the ring, the clockwise tangential
    direction inside it. None when the straight run from ``p`` to ``target`` does not pass
    within ``ring_m`` of ``centre`` ahead of the robot (nothing to go round)."""
    p = np.asarray(p, float).reshape(2)
    rel = p - np.asarray(centre, float).reshape(2)
    d = np.asarray(target, float).reshape(2) - p
    dist = float(np.hypot(*d))
    if dist < 1e-9:
        return None
    u = d / dist
    along = float(-(rel @ u))  # how far ahead, along the run, the centre's foot lies
    if along <= 0.0 or float(np.hypot(*(rel + min(along, dist) * u))) >= ring_m:
        return None
    r = float(np.hypot(*rel))
    if r <= ring_m:
        if r < 1e-9:
            return None  # on the centre itself: no side to choose
        w = rel / r
        return np.array([w[1], -w[0]])  # clockwise about the centre
    a = math.asin(ring_m / r)  # turn the line to the centre left by the tangent angle
    w = -rel / r
    c, s = math.cos(a), math.sin(a)
    return np.array([c * w[0] - s * w[1], s * w[0] + c * w[1]])


def roundabout_direction(p, target, speed_mps: float, radius_m: float,
                         neighbours: Iterable[tuple[np.ndarray, np.ndarray, float]],
                         horizon_s: float, clear_m: float, gap_m: float,
                         min_conflicts: int) -> np.ndarray | None:
    """The direction to head in now (unit), or None to head straight for ``target``: the
    tangent of ``tangent_direction`` around the mean meeting point when at least
    ``min_conflicts`` neighbours would meet this robot there (``meeting_points``), on a ring
    (``ring_radius_m``) for them and this robot."""
    p = np.asarray(p, float).reshape(2)
    d = np.asarray(target, float).reshape(2) - p
    dist = float(np.hypot(*d))
    if dist < 1e-9:
        return None
    pts = meeting_points(p, d / dist, speed_mps, radius_m, neighbours, horizon_s, clear_m)
    if len(pts) < max(1, min_conflicts):
        return None
    ring = ring_radius_m(len(pts) + 1, radius_m, gap_m)
    return tangent_direction(p, target, pts.mean(axis=0), ring)
