"""Forward prediction of a neighbour from its anonymous states (paper §Forward simulation).

- One state (first sighting): constant acceleration ``p + v*dt + a*dt^2/2``. The paper prints
  ``a*dt^2``; the ``1/2`` is the physics.
- Several states in the sliding window: per axis one degree-5 polynomial fitted by least squares to
  the received positions, velocities and accelerations, plus the paper's jerk regulariser
  ``lambda * integral ||P'''||^2`` over the window, in closed form (normal equations, one 6x6
  solve for both axes). Time is centred on the newest stamp and scaled by the window span, so the
  monomials live on ``s in [-1, 0]`` and the system stays well conditioned.

Sanity limits (our additions, the paper extrapolates the polynomial over the whole horizon):

- A quintic fitted over a window of 1-2 s grows like ``t^5`` outside it. It is trusted for
  ``poly_hold_s`` after the newest state; after that the prediction continues at the velocity the
  model reached there (constant velocity).
- Constant acceleration is held for at most ``accel_hold_s``, and a braking robot (``a . v < 0``)
  is predicted to stop rather than reverse.
- Predicted speed is capped at ``min(v_cap_mps, 1.5 * max speed seen in the window + 0.3)``; the
  cap is applied to the position increments, so positions stay consistent with it.
- An ill-conditioned fit (too few states, too short a span, or a singular system) falls back to
  constant acceleration from the newest state.

Units: times s, positions m, velocities m/s, accelerations m/s^2.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import factorial

import numpy as np


@dataclass(frozen=True)
class PredictionConfig:
    degree: int = 5
    sigma_p_m: float = 0.02
    sigma_v_mps: float = 0.1
    sigma_a_mps2: float = 0.5
    jerk_sigma_mps3: float = 2.0  # regulariser weight = 1/(sigma_j^2 * span)
    min_states: int = 3
    min_span_s: float = 0.08
    poly_hold_s: float = 1.0
    accel_hold_s: float = 1.0
    v_cap_mps: float = 3.0
    max_cond: float = 1e10


@dataclass(frozen=True)
class PolyFit:
    """``P(t) = sum_j coef[j] * s^j`` per axis with ``s = (t - t_ref_s)/scale_s``."""

    coef: np.ndarray  # (degree + 1) x 2
    t_ref_s: float
    scale_s: float

    def evaluate(self, t_s: np.ndarray, derivative: int = 0) -> np.ndarray:
        """(n x 2) values of the ``derivative``-th time derivative at ``t_s``."""
        s = (np.asarray(t_s, float).reshape(-1) - self.t_ref_s) / self.scale_s
        return (
            _monomials(s, self.coef.shape[0] - 1, derivative)
            @ self.coef
            / (self.scale_s**derivative)
        )


_FACT = np.array([factorial(j) for j in range(12)], float)


def _monomials(s: np.ndarray, degree: int, derivative: int) -> np.ndarray:
    """Rows ``d^r/ds^r [1, s, ..., s^degree]`` (len(s) x degree+1)."""
    j = np.arange(degree + 1)
    e = np.maximum(j - derivative, 0)
    coef = np.where(j >= derivative, _FACT[j] / _FACT[e], 0.0)
    return coef * np.vander(s, degree + 1, increasing=True)[:, e]


def _jerk_gram(degree: int, s0: float, s1: float) -> np.ndarray:
    """``integral_{s0}^{s1} (d^3/ds^3 s^i)(d^3/ds^3 s^j) ds``."""
    g = np.zeros((degree + 1, degree + 1))
    for i in range(3, degree + 1):
        ci = factorial(i) / factorial(i - 3)
        for j in range(3, degree + 1):
            cj = factorial(j) / factorial(j - 3)
            e = i + j - 5
            g[i, j] = ci * cj * (s1**e - s0**e) / e
    return g


_JERK_GRAM = {5: _jerk_gram(5, -1.0, 0.0)}


def fit_window(
    t_s: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray, cfg: PredictionConfig
) -> PolyFit | None:
    """Least-squares polynomial through a window of states (n, n x 2 each); None if ill-posed."""
    t = np.asarray(t_s, float).reshape(-1)
    if t.size < cfg.min_states:
        return None
    t_ref = float(t.max())
    span = t_ref - float(t.min())
    if span < cfg.min_span_s:
        return None
    d = cfg.degree
    s = (t - t_ref) / span
    j = np.arange(d + 1)
    m0 = np.vander(s, d + 1, increasing=True)  # s^j
    m1 = np.zeros_like(m0)
    m1[:, 1:] = j[1:] * m0[:, :-1]
    m2 = np.zeros_like(m0)
    m2[:, 2:] = (j * (j - 1))[2:] * m0[:, :-2]
    mat = np.vstack(
        [m0 / cfg.sigma_p_m, m1 / (span * cfg.sigma_v_mps), m2 / (span**2 * cfg.sigma_a_mps2)]
    )
    rhs = np.vstack([p / cfg.sigma_p_m, v / cfg.sigma_v_mps, a / cfg.sigma_a_mps2])
    # integral over the window in t of (P''')^2 = span^-5 * integral over s in [-1, 0].
    lam = 1.0 / (cfg.jerk_sigma_mps3**2 * span)
    jerk = _JERK_GRAM[d] if d in _JERK_GRAM else _jerk_gram(d, -1.0, 0.0)
    normal = mat.T @ mat + lam * span**-5 * jerk
    if not np.all(np.isfinite(normal)):
        return None
    try:
        chol = np.linalg.cholesky(normal)
    except np.linalg.LinAlgError:
        return None
    diag = np.abs(np.diag(chol))
    # cond(normal) ~ (max/min Cholesky pivot)^2: cheap, and enough to refuse a degenerate fit.
    if diag.min() <= 0 or (diag.max() / diag.min()) ** 2 > cfg.max_cond:
        return None
    coef = np.linalg.solve(normal, mat.T @ rhs)
    if not np.all(np.isfinite(coef)):
        return None
    return PolyFit(coef=coef, t_ref_s=t_ref, scale_s=span)


def _power_stack(s: np.ndarray, degree: int) -> np.ndarray:
    """``s^j`` for j = 0..degree along a new last axis: ``s^j = s^(j-1) * s``, the products of
    ``np.cumprod`` over ``[1, s, s, ...]``, each power as one contiguous block."""
    pw = np.empty((degree + 1,) + s.shape)
    pw[0] = 1.0
    if degree >= 1:
        pw[1] = s
    for j in range(2, degree + 1):
        np.multiply(pw[j - 1], s, out=pw[j])
    return np.moveaxis(pw, 0, -1)


def fit_windows(windows, cfg: PredictionConfig) -> list[PolyFit | None]:
    """``fit_window`` for several windows ``(t, p, v, a)`` at once: one batched 6x6 solve."""
    use = [
        i
        for i, w in enumerate(windows)
        if len(w[0]) >= cfg.min_states and float(np.max(w[0]) - np.min(w[0])) >= cfg.min_span_s
    ]
    if not use:
        return [None] * len(windows)
    n_max = max(len(windows[i][0]) for i in use)
    W = np.zeros((len(use), n_max, 7))
    for r, i in enumerate(use):
        t, p, v, a = windows[i]
        k = len(t)
        W[r, :k, 0], W[r, :k, 1:3], W[r, :k, 3:5], W[r, :k, 5:7] = t, p, v, a
    return _fit_padded(
        windows.__getitem__, len(windows), use, W, np.array([len(windows[i][0]) for i in use]), cfg
    )


def _fit_padded(
    window, n_all: int, use: list, W: np.ndarray, counts: np.ndarray, cfg: PredictionConfig
) -> list[PolyFit | None]:
    """The batched fit of ``fit_windows`` for windows ``0..n_all-1``: those in ``use`` (the
    ones long enough) stacked in ``W`` (rows [t, p, v, a], zero-padded to the longest of them,
    ``counts`` rows each). ``window(i)`` gives window i as ``(t, p, v, a)``; it is only called
    when the batch has to be done one by one."""
    out: list[PolyFit | None] = [None] * n_all
    d = cfg.degree
    n_w, n_max = W.shape[:2]
    inside = np.arange(n_max)[None, :] < counts[:, None]
    mask = inside.astype(float)
    T = W[..., 0]
    t_ref = np.max(np.where(inside, T, -np.inf), axis=1)
    span = t_ref - np.min(np.where(inside, T, np.inf), axis=1)
    s = np.where(inside, (T - t_ref[:, None]) / span[:, None], 0.0)
    j = np.arange(d + 1)
    m0 = _power_stack(s, d) * mask[..., None]
    m1 = np.zeros_like(m0)
    m1[..., 1:] = j[1:] * m0[..., :-1]
    m2 = np.zeros_like(m0)
    m2[..., 2:] = (j * (j - 1))[2:] * m0[..., :-2]
    # Rows scaled by 1/sigma (velocity and acceleration rows in t: 1/span^r), stacked.
    mat = np.concatenate(
        [
            m0 / cfg.sigma_p_m,
            m1 / (span * cfg.sigma_v_mps)[:, None, None],
            m2 / (span**2 * cfg.sigma_a_mps2)[:, None, None],
        ],
        axis=1,
    )
    ys = np.concatenate(
        [
            W[..., 1:3] / cfg.sigma_p_m,
            W[..., 3:5] / cfg.sigma_v_mps,
            W[..., 5:7] / cfg.sigma_a_mps2,
        ],
        axis=1,
    )
    mat_t = mat.transpose(0, 2, 1)
    lam = 1.0 / (cfg.jerk_sigma_mps3**2 * span)
    jerk = _JERK_GRAM[d] if d in _JERK_GRAM else _jerk_gram(d, -1.0, 0.0)
    normal = mat_t @ mat + (lam * span**-5)[:, None, None] * jerk
    rhs = mat_t @ ys
    if not np.isfinite(normal).all():
        return [fit_window(*window(i), cfg) for i in range(n_all)]
    try:
        chol = np.linalg.cholesky(normal)
    except np.linalg.LinAlgError:  # one of them is singular: do them one by one
        return [fit_window(*window(i), cfg) for i in range(n_all)]
    diag = np.abs(np.diagonal(chol, axis1=1, axis2=2))
    dmin = diag.min(axis=1)
    ok = (dmin > 0) & ((diag.max(axis=1) / np.maximum(dmin, 1e-300)) ** 2 <= cfg.max_cond)
    coef = np.linalg.solve(normal, rhs)
    ok &= np.isfinite(coef).all(axis=(1, 2))
    t_ref_l, span_l = t_ref.tolist(), span.tolist()
    for r in np.flatnonzero(ok).tolist():
        out[use[r]] = PolyFit(coef=coef[r], t_ref_s=t_ref_l[r], scale_s=span_l[r])
    return out


def _cap_speed(
    t_s: np.ndarray,
    pos: np.ndarray,
    vel: np.ndarray,
    t_ref_s: float,
    p_ref: np.ndarray,
    v_cap_mps: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Limit position increments after ``t_ref_s`` (and velocities) to ``v_cap_mps``."""
    speed = np.linalg.norm(vel, axis=1, keepdims=True)
    if float(speed.max(initial=0.0)) <= v_cap_mps:
        return pos, vel  # the model stays inside the cap: positions follow these velocities
    vel = vel * np.minimum(1.0, v_cap_mps / np.maximum(speed, 1e-12))
    ahead = t_s > t_ref_s
    if not np.any(ahead):
        return pos, vel
    idx = np.flatnonzero(ahead)
    order = idx[np.argsort(t_s[idx], kind="stable")]
    tt = np.r_[t_ref_s, t_s[order]]
    pp = np.vstack([p_ref, pos[order]])
    step = np.diff(pp, axis=0)
    n = np.linalg.norm(step, axis=1, keepdims=True)
    allowed = v_cap_mps * np.diff(tt)[:, None]
    step = step * np.minimum(1.0, allowed / np.maximum(n, 1e-12))
    pos = pos.copy()
    pos[order] = p_ref + np.cumsum(step, axis=0)
    return pos, vel


