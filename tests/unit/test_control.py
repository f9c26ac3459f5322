"""Tracking controllers on ideal plants (no pymunk): tracking error, limits, braking.

Stated tolerances (position error |p - p_ref| after a settling time, starting 0.1 m off in x and
y and, for diff drive, 0.3 rad off in heading; paths ramp up from rest over 2 s):

- diff drive (burger, waffle), straight line and a 1 m radius arc at 0.2 / 0.24 m/s: max 10 mm,
  RMS 5 mm after 6 s.
- aerial (firefly on a 2 m circle at 1.2 m/s, neo at 1.0 m/s) and disc (1.5 m circle, 0.8 m/s):
  max 10 mm, RMS 5 mm after 3 s.
- From a matching initial state every controller stays within 2 mm of the reference throughout.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drho_world.bench.world import fit_trajectory
from drho_world.sim.control import (
    AerialState,
    DiffState,
    PlanReference,
    Ref,
    reference,
    track_aerial,
    track_diff,
    track_holonomic,
    wrap_angle,
)
from protocol import Trajectory, evaluate
from protocol.models import MODELS

DT = 0.005


def ramp_path(
    shape: str,
    v0: float,
    duration_s: float,
    radius_m: float = 1.5,
    t_ramp_s: float = 2.0,
    heading_rad: float = 0.0,
):
    """Samples of a path starting at rest at the origin, speed ramping (smoothstep) to ``v0``."""
    t = np.linspace(0.0, duration_s, int(duration_s * 100) + 1)
    x = np.clip(t / t_ramp_s, 0.0, 1.0)
    v = v0 * (3 * x**2 - 2 * x**3)
    s = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
    if shape == "line":
        local = np.c_[s, np.zeros_like(s)]
    else:  # counter-clockwise arc tangent to +x at the origin
        local = np.c_[radius_m * np.sin(s / radius_m), radius_m * (1 - np.cos(s / radius_m))]
    c, sn = math.cos(heading_rad), math.sin(heading_rad)
    return t, local @ np.array([[c, sn], [-sn, c]])


def simulate(model, traj, duration_s, p0=(0.0, 0.0), yaw0=0.0, v0=(0.0, 0.0), stop_at_s=None):
    """Ideal plant + controller. Returns times, positions, velocities, yaw rates, refs."""
    plan = PlanReference(traj)
    p, v, yaw = np.array(p0, float), np.array(v0, float), float(yaw0)
    state = (
        DiffState(v_mps=float(np.hypot(*v)), ref_yaw_rad=yaw0)
        if model.kind == "diff"
        else AerialState()
        if model.kind == "aerial"
        else None
    )
    ts, ps, vs, ws, refs = [], [], [], [], []
    for k in range(int(round(duration_s / DT))):
        t = k * DT
        ref = None if stop_at_s is not None and t >= stop_at_s else plan.at(t)
        w = 0.0
        if model.kind == "diff":
            state, cmd = track_diff(model, state, p, yaw, ref, DT)
            w = cmd.yaw_rate_rps
            mid = yaw + 0.5 * w * DT
            v = cmd.speed_mps * np.array([math.cos(mid), math.sin(mid)])
            yaw += w * DT
        elif model.kind == "aerial":
            state, cmd = track_aerial(model, state, p, v, ref, DT)
            v = cmd.v_xy
        else:
            v = track_holonomic(model, p, v, ref, DT).v_xy
        p = p + v * DT
        ts.append(t + DT)
        ps.append(p)
        vs.append(v)
        ws.append(w)
        refs.append(plan.at(t + DT).p)
    return np.array(ts), np.array(ps), np.array(vs), np.array(ws), np.array(refs)


def tracking_error(ts, ps, refs, settle_s):
    e = np.hypot(*(ps - refs).T)[ts >= settle_s]
    return float(e.max()), float(np.sqrt(np.mean(e**2)))


CASES = [
    # model, path, speed m/s, radius m, settle s
    ("burger", "line", 0.20, 1.0, 6.0),
    ("burger", "arc", 0.20, 1.0, 6.0),
    ("waffle", "line", 0.24, 1.0, 6.0),
    ("waffle", "arc", 0.24, 1.0, 6.0),
    ("firefly", "arc", 1.20, 2.0, 3.0),
    ("neo", "arc", 1.00, 2.0, 3.0),
    ("disc", "arc", 0.80, 1.5, 3.0),
    ("disc", "line", 0.90, 1.5, 3.0),
]


@pytest.mark.parametrize("name,shape,speed,radius,settle", CASES)
def test_tracks_from_an_initial_offset(name, shape, speed, radius, settle):
    model = MODELS[name]
    duration = 14.0
    traj = fit_trajectory(*ramp_path(shape, speed, duration, radius))
    ts, ps, _, _, refs = simulate(model, traj, duration, p0=(0.1, -0.1), yaw0=0.3)
    assert np.hypot(*(ps[0] - refs[0])) > 0.1  # it really starts off the reference
    e_max, e_rms = tracking_error(ts, ps, refs, settle)
    print(f"{name} {shape}: max {1e3 * e_max:.2f} mm, RMS {1e3 * e_rms:.2f} mm after {settle} s")
    assert e_max < 0.010 and e_rms < 0.005


@pytest.mark.parametrize("name,shape,speed,radius,settle", CASES)
def test_feed_forward_tracks_from_rest(name, shape, speed, radius, settle):
    model = MODELS[name]
    traj = fit_trajectory(*ramp_path(shape, speed, 10.0, radius))
    ts, ps, _, _, refs = simulate(model, traj, 10.0)
    assert tracking_error(ts, ps, refs, 0.0)[0] < 0.002


@pytest.mark.parametrize("name", list(MODELS))
def test_limits_hold_for_a_far_reference(name):
    model = MODELS[name]
    far = Trajectory(
        stamp=0.0, t0=0.0, dt_knot=1.0, degree=1, ctrl=np.array([[20.0, 5.0], [20.0, 5.0]])
    )
    ts, ps, vs, ws, _ = simulate(model, far, 6.0)
    speed = np.hypot(*vs.T)
    acc = np.hypot(*np.diff(np.vstack([[0, 0], vs]), axis=0).T) / DT
    assert speed.max() <= model.v_max_mps * (1 + 1e-9)
    assert speed.max() > 0.9 * model.v_max_mps  # it does go as fast as allowed
    if model.kind == "diff":
        assert np.abs(ws).max() <= model.yaw_rate_max_rps * (1 + 1e-9)
        dspeed = np.abs(np.diff(np.r_[0.0, speed])) / DT
        assert dspeed.max() <= model.a_max_mps2 * (1 + 1e-6)
        assert np.abs(np.diff(np.r_[0.0, ws])).max() / DT <= model.yaw_acc_max_rps2 * (1 + 1e-6)
    else:
        assert acc.max() <= model.a_max_mps2 * (1 + 1e-6)


@pytest.mark.parametrize("name", list(MODELS))
def test_brakes_to_a_stop_within_limits_and_holds(name):
    model = MODELS[name]
    speed = 0.8 * model.v_max_mps
    line = fit_trajectory(*ramp_path("line", speed, 12.0, t_ramp_s=1.0))
    stop_at = 4.0
    ts, ps, vs, ws, _ = simulate(model, line, 9.0, stop_at_s=stop_at)
    before = ts < stop_at
    assert np.hypot(*vs[before][-1]) > 0.7 * model.v_max_mps  # it was moving
    after = ~before
    dv = np.hypot(*np.diff(vs[after], axis=0).T) / DT
    if model.kind == "diff":
        dv = np.abs(np.diff(np.hypot(*vs[after].T))) / DT
    assert dv.max() <= model.a_max_mps2 * (1 + 1e-6)
    # Stopped within a few time constants of the minimum braking time, then holds still.
    t_min = speed / model.a_max_mps2
    settle = stop_at + t_min + 8 * model.attitude_tau_s + 0.5
    rest = ts > settle
    assert np.hypot(*vs[rest].T).max() < 1e-3
    drift = np.hypot(*(ps[rest] - ps[rest][0]).T).max()
    assert drift < 1e-3
    # It braked rather than jumping to zero: the stopping distance is physical.
    stop_dist = float(np.hypot(*(ps[rest][0] - ps[before][-1])))
    assert stop_dist >= 0.5 * speed * t_min * 0.99


def _behind(reverse_beyond_rad: float):
    """A burger facing +x tracks a reference leaving the origin along -x (heading error pi):
    times, positions, headings and the reference, with the given reverse threshold."""
    base = MODELS["burger"]
    model = replace(base, gains=replace(base.gains, reverse_beyond_rad=reverse_beyond_rad))
    traj = fit_trajectory(*ramp_path("line", 0.15, 20.0, heading_rad=math.pi))
    ts, ps, _, ws, refs = simulate(model, traj, 20.0, yaw0=0.0)
    return ts, ps, np.cumsum(ws) * DT, refs


def test_diff_drive_backs_up_for_a_reference_behind_it():
    # Driving backward, the robot keeps its heading: no turn on the spot before following.
    ts, ps, yaws, refs = _behind(math.radians(100.0))
    assert np.abs(yaws).max() < 0.1
    assert ps[-1, 0] < -2.0  # it went the reference's way, backward
    e_max, _ = tracking_error(ts, ps, refs, 4.0)
    assert e_max < 0.01


def test_diff_drive_forward_only_turns_around_for_a_reference_behind_it():
    # reverse_beyond_rad = pi: never backward. Heading error pi is where Kanayama's sin(e) term
    # vanishes; the robot must still turn around and follow.
    ts, ps, yaws, refs = _behind(math.pi)
    assert abs(wrap_angle(yaws[-1] - math.pi)) < 0.05
    e_max, _ = tracking_error(ts, ps, refs, 12.0)
    assert e_max < 0.02


def test_diff_drive_keeps_its_direction_within_the_hysteresis():
    # A reference 95 deg off the heading, moving: a robot driving forward turns to it forward;
    # one driving backward (the same reference is 85 deg off its rear) keeps backing.
    model = MODELS["burger"]
    ang = math.radians(95.0)
    ref = Ref(np.zeros(2), 0.1 * np.array([math.cos(ang), math.sin(ang)]), np.zeros(2), np.zeros(2))
    fwd, _ = track_diff(model, DiffState(v_mps=0.05), np.zeros(2), 0.0, ref, DT)
    rev, _ = track_diff(model, DiffState(v_mps=-0.05), np.zeros(2), 0.0, ref, DT)
    assert fwd.w_rps > 0.0  # turning left, toward the reference
    assert rev.w_rps < 0.0  # turning right: its rear toward the reference
    assert rev.v_mps < -0.04  # still going backward (within one step's deceleration)


def test_plan_reference_matches_protocol_evaluate_and_rests_outside_span():
    rng = np.random.default_rng(4)
    for degree in (1, 2, 3, 5):
        traj = Trajectory(
            stamp=0.0, t0=0.7, dt_knot=0.3, degree=degree, ctrl=rng.normal(size=(degree + 6, 2))
        )
        plan = PlanReference(traj)
        for t in np.linspace(traj.t0, traj.t_end, 41):
            ref = plan.at(float(t))
            for d, got in enumerate((ref.p, ref.v, ref.a, ref.j)):
                np.testing.assert_allclose(got, evaluate(traj, float(t), d), atol=1e-9)
        after = reference(traj, traj.t_end + 1.0)
        np.testing.assert_allclose(after.p, evaluate(traj, traj.t_end), atol=1e-12)
        assert not after.v.any() and not after.a.any()
        before = plan.at(traj.t0 - 1.0)
        np.testing.assert_allclose(before.p, evaluate(traj, traj.t0), atol=1e-12)
        assert not before.v.any()


def test_wrap_angle():
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_angle(0.25) == pytest.approx(0.25)


def test_aerial_lag_delays_acceleration():
    # A step in commanded acceleration shows up through the first-order lag, not at once.
    model = MODELS["neo"]
    ref = Ref(p=np.zeros(2), v=np.zeros(2), a=np.array([1.0, 0.0]), j=np.zeros(2))
    state = AerialState()
    accs = []
    for _ in range(int(model.attitude_tau_s / DT)):
        state, _ = track_aerial(model, state, np.zeros(2), np.zeros(2), ref, DT)
        accs.append(state.a_mps2[0])
    assert accs[0] < 0.1
    assert accs[-1] == pytest.approx(1.0 - math.exp(-1.0), abs=0.02)
