"""Uniform B-spline evaluation shared by the world's tracking controller and the agent's planner.

A trajectory of degree ``d`` with ``m`` control points ``P_0..P_{m-1}`` has knots
``t0 + (i - d)*dt`` for ``i = 0..m+d``; it is valid on ``[t0, t0 + (m - d)*dt]``. On segment ``j``
(``0 <= j < m - d``) with local parameter ``u = (t - t0)/dt - j`` in ``[0, 1)``:

    x(t) = [1, u, ..., u^d] @ M_d @ P[j : j + d + 1]

``M_d`` is the uniform B-spline basis matrix. ``collocation`` returns the linear map from control
points to samples (the planner's QP uses it); ``evaluate`` applies it. Outside the valid span the
time is clamped to it: a finished plan holds its end point (derivatives taken at the clamped time).
"""

from __future__ import annotations

from functools import lru_cache
from math import comb, factorial

import numpy as np

from protocol.errors import ProtocolError


@lru_cache(maxsize=32)
def basis_matrix(degree: int) -> np.ndarray:
    """Uniform B-spline basis matrix ``M`` ((d+1) x (d+1)), rows = powers of ``u``.

    Closed form (Qin 2000), with C the binomial coefficient:

    ``M[i, j] = C(d, i)/d! * sum_{s=j}^{d} (-1)^(s-j) C(d+1, s-j) (d-s)^(d-i)``.
    """
    d = int(degree)
    if d < 0:
        raise ProtocolError(f"degree: expected >= 0, got {d}", "degree")
    m = np.zeros((d + 1, d + 1))
    for i in range(d + 1):
        for j in range(d + 1):
            acc = 0
            for s in range(j, d + 1):
                acc += (-1) ** (s - j) * comb(d + 1, s - j) * (d - s) ** (d - i)
            m[i, j] = comb(d, i) * acc / factorial(d)
    m.setflags(write=False)
    return m


@lru_cache(maxsize=64)
def _power_coefs(degree: int, derivative: int) -> np.ndarray:
    """``i!/(i-r)!`` for the powers ``i = r..d`` that survive the r-th derivative."""
    out = np.array(
        [factorial(i) / factorial(i - derivative) for i in range(derivative, degree + 1)], float
    )
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _high_exponents(n: int) -> np.ndarray:
    out = np.arange(3.0, n)
    out.setflags(write=False)
    return out


def _power_row(u: np.ndarray, degree: int, derivative: int) -> np.ndarray:
    """Rows ``d^r/du^r [1, u, ..., u^d]`` for each ``u`` (shape len(u) x (d+1)).

    Entry ``i`` is ``i!/(i-r)! * u**(i-r)`` with numpy's arithmetic for ``u ** k``: 1, ``u``,
    ``u*u`` (its square fast path) for k = 0, 1, 2 and ``pow`` from k = 3 on, all columns at once.
    """
    out = np.zeros((u.size, degree + 1))
    n = degree + 1 - derivative
    if n <= 0:
        return out
    pw = np.empty((u.size, n))
    pw[:, 0] = 1.0
    if n > 1:
        pw[:, 1] = u
    if n > 2:
        np.multiply(u, u, out=pw[:, 2])
    if n > 3:
        np.power(u[:, None], _high_exponents(n), out=pw[:, 3:])
    np.multiply(pw, _power_coefs(degree, derivative), out=out[:, derivative:])
    return out


@lru_cache(maxsize=64)
def _band(degree: int) -> np.ndarray:
    """Column offsets ``0..d`` of a segment's control points."""
    out = np.arange(degree + 1)
    out.setflags(write=False)
    return out


def segment_and_u(
    t_s: np.ndarray, t0_s: float, dt_knot_s: float, n_ctrl: int, degree: int
) -> tuple[np.ndarray, np.ndarray]:
    """Segment index and local parameter for each time, clamped into the valid span."""
    n_seg = n_ctrl - degree
    if n_seg < 1:
        raise ProtocolError(
            f"ctrl: a degree-{degree} spline needs at least {degree + 1} control points, "
            f"got {n_ctrl}",
            "ctrl",
        )
    s = (np.asarray(t_s, dtype=float) - t0_s) / dt_knot_s
    s = np.minimum(np.maximum(s, 0.0), float(n_seg))  # np.clip, without its wrapper
    j = np.minimum(np.floor(s).astype(int), n_seg - 1)
    return j, s - j


def collocation(
    t_s: np.ndarray | float,
    t0_s: float,
    dt_knot_s: float,
    n_ctrl: int,
    degree: int,
    derivative: int = 0,
) -> np.ndarray:
    """Matrix ``B`` (len(t) x n_ctrl) with ``B @ ctrl`` = the ``derivative``-th derivative at t.

    Units: times in s; the result maps m to m/s^derivative.
    """
    t = np.asarray(t_s, dtype=float).reshape(-1)
    j, u = segment_and_u(t, t0_s, dt_knot_s, n_ctrl, degree)
    rows = _power_row(u, degree, derivative) @ basis_matrix(degree)
    if derivative:
        rows /= dt_knot_s**derivative
    out = np.zeros((t.size, n_ctrl))
    out[np.arange(t.size)[:, None], j[:, None] + _band(degree)] = rows
    return out


def evaluate(traj, t_s, derivative: int = 0) -> np.ndarray:
    """Evaluate a ``Trajectory`` at time(s) ``t_s`` (s).

    Returns shape (2,) for a scalar time, (len(t), 2) for an array. ``derivative`` 0 = position (m),
    1 = velocity (m/s), 2 = acceleration (m/s^2), ... (zero above the degree).
    """
    ctrl = np.asarray(traj.ctrl, dtype=float)
    scalar = np.ndim(t_s) == 0
    if derivative > traj.degree:
        out = np.zeros((np.size(t_s), ctrl.shape[1]))
    else:
        b = collocation(t_s, traj.t0, traj.dt_knot, len(ctrl), traj.degree, derivative)
        out = b @ ctrl
    return out[0] if scalar else out
