"""Neighbour prediction: constant acceleration (first sighting) and the jerk-regularised quintic."""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.tracking.prediction import (
    PredictionConfig,
    Predictor,
    fit_window,
    predict_const_accel,
)

# A known quintic per axis (m, s), gentle enough to be a robot: |v| < 1 m/s over [0, 2.5] s.
COEF = np.array(
    [[0.5, -1.0], [0.4, 0.2], [0.1, -0.15], [-0.02, 0.03], [0.004, -0.002], [-0.0006, 0.0004]]
)


def quintic(t, r=0):
    t = np.asarray(t, float)
    out = np.zeros((t.size, 2))
    for j in range(r, 6):
        c = np.prod(np.arange(j - r + 1, j + 1)) if r else 1.0
        out += np.outer(c * t ** (j - r), COEF[j])
    return out


def test_const_accel_has_the_half():
    p, v, a = np.array([1.0, 2.0]), np.array([0.5, 0.0]), np.array([0.0, 0.4])
    t = np.array([3.0, 3.5, 3.9])
    pos, vel = predict_const_accel(3.0, p, v, a, t)
    dt = (t - 3.0)[:, None]
    assert np.allclose(pos, p + v * dt + 0.5 * a * dt**2)
    assert np.allclose(vel, v + a * dt)


def test_const_accel_braking_stops_instead_of_reversing():
    p, v, a = np.zeros(2), np.array([1.0, 0.0]), np.array([-2.0, 0.0])
    pos, vel = predict_const_accel(0.0, p, v, a, np.array([0.25, 0.5, 1.0, 3.0]))
    assert np.allclose(pos[:, 0], [0.1875, 0.25, 0.25, 0.25])
    assert np.allclose(vel[1:], 0.0, atol=1e-12)


def test_const_accel_is_held_and_speed_capped():
    cfg = PredictionConfig(accel_hold_s=1.0, v_cap_mps=3.0)
    p, v, a = np.zeros(2), np.array([0.5, 0.0]), np.array([1.0, 0.0])
    pos, vel = predict_const_accel(0.0, p, v, a, np.array([1.0, 4.0]), cfg)
    assert vel[1, 0] == pytest.approx(1.05)  # cap = min(3, 1.5*0.5 + 0.3)
    assert np.all(np.linalg.norm(vel, axis=1) <= 1.05 + 1e-9)
    assert pos[1, 0] <= pos[0, 0] + 1.05 * 3.0 + 1e-9


def test_fit_recovers_a_known_quintic():
    t = np.arange(0.0, 1.5 + 1e-9, 0.04)
    fit = fit_window(t, quintic(t), quintic(t, 1), quintic(t, 2), PredictionConfig())
    assert fit is not None
    inside = np.linspace(0.0, 1.5, 31)
    assert np.max(np.abs(fit.evaluate(inside) - quintic(inside))) < 2e-3
    ahead = np.linspace(1.5, 2.3, 17)  # up to 0.8 s of extrapolation
    assert np.max(np.abs(fit.evaluate(ahead) - quintic(ahead))) < 2e-2
    assert np.max(np.abs(fit.evaluate(ahead, 1) - quintic(ahead, 1))) < 5e-2


def test_predictor_tracks_constant_acceleration():
    a = np.array([0.3, -0.2])
    v0 = np.array([0.4, 0.5])
    t = np.arange(0.0, 1.2 + 1e-9, 0.04)
    p = v0 * t[:, None] + 0.5 * a * t[:, None] ** 2
    v = v0 + a * t[:, None]
    pr = Predictor()
    pr.refit(t, p, v, np.tile(a, (len(t), 1)))
    assert pr.uses_polynomial
    ahead = 1.2 + np.linspace(0.0, 1.0, 11)  # within poly_hold_s
    pos, vel = pr.evaluate(ahead)
    truth = v0 * ahead[:, None] + 0.5 * a * ahead[:, None] ** 2
    assert np.max(np.abs(pos - truth)) < 5e-3
    assert np.max(np.abs(vel - (v0 + a * ahead[:, None]))) < 1e-2


def test_predictor_beyond_hold_continues_at_constant_velocity():
    cfg = PredictionConfig(poly_hold_s=0.5)
    t = np.arange(0.0, 1.0 + 1e-9, 0.04)
    v0 = np.array([0.3, 0.0])
    p = v0 * t[:, None]
    pr = Predictor(cfg)
    pr.refit(t, p, np.tile(v0, (len(t), 1)), np.zeros((len(t), 2)))
    pos, vel = pr.evaluate(np.array([1.5, 3.0, 5.0]))
    assert np.allclose(pos, v0 * np.array([1.5, 3.0, 5.0])[:, None], atol=1e-3)
    assert np.allclose(vel, v0, atol=1e-3)


def test_degenerate_windows_fall_back_to_constant_acceleration():
    cfg = PredictionConfig()
    one = (np.array([2.0]), np.array([[1.0, 1.0]]), np.array([[0.2, 0.0]]), np.zeros((1, 2)))
    assert fit_window(*one, cfg) is None
    # Several states at (almost) the same stamp: no time span to fit over.
    t = np.array([2.0, 2.0 + 1e-6, 2.0 + 2e-6])
    same = (t, np.ones((3, 2)), np.zeros((3, 2)), np.zeros((3, 2)))
    assert fit_window(*same, cfg) is None
    pr = Predictor(cfg)
    pr.refit(*one)
    assert not pr.uses_polynomial
    pos, _ = pr.evaluate(np.array([3.0]))
    assert np.allclose(pos, [[1.2, 1.0]])


