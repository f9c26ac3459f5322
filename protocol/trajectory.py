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


def _power_row(u: np.ndarray, degree: int, derivative: int) -> np.ndarray:
    """Rows ``d^r/du^r [1, u, ..., u^d]`` for each ``u`` (shape len(u) x (d+1))."""
    out = np.zeros((u.size, degree + 1))
    for i in range(derivative, degree + 1):
        coef = factorial(i) / factorial(i - derivative)
        out[:, i] = coef * u ** (i - derivative)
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
    s = np.clip(s, 0.0, float(n_seg))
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
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    j, u = segment_and_u(t, t0_s, dt_knot_s, n_ctrl, degree)
    rows = _power_row(u, degree, derivative) @ basis_matrix(degree)
    rows /= dt_knot_s**derivative
    out = np.zeros((t.size, n_ctrl))
    idx = j[:, None] + np.arange(degree + 1)[None, :]
    np.put_along_axis(out, idx, rows, axis=1)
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
