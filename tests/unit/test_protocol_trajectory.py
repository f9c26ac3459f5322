"""The shared B-spline evaluator against scipy's BSpline as an oracle (issue 2 §2)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import BSpline

import protocol as P
from protocol.trajectory import basis_matrix, collocation


@pytest.mark.parametrize("degree", [1, 2, 3, 4, 5, 6])
def test_evaluate_matches_scipy_for_every_derivative(degree):
    rng = np.random.default_rng(degree)
    m = degree + 5
    ctrl = rng.normal(size=(m, 2))
    traj = P.Trajectory(stamp=0.0, t0=2.5, dt_knot=0.7, degree=degree, ctrl=ctrl)
    knots = traj.t0 + (np.arange(m + degree + 1) - degree) * traj.dt_knot
    oracle = BSpline(knots, ctrl, degree)
    t = np.linspace(traj.t0, traj.t_end, 97)
    t[-1] -= 1e-12  # scipy evaluates the closed end of the last interval the same way
    for r in range(degree + 1):
        want = oracle.derivative(r)(t) if r else oracle(t)
        np.testing.assert_allclose(P.evaluate(traj, t, r), want, atol=1e-9, rtol=1e-9)
    np.testing.assert_array_equal(P.evaluate(traj, t, degree + 1), np.zeros((t.size, 2)))


def test_scalar_time_gives_a_2_vector_and_clamps_outside_the_span():
    traj = P.Trajectory(
        stamp=0.0, t0=0.0, dt_knot=1.0, degree=3, ctrl=np.c_[np.arange(6.0), np.zeros(6)]
    )
    assert P.evaluate(traj, 1.0).shape == (2,)
    np.testing.assert_allclose(P.evaluate(traj, -5.0), P.evaluate(traj, 0.0))
    np.testing.assert_allclose(P.evaluate(traj, 99.0), P.evaluate(traj, traj.t_end))


def test_collinear_equally_spaced_control_points_give_constant_velocity():
    # A uniform B-spline reproduces linear functions: x(t) = t for ctrl_i = i - (d-1)/2 ...
    d = 3
    ctrl = np.c_[np.arange(8.0), 2 * np.arange(8.0)]
    traj = P.Trajectory(stamp=0.0, t0=0.0, dt_knot=0.5, degree=d, ctrl=ctrl)
    v = P.evaluate(traj, np.linspace(0, traj.t_end, 20), 1)
    np.testing.assert_allclose(v, np.tile([2.0, 4.0], (20, 1)), atol=1e-12)


@pytest.mark.parametrize("degree", [1, 2, 3, 5])
def test_basis_rows_are_a_partition_of_unity(degree):
    m = basis_matrix(degree)
    u = np.linspace(0, 1, 11)
    powers = u[:, None] ** np.arange(degree + 1)[None, :]
    np.testing.assert_allclose((powers @ m).sum(axis=1), 1.0, atol=1e-12)
    assert ((powers @ m) >= -1e-12).all()


def test_collocation_rejects_too_few_control_points():
    with pytest.raises(P.ProtocolError):
        collocation([0.0], 0.0, 1.0, 3, 3)


@pytest.mark.parametrize("degree", [1, 3, 5, 6])
def test_collocation_powers_are_the_plain_formula(degree):
    """Each row is i!/(i-r)! u^(i-r) @ M, placed at the segment's control points, bit for bit."""
    from math import factorial

    rng = np.random.default_rng(degree)
    m, dt, t0 = degree + 4, 0.7, 1.5
    t = t0 + rng.uniform(-0.5, (m - degree) * dt + 0.5, 50)
    for r in range(degree + 2):
        s = np.clip((t - t0) / dt, 0.0, m - degree)
        j = np.minimum(np.floor(s).astype(int), m - degree - 1)
        u = s - j
        pw = np.zeros((t.size, degree + 1))
        for i in range(r, degree + 1):
            pw[:, i] = factorial(i) / factorial(i - r) * u ** (i - r)
        rows = pw @ basis_matrix(degree) / dt**r
        ref = np.zeros((t.size, m))
        for k in range(t.size):
            ref[k, j[k] : j[k] + degree + 1] = rows[k]
        assert np.array_equal(collocation(t, t0, dt, m, degree, r), ref)
