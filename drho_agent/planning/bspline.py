"""QP-side algebra of the planner's uniform B-splines (paper §Trajectory generation).

The planner's trajectory per axis is a uniform B-spline of degree ``d`` with ``n_seg`` segments of
``dt_s`` each and ``m = n_seg + d`` control points, valid on ``[t0, t0 + n_seg*dt_s]`` (the knot
convention of ``protocol.trajectory``). Every map here is linear in the control points of one axis
(``m``); the QP applies it to both axes. Sample maps come from ``protocol.trajectory.collocation``
so planner and tracker agree on what a trajectory means; this module adds what only the QP needs:

- ``gram``: ``integral ||x^(r)(t)||^2 dt`` over the horizon as ``P^T G_r P`` in closed form;
- ``diff_matrix``: the control points of the r-th derivative spline (degree ``d - r``), the
  basis of the convex-hull limits (``safety="hull"``);
- ``segment_ctrl``: which control points shape which segment.

Everything that depends only on the structure ``(degree, n_seg, dt_s)`` is cached.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from math import comb, factorial

import numpy as np

from protocol.trajectory import basis_matrix, collocation


@dataclass(frozen=True)
class SplineSpec:
    """Structure of one planned spline: ``degree``, ``n_seg`` segments of ``dt_s`` seconds."""

    degree: int
    n_seg: int
    dt_s: float

    @property
    def n_ctrl(self) -> int:
        return self.n_seg + self.degree

    @property
    def horizon_s(self) -> float:
        return self.n_seg * self.dt_s

    def knot_times(self) -> np.ndarray:
        """Segment boundaries relative to t0, s (``n_seg + 1`` values)."""
        return np.arange(self.n_seg + 1) * self.dt_s


def sample_matrix(spec: SplineSpec, t_rel_s: np.ndarray, derivative: int = 0) -> np.ndarray:
    """``(len(t) x m)`` map ctrl -> r-th derivative at times ``t_rel_s`` (s after t0; clamped)."""
    if derivative > spec.degree:
        return np.zeros((np.size(t_rel_s), spec.n_ctrl))
    return collocation(t_rel_s, 0.0, spec.dt_s, spec.n_ctrl, spec.degree, derivative)


def _power_gram(degree: int, r: int) -> np.ndarray:
    """``H[i, j] = integral_0^1 (d^r u^i/du^r)(d^r u^j/du^r) du`` of the monomials."""
    h = np.zeros((degree + 1, degree + 1))
    for i in range(r, degree + 1):
        ci = factorial(i) / factorial(i - r)
        for j in range(r, degree + 1):
            cj = factorial(j) / factorial(j - r)
            h[i, j] = ci * cj / (i + j - 2 * r + 1)
    return h


@lru_cache(maxsize=64)
def gram(spec: SplineSpec, r: int) -> np.ndarray:
    """``G`` (m x m) with ``integral_{t0}^{t0+T} (x^(r))^2 dt = P^T G P`` for one axis.

    Per segment ``x(t) = [1 u .. u^d] M P_j`` with ``u = (t - t_j)/dt``; ``d/dt = (1/dt) d/du`` and
    ``dt = dt du`` give the factor ``dt^(1 - 2r)``.
    """
    d, dt = spec.degree, spec.dt_s
    out = np.zeros((spec.n_ctrl, spec.n_ctrl))
    if r > d:
        out.setflags(write=False)
        return out
    m = basis_matrix(d)
    seg = m.T @ _power_gram(d, r) @ m * dt ** (1 - 2 * r)
    for j in range(spec.n_seg):
        out[j : j + d + 1, j : j + d + 1] += seg
    out = 0.5 * (out + out.T)
    out.setflags(write=False)
    return out


@lru_cache(maxsize=64)
def diff_matrix(spec: SplineSpec, r: int) -> np.ndarray:
    """``D_r`` ((m - r) x m): control points of the r-th derivative spline, ``Q = D_r P``.

    For uniform knots the derivative of a degree-d B-spline is a degree-(d-1) B-spline with
    control points ``(P_{i+1} - P_i)/dt``; apply that r times.
    """
    out = np.eye(spec.n_ctrl)
    for _ in range(r):
        out = (out[1:] - out[:-1]) / spec.dt_s
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def bezier_matrix(degree: int) -> np.ndarray:
    """``C`` ((d+1) x (d+1)): a segment's B-spline control points -> its Bezier control points.

    Both bases expressed in powers of u: ``x(u) = U M_bspline P = U M_bernstein Q``, so
    ``Q = M_bernstein^-1 M_bspline P``. The Bezier points hug the segment much more tightly than
    the B-spline points (which are shared with ``d`` neighbouring segments), and their convex hull
    still contains the segment; the first and last are the segment's end points.
    """
    d = int(degree)
    mb = np.zeros((d + 1, d + 1))  # rows: powers of u; columns: Bernstein polynomials
    for i in range(d + 1):
        for k in range(i, d + 1):
            mb[k, i] = comb(d, i) * comb(d - i, k - i) * (-1) ** (k - i)
    out = np.linalg.solve(mb, basis_matrix(d))
    out.setflags(write=False)
    return out


def segment_ctrl(spec: SplineSpec, j: int) -> range:
    """Control-point indices that shape segment ``j``."""
    return range(j, j + spec.degree + 1)


def ctrl_segments(spec: SplineSpec, i: int) -> range:
    """Segments that control point ``i`` shapes."""
    return range(max(0, i - spec.degree), min(i, spec.n_seg - 1) + 1)


def segment_of(spec: SplineSpec, t_rel_s: np.ndarray) -> np.ndarray:
    """Segment index of each time (s after t0), clamped into ``0..n_seg-1``."""
    s = np.floor(np.asarray(t_rel_s, float) / spec.dt_s).astype(int)
    return np.minimum(np.maximum(s, 0), spec.n_seg - 1)  # np.clip, without its wrapper
