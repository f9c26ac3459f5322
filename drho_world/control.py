"""Onboard tracking controllers: pure (model, state, measurement, reference, dt) -> command.

Each robot follows its latest ``protocol.Trajectory`` through a reference ``Ref`` (position,
velocity, acceleration, jerk at the current time, from ``protocol.evaluate``). ``ref=None`` means
no usable trajectory (none yet, or older than the staleness timeout): brake to a stop within the
limits and hold still.

- ``diff`` (TurtleBot3): the unicycle tracking law of Kanayama et al. (1990) with feed-forward
  ``v_r = |v_ref|``, ``w_r = (v_ref x a_ref)/|v_ref|^2``. Two changes, both for a reference that
  comes from a holonomic (2nd-order) plan: the heading term does not vanish with ``v_r`` (so the
  robot turns toward a reference that starts from rest), and uses ``2 sin(e/2)`` rather than
  ``sin(e)`` (so a reference behind the robot, ``e = pi``, is not an equilibrium). Outputs are
  clipped to the speed/yaw-rate limits and rate-limited by the acceleration limits.
- ``aerial`` (multirotor at fixed altitude): planar point mass whose achieved acceleration
  follows the command through a first-order attitude lag ``tau``. Command = PD on position and
  velocity error + feed-forward ``a_ref + tau * j_ref`` (the jerk term cancels the lag).
- ``holonomic`` (disc): PD + feed-forward acceleration.

Commands are clipped in norm to ``a_max``/``v_max``. No pymunk here: ``drho_world.sim`` applies
the commands to the bodies.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drho_world.models import ModelSpec
from protocol import Trajectory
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
    """

    def __init__(self, traj: Trajectory) -> None:
        d = int(traj.degree)
        ctrl = np.asarray(traj.ctrl, float)
        self.t0, self.dt, self.degree = float(traj.t0), float(traj.dt_knot), d
        self.n_seg = len(ctrl) - d
        if self.n_seg < 1:
            raise ValueError(f"degree {d} needs at least {d + 1} control points, got {len(ctrl)}")
        m = basis_matrix(d)
        idx = np.arange(self.n_seg)[:, None] + np.arange(d + 1)[None, :]
        coef = np.einsum("ik,skc->sic", m, ctrl[idx])  # (n_seg, d+1 powers, 2)
        # coefs[r][s] are the power coefficients (in u) of the r-th time derivative on segment s.
        self.coefs = []
        for r in range(4):
            if r > d:
                self.coefs.append(None)
                continue
            k = np.arange(r, d + 1)
            fall = np.array([math.perm(int(i), r) for i in k], float)
            self.coefs.append(coef[:, k, :] * fall[None, :, None] / self.dt**r)

    def at(self, t_s: float) -> Ref:
        s = (t_s - self.t0) / self.dt
        outside = s < 0.0 or s > self.n_seg
        s = min(max(s, 0.0), float(self.n_seg))
        j = min(int(s), self.n_seg - 1)
        u = s - j
        pw = u ** np.arange(self.degree + 1)
        out = []
        for r, c in enumerate(self.coefs):
            if c is None or (outside and r > 0):
                out.append(np.zeros(2))
            else:
                out.append(pw[: self.degree + 1 - r] @ c[j])
        return Ref(*out)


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


def _toward(current: float, target: float, max_step: float) -> float:
    return current + min(max(target - current, -max_step), max_step)


def track_diff(model: ModelSpec, state: DiffState, p: np.ndarray, yaw_rad: float,
               ref: Ref | None, dt_s: float) -> tuple[DiffState, Command]:
    """Unicycle tracking (Kanayama) for a diff-drive robot at ``p`` (m) heading ``yaw_rad``."""
    g = model.gains
    if ref is None:
        v_target, w_target, ref_yaw = 0.0, 0.0, state.ref_yaw_rad
    else:
        v_r = float(np.hypot(ref.v[0], ref.v[1]))
        if v_r > V_REF_EPS:
            ref_yaw = math.atan2(ref.v[1], ref.v[0])
            w_r = float(ref.v[0] * ref.a[1] - ref.v[1] * ref.a[0]) / (v_r * v_r)
        else:
            ref_yaw, w_r = state.ref_yaw_rad, 0.0
        c, s = math.cos(yaw_rad), math.sin(yaw_rad)
        dx, dy = float(ref.p[0] - p[0]), float(ref.p[1] - p[1])
        e_x = c * dx + s * dy  # along-track error in the robot frame, m
        e_y = -s * dx + c * dy  # cross-track error, m
        e_th = wrap_angle(ref_yaw - yaw_rad)
        v_target = v_r * math.cos(e_th) + g.kx * e_x
        w_target = w_r + g.ky * v_r * e_y + g.kth * 2.0 * math.sin(0.5 * e_th)
    v_target = min(max(v_target, -model.v_max_mps), model.v_max_mps)
    w_target = min(max(w_target, -model.yaw_rate_max_rps), model.yaw_rate_max_rps)
    v = _toward(state.v_mps, v_target, model.a_max_mps2 * dt_s)
    w = _toward(state.w_rps, w_target, model.yaw_acc_max_rps2 * dt_s)
    new = DiffState(v_mps=v, w_rps=w, ref_yaw_rad=ref_yaw)
    return new, Command(v_xy=np.array([v * math.cos(yaw_rad), v * math.sin(yaw_rad)]),
                        yaw_rate_rps=w, speed_mps=v)


def track_aerial(model: ModelSpec, state: AerialState, p: np.ndarray, v: np.ndarray,
                 ref: Ref | None, dt_s: float) -> tuple[AerialState, Command]:
    """PD + feed-forward through a first-order attitude lag, for a multirotor at ``p``, ``v``."""
    g = model.gains
    tau = model.attitude_tau_s
    if ref is None:
        # Brake: state feedback on (v, a) through the lag, u = -k1 v - k2 a, places a double
        # pole at -1/tau (tau s^2 + (1 + k2) s + k1 with k1 = 1/tau, k2 = 1): no overshoot.
        a_cmd = (-v / tau - state.a_mps2) if tau > 0 else -v / dt_s
    else:
        a_cmd = ref.a + tau * ref.j + g.kp * (ref.p - p) + g.kd * (ref.v - v)
    a_cmd = clip_norm(np.asarray(a_cmd, float), model.a_max_mps2)
    # Exact discretisation of the lag over one step.
    alpha = 1.0 - math.exp(-dt_s / tau) if tau > 0 else 1.0
    a = state.a_mps2 + alpha * (a_cmd - state.a_mps2)
    v_next = clip_norm(v + a * dt_s, model.v_max_mps)
    if ref is None and float(np.hypot(*v_next)) < 1e-4 and float(np.hypot(*a)) < 1e-3:
        v_next, a = np.zeros(2), np.zeros(2)  # settled: hold exactly still
    return AerialState(a_mps2=a), Command(v_xy=v_next)


def track_holonomic(model: ModelSpec, p: np.ndarray, v: np.ndarray, ref: Ref | None,
                    dt_s: float) -> Command:
    """PD + feed-forward for a holonomic disc at ``p`` (m), ``v`` (m/s)."""
    g = model.gains
    if ref is None:
        a_cmd = -v / dt_s  # stop in one step if the limit allows; clipped below
    else:
        a_cmd = ref.a + g.kp * (ref.p - p) + g.kd * (ref.v - v)
    a = clip_norm(np.asarray(a_cmd, float), model.a_max_mps2)
    return Command(v_xy=clip_norm(v + a * dt_s, model.v_max_mps))
