"""QP-side B-spline algebra: closed-form cost matrices, derivative and Bezier control points."""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.planning.bspline import (
    SplineSpec,
    bezier_matrix,
    ctrl_segments,
    diff_matrix,
    gram,
    sample_matrix,
    segment_ctrl,
    segment_of,
)
from protocol.trajectory import collocation

SPECS = [SplineSpec(3, 4, 1.0), SplineSpec(5, 4, 1.0), SplineSpec(3, 3, 0.5)]


@pytest.mark.parametrize("spec", SPECS)
@pytest.mark.parametrize("r", [0, 1, 2, 3])
def test_gram_equals_numeric_integral(spec, r):
    rng = np.random.default_rng(r)
    ctrl = rng.normal(size=spec.n_ctrl)
    t = np.linspace(0.0, spec.horizon_s, 20001)
    vals = sample_matrix(spec, t, r) @ ctrl
    numeric = np.trapezoid(vals**2, t)
    closed = ctrl @ gram(spec, r) @ ctrl
    assert closed == pytest.approx(numeric, rel=1e-4, abs=1e-8)
    g = gram(spec, r)
    assert np.allclose(g, g.T)
    assert np.linalg.eigvalsh(g).min() > -1e-9


@pytest.mark.parametrize("spec", SPECS)
@pytest.mark.parametrize("r", [1, 2, 3])
def test_diff_matrix_gives_the_derivative_spline(spec, r):
    rng = np.random.default_rng(10 + r)
    ctrl = rng.normal(size=spec.n_ctrl)
    q = diff_matrix(spec, r) @ ctrl
    t = np.linspace(0.0, spec.horizon_s - 1e-9, 97)
    direct = collocation(t, 0.0, spec.dt_s, spec.n_ctrl, spec.degree, r) @ ctrl
    via_q = collocation(t, 0.0, spec.dt_s, len(q), spec.degree - r, 0) @ q
    assert np.allclose(direct, via_q, atol=1e-9)
    # Convex-hull property on the derivative: samples within [min q, max q].
    assert direct.max() <= q.max() + 1e-9 and direct.min() >= q.min() - 1e-9


@pytest.mark.parametrize("degree", [2, 3, 5])
def test_bezier_points_reproduce_each_segment(degree):
    spec = SplineSpec(degree, 3, 1.0)
    rng = np.random.default_rng(degree)
    ctrl = rng.normal(size=(spec.n_ctrl, 2))
    C = bezier_matrix(degree)
    u = np.linspace(0.0, 1.0, 51)
    from math import comb

    bern = np.array(
        [[comb(degree, i) * x**i * (1 - x) ** (degree - i) for i in range(degree + 1)] for x in u]
    )
    for j in range(spec.n_seg):
        q = C @ ctrl[list(segment_ctrl(spec, j))]
        t = np.minimum((j + u) * spec.dt_s, spec.horizon_s - 1e-12)
        curve = sample_matrix(spec, t, 0) @ ctrl
        assert np.allclose(bern @ q, curve, atol=1e-9)
        assert np.allclose(q[0], curve[0]) and np.allclose(q[-1], curve[-1], atol=1e-9)
    # Uniform B-spline -> Bezier is a convex combination (rows >= 0 summing to 1).
    assert np.all(C >= -1e-12) and np.allclose(C.sum(axis=1), 1.0)


def test_segment_bookkeeping():
    spec = SplineSpec(3, 4, 1.0)
    assert spec.n_ctrl == 7 and spec.horizon_s == 4.0
    assert list(segment_ctrl(spec, 2)) == [2, 3, 4, 5]
    assert list(ctrl_segments(spec, 0)) == [0]
    assert list(ctrl_segments(spec, 3)) == [0, 1, 2, 3]
    assert list(ctrl_segments(spec, 6)) == [3]
    for i in range(spec.n_ctrl):
        for j in ctrl_segments(spec, i):
            assert i in segment_ctrl(spec, j)
    assert segment_of(spec, np.array([-0.1, 0.0, 0.99, 1.0, 3.5, 4.0, 9.0])).tolist() == [
        0,
        0,
        0,
        1,
        3,
        3,
        3,
    ]
