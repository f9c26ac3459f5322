"""Onboard tracking controllers: pure (model, state, measurement, reference, dt) -> command.

Each robot follows its latest ``protocol.Trajectory`` through a reference ``Ref`` (position,
velocity, acceleration, jerk at the current time, from ``protocol.evaluate``). ``ref=None`` means
no usable trajectory (none yet, or older than the staleness timeout): brake to a stop within the
limits and hold still.

- ``diff`` (TurtleBot3): the unicycle tracking law of Kanayama et al. (1990) with feed-forward
  ``v_r = |v_ref|``, ``w_r = (v_ref x a_ref)/|v_ref|^2``. Two changes, both for a reference that
  comes from a holonomic (2nd-order) plan: the heading term does not vanish with ``v_r`` (so the
  robot turns toward a reference that starts from rest), and uses ``2 sin(e/2)`` rather than
  ``sin(e)`` (so a reference behind the robot, ``e = pi``, is not an equilibrium). A reference
  more than ``Gains.reverse_beyond_rad`` behind the robot is tracked driving backward (the same
  law for the body turned round). Outputs are clipped to the speed/yaw-rate limits and
  rate-limited by the acceleration limits.
- ``aerial`` (multirotor at fixed altitude): planar point mass whose achieved acceleration
  follows the command through a first-order attitude lag ``tau``. Command = PD on position and
  velocity error + feed-forward ``a_ref + tau * j_ref`` (the jerk term cancels the lag).
- ``holonomic`` (disc): PD + feed-forward acceleration.

Commands are clipped in norm to ``a_max``/``v_max``. No pymunk here: ``drho_world.sim.world``
applies the commands to the bodies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from operator import mul

import numpy as np

from protocol import Trajectory
from protocol.models import ModelSpec
from protocol.trajectory import basis_matrix

# Below this reference speed (m/s) the reference heading is undefined: hold the last one.
V_REF_EPS = 1e-3


@dataclass(frozen=True)
class Ref:
    """Reference at one instant: position m, velocity m/s, acceleration m/s^2, jerk m/s^3."""

    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    j: np.ndarray


class PlanReference:
    """Fast repeated evaluation of one trajectory's reference (the controller runs at 200 Hz).

    Per segment the polynomial coefficients ``M_d @ P[j:j+d+1]`` (the same basis matrix as
    ``protocol.evaluate``) and their derivatives are computed once, so each call is a few tiny
    products. Outside the valid span the reference is the clamped end point *at rest*:
    ``evaluate`` reports the end's derivatives there, but holding a point while feeding forward
    a velocity would make the robot overshoot and come back.

    A plan is replaced at the agents' rate (25 Hz) and evaluated only on the one or two segments
    that rate leaves time for, so segments are prepared lazily, on first use, in plain floats
    (numpy's per-call overhead dominates arrays this small).
    """

    def __init__(self, traj: Trajectory) -> None:
        d = int(traj.degree)
        ctrl = np.asarray(traj.ctrl, float)
        self.t0, self.dt, self.degree = float(traj.t0), float(traj.dt_knot), d
        self.n_seg = len(ctrl) - d
        if self.n_seg < 1:
            raise ValueError(f"degree {d} needs at least {d + 1} control points, got {len(ctrl)}")
        if ctrl.ndim != 2 or ctrl.shape[1] != 2:
            raise ValueError(f"ctrl: expected k x 2 control points, got shape {ctrl.shape}")
        self._ctrl = ctrl
        self._xs = ctrl[:, 0].tolist()
        self._ys = ctrl[:, 1].tolist()
        self._m, self._fall = _segment_constants(d)
        self._dt_pow = [self.dt**r for r in range(4)]
        self._powers = range(d + 1)
        self._segs: dict[int, tuple] = {}
        self._coefs: list | None = None

    @property
    def coefs(self) -> list:
        """``coefs[r][s]``: power coefficients (in u) of the r-th time derivative on segment s
        (``(n_seg, d+1-r, 2)`` arrays; None for r > degree)."""
        if self._coefs is None:
            d = self.degree
            m = basis_matrix(d)
            idx = np.arange(self.n_seg)[:, None] + np.arange(d + 1)[None, :]
            coef = np.einsum("ik,skc->sic", m, self._ctrl[idx])  # (n_seg, d+1 powers, 2)
            out = []
            for r in range(4):
                if r > d:
                    out.append(None)
                    continue
                k = np.arange(r, d + 1)
                fall = np.array([math.perm(int(i), r) for i in k], float)
                out.append(coef[:, k, :] * fall[None, :, None] / self.dt**r)
            self._coefs = out
        return self._coefs

    def speed_bound(self) -> float:
        """An upper bound (m/s) of the speed over the whole plan: the longest derivative control
        point, ``(P[i+1] - P[i]) / dt`` on uniform knots (the velocity curve lies in their convex
        hull)."""
        xs, ys = self._xs, self._ys
        step = max(math.hypot(xs[i + 1] - xs[i], ys[i + 1] - ys[i]) for i in range(len(xs) - 1))
        return step / self.dt

    def _segment(self, j: int) -> tuple:
        """Per derivative r (0..min(3, d)): the x and y power coefficients on segment ``j``."""
        d = self.degree
        xs, ys = self._xs[j : j + d + 1], self._ys[j : j + d + 1]
        cx, cy = [], []
        for row in self._m:  # coef[i] = sum_k M[i, k] P[j + k] (same order as numpy's einsum)
            ax = ay = 0.0
            for mk, x, y in zip(row, xs, ys, strict=True):
                ax += mk * x
                ay += mk * y
            cx.append(ax)
            cy.append(ay)
        seg = []
        for r, fall in enumerate(self._fall):
            dtr = self._dt_pow[r]
            seg.append(
                (
                    [c * f / dtr for c, f in zip(cx[r:], fall, strict=True)],
                    [c * f / dtr for c, f in zip(cy[r:], fall, strict=True)],
                )
            )
        seg = tuple(seg)
        self._segs[j] = seg
        return seg

    def at_xy(
        self, t_s: float, n_deriv: int = 4
    ) -> tuple[float, float, float, float, float, float, float, float]:
        """The reference at ``t_s`` as plain floats ``(px, py, vx, vy, ax, ay, jx, jy)``.

        ``n_deriv``: how many of position, velocity, acceleration and jerk to evaluate (the
        rest are 0.0): the disc and diff-drive laws never read the jerk, and this runs at 200 Hz
        per robot. The ones evaluated are the same numbers whatever ``n_deriv`` is."""
        n_seg = self.n_seg
        s = (t_s - self.t0) / self.dt
        outside = s < 0.0 or s > n_seg
        s = min(max(s, 0.0), float(n_seg))
        j = min(int(s), n_seg - 1)
        u = s - j
        seg = self._segs.get(j)
        if seg is None:
            seg = self._segment(j)
        pw = [u**i for i in self._powers]
        out = [0.0] * 8
        for r, (cx, cy) in enumerate(seg[: n_deriv if not outside else 1]):
            out[2 * r] = sum(map(mul, pw, cx))
            out[2 * r + 1] = sum(map(mul, pw, cy))
        return tuple(out)

    def at(self, t_s: float) -> Ref:
        px, py, vx, vy, ax, ay, jx, jy = self.at_xy(t_s)
        return Ref(np.array([px, py]), np.array([vx, vy]), np.array([ax, ay]), np.array([jx, jy]))


@lru_cache(maxsize=16)
def _segment_constants(d: int) -> tuple[tuple, tuple]:
    """The degree's basis matrix rows and, per derivative r <= min(3, d), the falling factorials
    ``i!/(i-r)!`` of the powers i = r..d."""
    m = tuple(tuple(row) for row in basis_matrix(d).tolist())
    fall = tuple(
        tuple(float(math.perm(i, r)) for i in range(r, d + 1)) for r in range(min(3, d) + 1)
    )
    return m, fall


def reference(traj: Trajectory, t_s: float) -> Ref:
    """The trajectory's reference at ``t_s`` (see ``PlanReference``)."""
    return PlanReference(traj).at(t_s)


@dataclass(frozen=True)
class Command:
    """What a controller asks of the body for the next step: velocity m/s, yaw rate rad/s.

    For a diff-drive robot ``speed_mps`` is the signed speed along the heading and ``v_xy`` is
    left to the caller (who knows the heading the step will integrate along).
    """

    v_xy: np.ndarray
    yaw_rate_rps: float = 0.0
    speed_mps: float = 0.0


@dataclass(frozen=True)
class DiffState:
    """Wheel-level state of a diff-drive robot: the last commanded speed and yaw rate, and the
    reference heading held while the reference is (nearly) at rest."""

    v_mps: float = 0.0
    w_rps: float = 0.0
    ref_yaw_rad: float = 0.0


@dataclass(frozen=True)
class AerialState:
    """The achieved horizontal acceleration (m/s^2) of a multirotor (the lag's state)."""

    a_mps2: np.ndarray = field(default_factory=lambda: np.zeros(2))


def wrap_angle(x: float) -> float:
    """Angle wrapped to [-pi, pi)."""
    return (x + math.pi) % (2.0 * math.pi) - math.pi


def clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.hypot(x[0], x[1]))
    return x * (limit / n) if n > limit else x