def predict_const_accel(
    stamp_s: float, p, v, a, t_s: np.ndarray, cfg: PredictionConfig = PredictionConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities (n x 2 each) at ``t_s`` from one state (see module docstring)."""
    p, v, a = (np.asarray(x, float).reshape(2) for x in (p, v, a))
    t = np.asarray(t_s, float).reshape(-1)
    hold = float(_accel_holds(v[None], a[None], cfg)[0])
    dt = t - stamp_s
    dta = np.clip(dt, -hold, hold)[:, None]
    rest = dt[:, None] - dta
    pos = p + v * dta + 0.5 * a * dta**2 + (v + a * dta) * rest
    vel = np.broadcast_to(v + a * dta, pos.shape).copy()
    cap = float(_speed_caps(np.hypot(*v), cfg))
    return _cap_speed(t, pos, vel, stamp_s, p, cap)


def _accel_holds(v: np.ndarray, a: np.ndarray, cfg: PredictionConfig) -> np.ndarray:
    """How long constant acceleration is held, per row of ``v``, ``a`` (N x 2 each): braking
    (``a . v < 0``) stops, not reverses."""
    av = np.einsum("ij,ij->i", a, v)
    hold = np.full(len(av), float(cfg.accel_hold_s))
    brake = av < 0.0
    if brake.any():
        hold[brake] = np.fmin(hold[brake], -np.einsum("ij,ij->i", v[brake], v[brake]) / av[brake])
    return hold


def _speed_caps(v_seen_mps, cfg: PredictionConfig) -> np.ndarray:
    """Predicted-speed caps for top speeds seen in the window (m/s, array or scalar)."""
    return np.fmin(cfg.v_cap_mps, 1.5 * np.asarray(v_seen_mps, float) + 0.3)


class Predictor:
    """Prediction from a window of states; refits lazily when the window changes.

    On each refit the numbers ``evaluate_many`` needs are laid out in one row, so that a batch
    only stacks rows: ``_model = (True, [stamp, t_ref, scale, t_hold, cap, M])`` for a
    polynomial fit, with ``M`` ((d+1) x 6, flattened) = ``[coef | dcoef/scale | dcoef]``
    (``dcoef``: the derivative's coefficients, padded with a zero row), else
    ``(False, [stamp, hold, cap, p, v, a])`` of the constant-acceleration model. One attribute,
    replaced whole: a reader in another thread (perception predicts tracks too) sees the old
    model or the new one, never a mix.
    """

    def __init__(self, cfg: PredictionConfig = PredictionConfig()) -> None:
        self.cfg = cfg
        self._fit: PolyFit | None = None
        self._newest: tuple | None = None
        self._v_seen = 0.0
        self._model: tuple[bool, np.ndarray] | None = None

    def refit(
        self,
        t_s: np.ndarray,
        p: np.ndarray,
        v: np.ndarray,
        a: np.ndarray,
        fit: PolyFit | None | bool = False,
    ) -> None:
        """Window arrays (n, n x 2 each), any order. ``fit``: an already computed fit of this
        window (``fit_windows``), or False to compute it here."""
        i = int(np.argmax(t_s))
        self._set(
            float(t_s[i]),
            p[i].copy(),
            v[i].copy(),
            a[i].copy(),
            float(np.max(np.linalg.norm(v, axis=1))),
            fit_window(t_s, p, v, a, self.cfg) if fit is False else fit,
        )

    def _set(
        self,
        stamp: float,
        p: np.ndarray,
        v: np.ndarray,
        a: np.ndarray,
        v_seen: float,
        fit: PolyFit | None,
    ) -> None:
        """Newest state (p, v, a: (2,) each), top speed seen in the window, and the window's fit
        (None: constant acceleration)."""
        _set_many([self], np.concatenate([[stamp], p, v, a])[None], [v_seen], [fit])

    @property
    def uses_polynomial(self) -> bool:
        return self._fit is not None

    def evaluate(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted positions and velocities (n x 2 each) at ``t_s``."""
        if self._newest is None:
            raise ValueError("Predictor.evaluate before any state")
        t = np.asarray(t_s, float).reshape(-1)
        stamp, p, v, a = self._newest
        fit = self._fit
        if fit is None:
            return predict_const_accel(stamp, p, v, a, t, self.cfg)
        t_hold = stamp + self.cfg.poly_hold_s
        tc = np.minimum(t, t_hold)
        coef = fit.coef
        deg = coef.shape[0] - 1
        sc = (tc - fit.t_ref_s) / fit.scale_s
        powers = np.vander(sc, deg + 1, increasing=True)
        pos = powers @ coef
        vel = powers[:, :-1] @ (coef[1:] * np.arange(1, deg + 1)[:, None]) / fit.scale_s
        beyond = t > t_hold
        if np.any(beyond):
            pos[beyond] += vel[beyond] * (t[beyond] - t_hold)[:, None]
        cap = float(_speed_caps(self._v_seen, self.cfg))
        # t_ref_s is the newest stamp, so the fit's value there is coef[0].
        return _cap_speed(t, pos, vel, stamp, coef[0], cap)


def _set_many(predictors, newest: np.ndarray, v_seen: list, fits: list) -> None:
    """Refit several predictors at once: newest states (rows ``[t, p, v, a]``, N x 7), top
    speeds seen in their windows and their fits (None: constant acceleration). Lays out the
    rows ``evaluate_many`` stacks (see ``Predictor``) for all of them in a few array operations,
    with the arithmetic of the one-by-one formulas (``predict_const_accel``, ``evaluate``)."""
    cfg = predictors[0].cfg
    if any(pr.cfg is not cfg for pr in predictors):
        for r, pr in enumerate(predictors):
            _set_many([pr], newest[r : r + 1], v_seen[r : r + 1], fits[r : r + 1])
        return
    models: list = [None] * len(predictors)
    ca = [r for r, fit in enumerate(fits) if fit is None]
    if ca:
        rows = np.empty((len(ca), 9))
        rows[:, 0] = newest[ca, 0]
        rows[:, 3:9] = newest[ca, 1:7]
        v, a = rows[:, 5:7], rows[:, 7:9]
        rows[:, 1] = _accel_holds(v, a, cfg)
        rows[:, 2] = _speed_caps(np.hypot(v[:, 0], v[:, 1]), cfg)
        for r, row in zip(ca, rows, strict=True):
            models[r] = (False, row)
    poly = [r for r, fit in enumerate(fits) if fit is not None]
    if poly:
        for r, row in zip(poly, _poly_rows(newest, v_seen, fits, poly, cfg), strict=True):
            models[r] = (True, row)
    stamps = newest[:, 0].tolist()
    for pr, t, nw, vs, fit, model in zip(
        predictors, stamps, newest, v_seen, fits, models, strict=True
    ):
        pr._newest = (t, nw[1:3], nw[3:5], nw[5:7])
        pr._v_seen = vs
        pr._fit = fit
        pr._model = model


def _poly_rows(
    newest: np.ndarray, v_seen: list, fits: list, poly: list, cfg: PredictionConfig
) -> np.ndarray:
    """The ``_model`` rows of the polynomial predictors ``poly`` (see ``Predictor``)."""
    coef = np.stack([np.asarray(fits[r].coef, float) for r in poly])  # R x (d+1) x 2
    deg = coef.shape[1] - 1
    scale = np.array([fits[r].scale_s for r in poly], float)
    rows = np.zeros((len(poly), 5 + 6 * (deg + 1)))
    stamp = newest[poly, 0]
    rows[:, 0] = stamp
    rows[:, 1] = [fits[r].t_ref_s for r in poly]
    rows[:, 2] = scale
    rows[:, 3] = stamp + cfg.poly_hold_s
    rows[:, 4] = _speed_caps([v_seen[r] for r in poly], cfg)
    mats = rows[:, 5:].reshape(len(poly), deg + 1, 6)
    dcoef = coef[:, 1:] * np.arange(1, deg + 1)[None, :, None]
    mats[..., :2] = coef
    mats[:, :-1, 2:4] = dcoef / scale[:, None, None]
    mats[:, :-1, 4:6] = dcoef
    return rows


def _speed(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` for a last axis of 2: the same arithmetic, fewer calls."""
    return np.sqrt(np.einsum("...i,...i->...", x, x))


def _cap_speed_rows(
    t: np.ndarray, pos: np.ndarray, t_ref: np.ndarray, p_ref: np.ndarray, cap: np.ndarray
) -> np.ndarray:
    """The positions of ``_cap_speed`` for R rows at once (pos: R x K x 2; t_ref, cap: R;
    p_ref: R x 2), the same arithmetic, for non-decreasing ``t``: the times after ``t_ref`` are
    then a suffix of ``t`` in order (no sort). Before that suffix, each row's reference point and
    time stand in for its samples: their increments are zero, and they are left as they were."""
    R, K = pos.shape[:2]
    tt = np.empty((R, K + 1))
    tt[:, 0] = t_ref
    pp = np.empty((R, K + 1, 2))
    pp[:, 0] = p_ref
    partial = not t[0] > t_ref.max()  # some samples at or before their row's reference time
    if partial:
        before = ~(t[None, :] > t_ref[:, None])
        tt[:, 1:] = np.where(before, t_ref[:, None], t[None, :])
        pp[:, 1:] = np.where(before[..., None], p_ref[:, None, :], pos)
    else:
        tt[:, 1:] = t
        pp[:, 1:] = pos
    step = pp[:, 1:] - pp[:, :-1]
    if partial:
        step[before] = 0.0
    allowed = cap[:, None] * (tt[:, 1:] - tt[:, :-1])
    step *= np.minimum(1.0, allowed / np.maximum(_speed(step), 1e-12))[..., None]
    out = p_ref[:, None, :] + np.cumsum(step, axis=1)
    if partial:
        out = np.where(before[..., None], pos, out)
    return out


def evaluate_many(predictors, t_s: np.ndarray) -> np.ndarray:
    """Positions (N x K x 2) of several predictors at the same times, all of them batched.

    Polynomial predictors are evaluated together (one product gives positions, velocities and
    the unscaled velocity coefficients' product); rows whose speed exceeds their cap get the
    arithmetic of ``Predictor.evaluate`` and are capped together, and so are the
    constant-acceleration predictors. Unsorted times: those rows one by one."""
    t = np.asarray(t_s, float).reshape(-1)
    predictors = list(predictors)
    n, K = len(predictors), t.size
    out = np.empty((n, K, 2))
    if n == 0 or K == 0:
        return out
    models = [pr._model for pr in predictors]  # read once (see Predictor)
    if any(m is None for m in models):
        raise ValueError("Predictor.evaluate before any state")
    sorted_t = K < 2 or bool((t[1:] >= t[:-1]).all())
    poly = [i for i, m in enumerate(models) if m[0]]
    if len(poly) < n:
        rest = [i for i, m in enumerate(models) if not m[0]]
        acc = np.stack([models[i][1] for i in rest])
        stamp, hold, cap = acc[:, 0], acc[:, 1], acc[:, 2]
        p, v, a = acc[:, None, 3:5], acc[:, None, 5:7], acc[:, None, 7:9]
        dt = t[None, :] - stamp[:, None]
        dta = np.clip(dt, -hold[:, None], hold[:, None])[..., None]
        vel = v + a * dta
        pos = p + v * dta + 0.5 * a * dta**2 + vel * (dt[..., None] - dta)
        capped = ~(_speed(vel).max(axis=1) <= cap)
        if capped.any():
            c = np.flatnonzero(capped)
            if sorted_t:
                pos[c] = _cap_speed_rows(t, pos[c], stamp[c], acc[c, 3:5], cap[c])
            else:
                for r in c.tolist():
                    pos[r] = predictors[rest[r]].evaluate(t)[0]
        out[rest] = pos
    if not poly:
        return out
    par = np.stack([models[i][1] for i in poly])
    t_ref, span, t_hold, cap = par[:, 1], par[:, 2], par[:, 3], par[:, 4]
    mats = par[:, 5:].reshape(len(poly), -1, 6)  # (d+1) x [coef | dcoef / scale | dcoef]
    deg = mats.shape[1] - 1
    tc = np.minimum(t[None, :], t_hold[:, None])
    res = _power_stack((tc - t_ref[:, None]) / span[:, None], deg) @ mats
    extra = np.maximum(t[None, :] - t_hold[:, None], 0.0)[..., None]
    pos = res[..., :2] + res[..., 2:4] * extra
    slow = ~(_speed(res[..., 2:4]).max(axis=1) <= cap)
    if slow.any():
        # As Predictor.evaluate: velocity scaled after the product, then the cap.
        s = np.flatnonzero(slow)
        v_s = res[s, :, 4:6] / span[s, None, None]
        p_s = res[s, :, :2]
        ex = extra[s]
        p_s = np.where(ex > 0.0, p_s + v_s * ex, p_s)  # beyond the hold: constant velocity
        capped = ~(_speed(v_s).max(axis=1) <= cap[s])
        if capped.any():
            c = s[capped]
            if sorted_t:
                p_s[capped] = _cap_speed_rows(t, p_s[capped], par[c, 0], mats[c, 0, :2], cap[c])
            else:
                for j in np.flatnonzero(capped).tolist():
                    p_s[j] = predictors[poly[s[j]]].evaluate(t)[0]
        pos[s] = p_s
    if len(poly) == n:
        return pos
    out[poly] = pos
    return out
