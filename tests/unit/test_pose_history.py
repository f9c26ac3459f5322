"""PoseHistory: odometry samples -> poses at arbitrary times."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_agent.perception.pose_history import PoseHistory, PoseHistoryError


def _filled(times, xy_of_t, yaw_of_t, **kw) -> PoseHistory:
    h = PoseHistory(**kw)
    for t in times:
        h.add(t, xy_of_t(t), yaw_of_t(t))
    return h


def test_linear_interpolation_between_samples():
    h = _filled([0.0, 1.0], lambda t: (2.0 * t, -t), lambda t: 0.5 * t)
    xy, yaw = h.at(np.array([0.25, 0.5, 0.75]))
    np.testing.assert_allclose(xy, [[0.5, -0.25], [1.0, -0.5], [1.5, -0.75]])
    np.testing.assert_allclose(yaw, [0.125, 0.25, 0.375])


def test_yaw_takes_the_short_way_across_pi():
    h = PoseHistory()
    h.add(0.0, (0, 0), math.pi - 0.1)
    h.add(1.0, (0, 0), -math.pi + 0.1)  # +0.2 rad through +-pi, not -2pi + 0.2
    _, yaw = h.at(np.array([0.5]))
    assert abs(abs(yaw[0]) - math.pi) < 1e-9
    _, yaw = h.at(np.array([0.25]))
    assert yaw[0] == pytest.approx(math.pi - 0.05)


def test_out_of_order_and_duplicates_match_in_order():
    times = np.linspace(0.0, 2.0, 21)
    rng = np.random.default_rng(1)
    shuffled = list(rng.permutation(times))
    a = _filled(times, lambda t: (math.sin(t), t * t), lambda t: 0.3 * t)
    b = _filled(shuffled + shuffled[:5], lambda t: (math.sin(t), t * t), lambda t: 0.3 * t)
    assert len(b) == len(a)
    q = np.linspace(0.0, 2.0, 57)
    np.testing.assert_allclose(a.at(q)[0], b.at(q)[0])
    np.testing.assert_allclose(a.at(q)[1], b.at(q)[1])


def test_repeated_time_replaces_the_pose():
    h = PoseHistory()
    h.add(1.0, (0, 0), 0.0)
    h.add(1.0, (3, 4), 0.5)
    assert len(h) == 1
    xy, yaw = h.at([1.0])
    np.testing.assert_allclose(xy[0], [3, 4])
    assert yaw[0] == pytest.approx(0.5)


def test_extrapolates_a_little_then_holds():
    h = _filled([0.0, 1.0], lambda t: (t, 0.0), lambda t: 0.0, extrapolate_s=0.1)
    xy, _ = h.at([1.05, 1.5, -0.5])
    np.testing.assert_allclose(xy[:, 0], [1.05, 1.1, -0.1])
    clamp = _filled([0.0, 1.0], lambda t: (t, 0.0), lambda t: 0.0, extrapolate_s=0.0)
    np.testing.assert_allclose(clamp.at([1.5, -0.5])[0][:, 0], [1.0, 0.0])


def test_horizon_drops_old_samples():
    h = _filled(np.arange(0.0, 10.0, 0.5), lambda t: (t, 0.0), lambda t: 0.0, horizon_s=2.0)
    lo, hi = h.span_s
    assert hi == pytest.approx(9.5)
    assert lo >= 7.5 - 1e-9
    h.add(1.0, (99, 99), 0.0)  # older than anything kept: ignored
    assert h.span_s[0] >= 7.5 - 1e-9


def test_copy_is_independent():
    h = _filled([0.0, 1.0], lambda t: (t, 0.0), lambda t: 0.0)
    c = h.copy()
    h.add(2.0, (10.0, 0.0), 0.0)
    assert len(c) == 2
    assert c.at([2.0])[0][0, 0] == pytest.approx(1.1)  # its own extrapolation, not h's sample


def test_bad_input():
    h = PoseHistory()
    with pytest.raises(PoseHistoryError):
        h.at([0.0])
    with pytest.raises(PoseHistoryError):
        h.add(0.0, (float("nan"), 0.0), 0.0)
    with pytest.raises(PoseHistoryError):
        h.add(float("inf"), (0.0, 0.0), 0.0)