def hypot2(x: float, y: float) -> float:
    """``np.hypot(x, y)`` for two floats, bit for bit, without numpy's per-call overhead.

    CPython's ``abs(complex)`` is the C library's ``hypot``, the function numpy's ufunc calls;
    ``math.hypot`` is a different algorithm that can differ in the last bit.
    """
    return abs(complex(x, y))


def _clip_norm_xy(x: float, y: float, limit: float) -> tuple[float, float]:
    n = abs(complex(x, y))
    if n > limit:
        f = limit / n
        return x * f, y * f
    return x, y


def _toward(current: float, target: float, max_step: float) -> float:
    return current + min(max(target - current, -max_step), max_step)


def _ref_xy(ref: Ref | None) -> tuple | None:
    if ref is None:
        return None
    return (
        float(ref.p[0]),
        float(ref.p[1]),
        float(ref.v[0]),
        float(ref.v[1]),
        float(ref.a[0]),
        float(ref.a[1]),
        float(ref.j[0]),
        float(ref.j[1]),
    )


# The controllers' arithmetic, on plain floats; ``ref`` is ``PlanReference.at_xy``'s 8-tuple
# (or None). ``drho_world.sim.world`` calls these directly at 200 Hz per robot; the ``track_*``
# functions below are the same laws on arrays and dataclasses.