def test_wild_window_is_speed_capped():
    # Positions that jump around (bad data): predictions stay within the speed cap.
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 1.0, 0.04)
    p = rng.normal(scale=0.5, size=(len(t), 2))
    v = np.zeros((len(t), 2))
    pr = Predictor()
    pr.refit(t, p, v, np.zeros((len(t), 2)))
    ahead = np.linspace(t[-1], t[-1] + 4.0, 41)
    pos, vel = pr.evaluate(ahead)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert np.all(steps <= 0.3 * 0.1 + 1e-9)  # cap = 1.5 * 0 + 0.3 m/s
    assert np.all(np.isfinite(pos))


def test_batched_fit_and_evaluation_match_one_by_one():
    from drho_agent.tracking.prediction import evaluate_many, fit_windows

    cfg = PredictionConfig()
    rng = np.random.default_rng(1)
    windows = []
    for n in (30, 12, 2, 38):  # one too short for a fit
        t = np.sort(rng.uniform(0.0, 1.4, n))
        windows.append(
            (t, quintic(t) + 0.01 * rng.normal(size=(n, 2)), quintic(t, 1), quintic(t, 2))
        )
    fits = fit_windows(windows, cfg)
    assert fits[2] is None
    preds = []
    for w, f in zip(windows, fits, strict=True):
        single = fit_window(*w, cfg)
        assert (single is None) == (f is None)
        if f is not None:
            assert np.allclose(f.coef, single.coef, rtol=1e-6, atol=1e-9)
        pr = Predictor(cfg)
        pr.refit(*w, fit=f)
        preds.append(pr)
    times = np.linspace(1.0, 5.0, 41)
    batched = evaluate_many(preds, times)
    for pr, row in zip(preds, batched, strict=True):
        assert np.allclose(row, pr.evaluate(times)[0], atol=1e-9)


def _mixed_predictors(rng, cfg):
    """Polynomial tracks (straight, and stationary-noisy ones whose fit leaves the speed cap),
    first sightings (constant acceleration) and a braking one."""
    preds = []
    t = np.arange(0.0, 1.0, 0.04)
    n = len(t)
    windows = [
        (t, np.c_[0.5 * t, 0.2 * t], np.tile([0.5, 0.2], (n, 1)), np.zeros((n, 2))),
        (t, rng.normal(0, 0.01, (n, 2)), rng.normal(0, 0.05, (n, 2)), rng.normal(0, 1, (n, 2))),
        (t, quintic(t), quintic(t, 1), quintic(t, 2)),
        (t[-1:], np.array([[1.0, 2.0]]), np.array([[0.5, 0.0]]), np.array([[0.0, 3.0]])),
        (t[-2:], np.zeros((2, 2)), np.tile([1.0, 0.0], (2, 1)), np.tile([-2.0, 0.0], (2, 1))),
        (
            t,
            rng.normal(0, 0.02, (n, 2)) + 3.0,
            rng.normal(0, 0.1, (n, 2)),
            rng.normal(0, 2, (n, 2)),
        ),
    ]
    for w in windows:
        pr = Predictor(cfg)
        pr.refit(*w)
        preds.append(pr)
    return preds


@pytest.mark.parametrize("shift", [0.0, 0.02, -0.3])
def test_evaluate_many_matches_one_by_one_on_every_path(shift):
    """Batched evaluation (polynomial, capped, constant acceleration; times partly before the
    newest stamp) agrees with Predictor.evaluate row by row."""
    from drho_agent.tracking.prediction import evaluate_many

    cfg = PredictionConfig()
    preds = _mixed_predictors(np.random.default_rng(2), cfg)
    assert sum(pr.uses_polynomial for pr in preds) == 4
    times = 0.96 + shift + 0.1 * np.arange(41)
    for t in (times, np.random.default_rng(3).permutation(times)):
        batched = evaluate_many(preds, t)
        for pr, row in zip(preds, batched, strict=True):
            assert np.allclose(row, pr.evaluate(t)[0], rtol=0, atol=1e-12)


def test_batched_speed_cap_is_the_one_by_one_cap():
    from drho_agent.tracking.prediction import _cap_speed, _cap_speed_rows

    rng = np.random.default_rng(4)
    t = np.sort(rng.uniform(0.0, 3.0, 30))
    t[5] = t[6]  # a repeated time
    pos = np.cumsum(rng.normal(0, 0.5, (5, 30, 2)), axis=1)
    t_ref = np.array([-1.0, 0.5, t[10], 2.9, 3.5])  # all, some, none of the samples ahead
    p_ref = rng.normal(size=(5, 2))
    cap = np.array([0.3, 1.0, 0.01, 2.0, 0.5])
    out = _cap_speed_rows(t, pos, t_ref, p_ref, cap)
    for r in range(5):
        vel = np.ones((30, 2)) * 10.0  # over every cap: always capped
        ref = _cap_speed(t, pos[r], vel, float(t_ref[r]), p_ref[r], float(cap[r]))[0]
        assert np.array_equal(out[r], ref)


def test_refit_replaces_the_model_whole():
    """A constant-acceleration predictor that gets a fit switches model in one attribute."""
    cfg = PredictionConfig()
    pr = Predictor(cfg)
    t = np.arange(0.0, 1.0, 0.04)
    pr.refit(t[:1], quintic(t[:1]), quintic(t[:1], 1), quintic(t[:1], 2))
    assert pr._model[0] is False and not pr.uses_polynomial
    pr.refit(t, quintic(t), quintic(t, 1), quintic(t, 2))
    assert pr._model[0] is True and pr.uses_polynomial
