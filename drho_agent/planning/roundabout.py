"""Roundabouts: a fleet-wide way round a place where several robots would meet (pure numpy).

The neighbour contraction settles conflicts pair by pair and late, a second or two ahead; a
crowd heading for one place (a circle swap, a crossing) then presses on that place from all
sides, each robot held by the rows of the ones in front of it, and the crowd winds itself into a
slow ring around it. This is a tie-breaker in the end cost, made early: when at least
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

import numpy as np


def meeting_points(
    p, u, speed_mps: float, radius_m: float, p_nb, v_nb, radius_nb, horizon_s: float, clear_m: float
) -> np.ndarray:
    """Where this robot (at ``p``, running straight along unit ``u`` at ``speed_mps``) and each
    neighbour (rows of ``p_nb``, ``v_nb``: N x 2 m and m/s at the same time, constant velocity;
    ``radius_nb``: N radii or one) come within ``radius_m + radius_j + clear_m`` of each other
    within ``(0, horizon_s]``: the midpoint of the two at their closest approach, one row per
    such neighbour (k x 2)."""
    p = np.asarray(p, float).reshape(2)
    v_own = np.asarray(u, float).reshape(2) * speed_mps
    P = np.asarray(p_nb, float).reshape(-1, 2)
    V = np.asarray(v_nb, float).reshape(-1, 2)
    R = np.broadcast_to(np.asarray(radius_nb, float), (len(P),))
    dp, dv = P - p, V - v_own
    q = np.einsum("ij,ij->i", dv, dv)
    moving = q >= 1e-12  # no relative motion: they neither meet nor part
    tc = np.where(moving, -np.einsum("ij,ij->i", dp, dv) / np.where(moving, q, 1.0), 0.0)
    closing = moving & (tc > 0.0)  # else already parting
    # A meeting beyond the horizon is judged by where they are at its end (still closing).
    tc = np.minimum(tc, horizon_s)[:, None]
    apart = np.linalg.norm(dp + dv * tc, axis=1)
    hit = closing & (apart < radius_m + R + clear_m)
    return 0.5 * (p + v_own * tc[hit] + P[hit] + V[hit] * tc[hit])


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


def roundabout_direction(
    p,
    target,
    speed_mps: float,
    radius_m: float,
    p_nb,
    v_nb,
    radius_nb,
    horizon_s: float,
    clear_m: float,
    gap_m: float,
    min_conflicts: int,
) -> np.ndarray | None:
    """The direction to head in now (unit), or None to head straight for ``target``: the
    tangent of ``tangent_direction`` around the mean meeting point when at least
    ``min_conflicts`` neighbours (``p_nb, v_nb, radius_nb`` as for ``meeting_points``) would
    meet this robot there, on a ring (``ring_radius_m``) for them and this robot."""
    p = np.asarray(p, float).reshape(2)
    d = np.asarray(target, float).reshape(2) - p
    dist = float(np.hypot(*d))
    if dist < 1e-9:
        return None
    pts = meeting_points(
        p, d / dist, speed_mps, radius_m, p_nb, v_nb, radius_nb, horizon_s, clear_m
    )
    if len(pts) < max(1, min_conflicts):
        return None
    ring = ring_radius_m(len(pts) + 1, radius_m, gap_m)
    return tangent_direction(p, target, pts.mean(axis=0), ring)