def diff_step(
    model: ModelSpec,
    v_mps: float,
    w_rps: float,
    ref_yaw_rad: float,
    px: float,
    py: float,
    yaw_rad: float,
    ref: tuple | None,
    dt_s: float,
) -> tuple[float, float, float]:
    """One Kanayama step (see ``track_diff``): the new (speed, yaw rate, reference heading)."""
    if ref is None:
        v_target, w_target, ref_yaw = 0.0, 0.0, ref_yaw_rad
    else:
        rpx, rpy, rvx, rvy, rax, ray = ref[:6]
        g = model.gains
        v_r = abs(complex(rvx, rvy))
        if v_r > V_REF_EPS:
            ref_yaw = math.atan2(rvy, rvx)
            w_r = (rvx * ray - rvy * rax) / (v_r * v_r)
        else:
            ref_yaw, w_r = ref_yaw_rad, 0.0
        e_th = wrap_angle(ref_yaw - yaw_rad)
        # A reference behind the robot is tracked driving backward: the same law for the body
        # turned round (heading yaw + pi, speed -v), instead of turning round on the spot. Two
        # planning robots face to face re-plan between pressing on and backing off; a forward-
        # only turtlebot spun 180 deg at each switch and two of them stood at a corner for 20 s
        # (intersection-10 fleets). Hysteresis by the current direction: a robot going one way
        # switches only when the reference is more than reverse_beyond_rad off that way.
        back = False
        if g.reverse_beyond_rad < math.pi:
            rear = wrap_angle(e_th + math.pi)  # the heading error of the body turned round
            back = v_mps < 0.0
            if abs(rear if back else e_th) > g.reverse_beyond_rad:
                back = not back
            if back:
                e_th = rear
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        if back:
            c, s = -c, -s
        dx, dy = rpx - px, rpy - py
        e_x = c * dx + s * dy  # along-track error in the (turned) robot frame, m
        e_y = -s * dx + c * dy  # cross-track error, m
        v_target = v_r * math.cos(e_th) + g.kx * e_x
        w_target = w_r + g.ky * v_r * e_y + g.kth * 2.0 * math.sin(0.5 * e_th)
        if back:
            v_target = -v_target
    v_max, w_max = model.v_max_mps, model.yaw_rate_max_rps
    v_target = min(max(v_target, -v_max), v_max)
    w_target = min(max(w_target, -w_max), w_max)
    v = _toward(v_mps, v_target, model.a_max_mps2 * dt_s)
    w = _toward(w_rps, w_target, model.yaw_acc_max_rps2 * dt_s)
    return v, w, ref_yaw


