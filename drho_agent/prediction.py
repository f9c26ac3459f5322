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
        return _monomials(s, self.coef.shape[0] - 1, derivative) @ self.coef / (
            self.scale_s**derivative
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
    mat = np.vstack([m0 / cfg.sigma_p_m, m1 / (span * cfg.sigma_v_mps),
                     m2 / (span**2 * cfg.sigma_a_mps2)])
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
    """``s^j`` for j = 0..degree along a new last axis (cumulative products, no ``pow``)."""
    pw = np.ones(s.shape + (degree + 1,))
    pw[..., 1:] = s[..., None]
    return np.cumprod(pw, axis=-1)


def fit_windows(windows, cfg: PredictionConfig) -> list[PolyFit | None]:
    """``fit_window`` for several windows ``(t, p, v, a)`` at once: one batched 6x6 solve."""
    out: list[PolyFit | None] = [None] * len(windows)
    use = [i for i, w in enumerate(windows) if len(w[0]) >= cfg.min_states
           and float(np.max(w[0]) - np.min(w[0])) >= cfg.min_span_s]
    if not use:
        return out
    d = cfg.degree
    n_max = max(len(windows[i][0]) for i in use)
    n_w = len(use)
    T = np.zeros((n_w, n_max))
    mask = np.zeros((n_w, n_max))
    Y = np.zeros((3, n_w, n_max, 2))
    for r, i in enumerate(use):
        t, p, v, a = windows[i]
        k = len(t)
        T[r, :k], mask[r, :k] = t, 1.0
        Y[0, r, :k], Y[1, r, :k], Y[2, r, :k] = p, v, a
    t_ref = np.max(np.where(mask > 0, T, -np.inf), axis=1)
    span = t_ref - np.min(np.where(mask > 0, T, np.inf), axis=1)
    s = np.where(mask > 0, (T - t_ref[:, None]) / span[:, None], 0.0)
    j = np.arange(d + 1)
    m0 = _power_stack(s, d) * mask[..., None]
    m1 = np.zeros_like(m0)
    m1[..., 1:] = j[1:] * m0[..., :-1]
    m2 = np.zeros_like(m0)
    m2[..., 2:] = (j * (j - 1))[2:] * m0[..., :-2]
    # Rows scaled by 1/sigma (velocity and acceleration rows in t: 1/span^r), stacked.
    mat = np.concatenate([m0 / cfg.sigma_p_m,
                          m1 / (span * cfg.sigma_v_mps)[:, None, None],
                          m2 / (span**2 * cfg.sigma_a_mps2)[:, None, None]], axis=1)
    ys = np.concatenate([Y[0] / cfg.sigma_p_m, Y[1] / cfg.sigma_v_mps,
                         Y[2] / cfg.sigma_a_mps2], axis=1)
    mat_t = mat.transpose(0, 2, 1)
    lam = 1.0 / (cfg.jerk_sigma_mps3**2 * span)
    jerk = _JERK_GRAM[d] if d in _JERK_GRAM else _jerk_gram(d, -1.0, 0.0)
    normal = mat_t @ mat + (lam * span**-5)[:, None, None] * jerk
    rhs = mat_t @ ys
    if not np.all(np.isfinite(normal)):
        return [fit_window(*w, cfg) for w in windows]
    try:
        chol = np.linalg.cholesky(normal)
    except np.linalg.LinAlgError:  # one of them is singular: do them one by one
        return [fit_window(*w, cfg) for w in windows]
    diag = np.abs(np.diagonal(chol, axis1=1, axis2=2))
    ok = (diag.min(axis=1) > 0) & ((diag.max(axis=1) / np.maximum(diag.min(axis=1), 1e-300))
                                    ** 2 <= cfg.max_cond)
    coef = np.linalg.solve(normal, rhs)
    for r, i in enumerate(use):
        if ok[r] and np.all(np.isfinite(coef[r])):
            out[i] = PolyFit(coef=coef[r], t_ref_s=float(t_ref[r]), scale_s=float(span[r]))
    return out


def _cap_speed(
    t_s: np.ndarray, pos: np.ndarray, vel: np.ndarray, t_ref_s: float, p_ref: np.ndarray,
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
    hold = cfg.accel_hold_s
    av = float(a @ v)
    if av < 0.0:  # braking: stop, do not reverse
        hold = min(hold, -float(v @ v) / av)
    dt = t - stamp_s
    dta = np.clip(dt, -hold, hold)[:, None]
    rest = (dt[:, None] - dta)
    pos = p + v * dta + 0.5 * a * dta**2 + (v + a * dta) * rest
    vel = np.broadcast_to(v + a * dta, pos.shape).copy()
    cap = min(cfg.v_cap_mps, 1.5 * float(np.hypot(*v)) + 0.3)
    return _cap_speed(t, pos, vel, stamp_s, p, cap)


class Predictor:
    """Prediction from a window of states; refits lazily when the window changes."""

    def __init__(self, cfg: PredictionConfig = PredictionConfig()) -> None:
        self.cfg = cfg
        self._fit: PolyFit | None = None
        self._newest: tuple | None = None
        self._v_seen = 0.0

    def refit(self, t_s: np.ndarray, p: np.ndarray, v: np.ndarray, a: np.ndarray,
              fit: PolyFit | None | bool = False) -> None:
        """Window arrays (n, n x 2 each), any order. ``fit``: an already computed fit of this
        window (``fit_windows``), or False to compute it here."""
        i = int(np.argmax(t_s))
        self._newest = (float(t_s[i]), p[i].copy(), v[i].copy(), a[i].copy())
        self._v_seen = float(np.max(np.linalg.norm(v, axis=1)))
        self._fit = fit_window(t_s, p, v, a, self.cfg) if fit is False else fit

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
        cap = min(self.cfg.v_cap_mps, 1.5 * self._v_seen + 0.3)
        # t_ref_s is the newest stamp, so the fit's value there is coef[0].
        return _cap_speed(t, pos, vel, stamp, coef[0], cap)


def evaluate_many(predictors, t_s: np.ndarray) -> np.ndarray:
    """Positions (N x K x 2) of several predictors at the same times, polynomial ones batched."""
    t = np.asarray(t_s, float).reshape(-1)
    out = np.empty((len(predictors), t.size, 2))
    poly = [i for i, pr in enumerate(predictors) if pr._fit is not None]
    for i, pr in enumerate(predictors):
        if pr._fit is None:
            out[i] = pr.evaluate(t)[0]
    if not poly:
        return out
    prs = [predictors[i] for i in poly]
    cfg = prs[0].cfg
    stamp = np.array([pr._newest[0] for pr in prs])
    t_ref = np.array([pr._fit.t_ref_s for pr in prs])
    span = np.array([pr._fit.scale_s for pr in prs])
    coef = np.stack([pr._fit.coef for pr in prs])  # N x (d+1) x 2
    deg = coef.shape[1] - 1
    t_hold = stamp + cfg.poly_hold_s
    tc = np.minimum(t[None, :], t_hold[:, None])
    powers = _power_stack((tc - t_ref[:, None]) / span[:, None], deg)
    pos = powers @ coef
    dcoef = coef[:, 1:] * np.arange(1, deg + 1)[None, :, None] / span[:, None, None]
    vel = powers[..., :-1] @ dcoef
    extra = np.maximum(t[None, :] - t_hold[:, None], 0.0)
    pos = pos + vel * extra[..., None]
    cap = np.minimum(cfg.v_cap_mps, 1.5 * np.array([pr._v_seen for pr in prs]) + 0.3)
    fast = np.max(np.linalg.norm(vel, axis=-1), axis=1) <= cap
    for r, i in enumerate(poly):
        out[i] = pos[r] if fast[r] else prs[r].evaluate(t)[0]
    return out