def aerial_step(
    model: ModelSpec,
    ax: float,
    ay: float,
    px: float,
    py: float,
    vx: float,
    vy: float,
    ref: tuple | None,
    dt_s: float,
) -> tuple[float, float, float, float]:
    """One multirotor step (see ``track_aerial``): the new achieved acceleration and the
    velocity command, ``(ax, ay, vx_cmd, vy_cmd)``."""
    tau = model.attitude_tau_s
    if ref is None:
        if tau > 0:
            cx, cy = -vx / tau - ax, -vy / tau - ay
        else:
            cx, cy = -vx / dt_s, -vy / dt_s
    else:
        g = model.gains
        rpx, rpy, rvx, rvy, rax, ray, rjx, rjy = ref
        kp, kd = g.kp, g.kd
        cx = rax + tau * rjx + kp * (rpx - px) + kd * (rvx - vx)
        cy = ray + tau * rjy + kp * (rpy - py) + kd * (rvy - vy)
    cx, cy = _clip_norm_xy(cx, cy, model.a_max_mps2)
    # Exact discretisation of the lag over one step.
    alpha = 1.0 - math.exp(-dt_s / tau) if tau > 0 else 1.0
    ax = ax + alpha * (cx - ax)
    ay = ay + alpha * (cy - ay)
    nx, ny = _clip_norm_xy(vx + ax * dt_s, vy + ay * dt_s, model.v_max_mps)
    if ref is None and abs(complex(nx, ny)) < 1e-4 and abs(complex(ax, ay)) < 1e-3:
        return 0.0, 0.0, 0.0, 0.0  # settled: hold exactly still
    return ax, ay, nx, ny


def holonomic_step(
    model: ModelSpec, px: float, py: float, vx: float, vy: float, ref: tuple | None, dt_s: float
) -> tuple[float, float]:
    """One disc step (see ``track_holonomic``): the velocity command."""
    if ref is None:
        cx, cy = -vx / dt_s, -vy / dt_s  # stop in one step if the limit allows; clipped below
    else:
        g = model.gains
        rpx, rpy, rvx, rvy, rax, ray = ref[:6]
        cx = rax + g.kp * (rpx - px) + g.kd * (rvx - vx)
        cy = ray + g.kp * (rpy - py) + g.kd * (rvy - vy)
    ax, ay = _clip_norm_xy(cx, cy, model.a_max_mps2)
    return _clip_norm_xy(vx + ax * dt_s, vy + ay * dt_s, model.v_max_mps)


def track_diff(
    model: ModelSpec, state: DiffState, p: np.ndarray, yaw_rad: float, ref: Ref | None, dt_s: float
) -> tuple[DiffState, Command]:
    """Unicycle tracking (Kanayama) for a diff-drive robot at ``p`` (m) heading ``yaw_rad``."""
    yaw = float(yaw_rad)
    v, w, ref_yaw = diff_step(
        model,
        float(state.v_mps),
        float(state.w_rps),
        float(state.ref_yaw_rad),
        float(p[0]),
        float(p[1]),
        yaw,
        _ref_xy(ref),
        dt_s,
    )
    new = DiffState(v_mps=v, w_rps=w, ref_yaw_rad=ref_yaw)
    return new, Command(
        v_xy=np.array([v * math.cos(yaw), v * math.sin(yaw)]), yaw_rate_rps=w, speed_mps=v
    )


def track_aerial(
    model: ModelSpec, state: AerialState, p: np.ndarray, v: np.ndarray, ref: Ref | None, dt_s: float
) -> tuple[AerialState, Command]:
    """PD + feed-forward through a first-order attitude lag, for a multirotor at ``p``, ``v``.

    Brake (``ref`` None): state feedback on (v, a) through the lag, u = -k1 v - k2 a, places a
    double pole at -1/tau (tau s^2 + (1 + k2) s + k1 with k1 = 1/tau, k2 = 1): no overshoot.
    Otherwise ``a_cmd = a_ref + tau j_ref + kp (p_ref - p) + kd (v_ref - v)``, clipped to
    ``a_max``, through the lag's exact discretisation; the velocity command is clipped to
    ``v_max``.
    """
    a = np.asarray(state.a_mps2, float)
    ax, ay, vx, vy = aerial_step(
        model,
        float(a[0]),
        float(a[1]),
        float(p[0]),
        float(p[1]),
        float(v[0]),
        float(v[1]),
        _ref_xy(ref),
        dt_s,
    )
    return AerialState(a_mps2=np.array([ax, ay])), Command(v_xy=np.array([vx, vy]))


def track_holonomic(
    model: ModelSpec, p: np.ndarray, v: np.ndarray, ref: Ref | None, dt_s: float
) -> Command:
    """PD + feed-forward for a holonomic disc at ``p`` (m), ``v`` (m/s)."""
    vx, vy = holonomic_step(
        model, float(p[0]), float(p[1]), float(v[0]), float(v[1]), _ref_xy(ref), dt_s
    )
    return Command(v_xy=np.array([vx, vy]))
