"""Per-cycle orchestration: sample grid, waypoints, goal terms, fallbacks."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from drho_agent.planning.config import ConfigError
from drho_agent.planning.planner import (
    Planner,
    PlannerConfig,
    WaypointQueue,
    align_regions,
    arrival_time,
    brake_trajectory,
    goal_terms,
    hold_trajectory,
    sample_times,
)
from drho_agent.planning.regions import SRC_NEIGHBOUR, build_static_regions
from drho_agent.planning.solver import SolveResult
from protocol import Trajectory, Waypoint, evaluate
from protocol.geometry import Box

CFG2 = PlannerConfig(order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0)
CFG4 = PlannerConfig(
    order=4, radius_m=0.3, v_max_mps=1.5, a_max_mps2=2.5, j_max_mps3=8.0, sensing_range_m=5.0
)


def speed_acc(traj: Trajectory, t0: float):
    t = t0 + np.linspace(0.0, traj.t_end - t0, 401)
    return (
        np.linalg.norm(evaluate(traj, t, 1), axis=1),
        np.linalg.norm(evaluate(traj, t, 2), axis=1),
    )


def test_sample_times_are_on_an_absolute_grid():
    for t in (0.0, 0.04, 0.1, 3.333, 12.96):
        ts = sample_times(t, CFG2)
        assert len(ts) == 41
        assert ts[0] >= t - 1e-9 and ts[0] < t + 0.1
        assert np.allclose(np.round(ts / 0.1), ts / 0.1, atol=1e-6)
    # Regions prepared for the next cycle line up with that cycle's samples.
    assert np.allclose(sample_times(0.08, CFG2), sample_times(0.1, CFG2))


def test_config_from_models():
    models = pytest.importorskip("protocol.models")
    burger = PlannerConfig.from_model(models.MODELS["burger"])
    assert burger.order == 2 and burger.j_max_mps3 is None and burger.limits == (0.22, 1.0)
    assert burger.sensing_range_m == 3.5 and burger.radius_m == models.MODELS["burger"].radius_m
    firefly = PlannerConfig.from_model(models.MODELS["firefly"], {"safety": {"mode": "hull"}})
    assert (
        firefly.order == 4 and firefly.limits == (1.5, 2.5, 8.0) and firefly.safety.mode == "hull"
    )
    assert firefly.spec.degree == 5 and firefly.spec.n_ctrl == 9
    # Neighbour rows over 1.5 m at top speed, at least three stops, at most 2 s; 2 s when
    # jerk-limited.
    disc = PlannerConfig.from_model(models.MODELS["disc"])
    assert disc.neighbours.horizon_s == pytest.approx(1.5)
    assert burger.neighbours.horizon_s == 2.0 and firefly.neighbours.horizon_s == 2.0
    slow_to_stop = PlannerConfig.from_model(
        SimpleNamespace(order=2, radius_m=0.2, v_max_mps=2.0, a_max_mps2=4.0)
    )
    assert slow_to_stop.neighbours.horizon_s == pytest.approx(1.5)  # three stops of 0.5 s
    assert (
        PlannerConfig.from_model(
            SimpleNamespace(order=2, radius_m=0.2, v_max_mps=2.0, a_max_mps2=2.0)
        ).neighbours.horizon_s
        == 2.0
    )
    assert (
        PlannerConfig.from_model(
            models.MODELS["disc"], {"neighbours": {"horizon_s": 3.0}}
        ).neighbours.horizon_s
        == 3.0
    )  # an override wins
    # Jerk-limited robots tilt their neighbour rows half as far; an override wins.
    neo = PlannerConfig.from_model(models.MODELS["neo"])
    assert neo.neighbours.tilt_rad == firefly.neighbours.tilt_rad == pytest.approx(0.25)
    assert disc.neighbours.tilt_rad == burger.neighbours.tilt_rad == pytest.approx(0.5)
    assert PlannerConfig.from_model(
        models.MODELS["neo"], {"neighbours": {"tilt_rad": 0.5}}
    ).neighbours.tilt_rad == pytest.approx(0.5)
    assert (
        PlannerConfig.from_model(None, {"order": 4, "j_max_mps3": 6.0}).neighbours.tilt_rad == 0.25
    )
    # Roundabouts for holonomic 2nd-order robots only; an override wins.
    assert disc.roundabout.enabled
    waffle = PlannerConfig.from_model(models.MODELS["waffle"])
    assert not burger.roundabout.enabled and not waffle.roundabout.enabled
    assert not neo.roundabout.enabled and not firefly.roundabout.enabled
    assert PlannerConfig.from_model(None).roundabout.enabled  # no model: the dataclass default
    assert PlannerConfig.from_model(
        models.MODELS["neo"], {"roundabout": {"enabled": True}}
    ).roundabout.enabled
    plain = PlannerConfig.from_model(
        SimpleNamespace(order=2, radius_m=0.1, v_max_mps=0.5, a_max_mps2=1.0, j_max_mps3=None)
    )
    assert plain.v_max_mps == 0.5
    with pytest.raises(ConfigError, match="no_such_thing"):
        PlannerConfig.from_model(None, {"no_such_thing": 1})
    with pytest.raises(ConfigError, match="neighbours.tilt"):
        PlannerConfig.from_model(None, {"neighbours": {"tilt": 1.0}})
    with pytest.raises(ValueError, match="safety.mode"):
        PlannerConfig().updated(safety={"mode": "sometimes"})
    with pytest.raises(ValueError):
        PlannerConfig(horizon_s=3.5, segment_s=1.0)


def test_waypoint_queue_advances_and_holds_the_last():
    wps = [
        Waypoint(p=np.array([1.0, 0.0])),
        Waypoint(p=np.array([2.0, 0.0])),
        Waypoint(p=np.array([3.0, 0.0])),
    ]
    q = WaypointQueue(wps, tol_m=0.1)
    assert q.advance([0.0, 0.0]) == 0 and len(q) == 3
    assert q.advance([0.95, 0.0]) == 1
    assert q.advance([3.2, 0.0]) == 1  # not at waypoint 1, and 1.2 m past it: too far to count
    assert q.advance([2.0, 0.05]) == 2 and q.reached_final
    assert not q.at_final([2.0, 0.05])  # the final one is current, but still 1 m away
    assert q.advance([3.0, 0.0]) == 2 and len(q.remaining()) == 1  # the final one stays
    assert q.at_final([3.05, 0.0]) and not q.at_final([3.2, 0.0])
    q.replace(wps[:1])
    assert q.index == 0 and len(q) == 1
    assert not WaypointQueue([], tol_m=0.1).at_final([0.0, 0.0])


def test_waypoint_queue_moves_past_an_intermediate_waypoint_it_is_already_beyond():
    # unstructured-firefly's sharp corner: cut by 0.6 m (past the 0.45 m pass radius of a
    # 0.15 m tolerance), the robot is already beyond the waypoint along the leg to the next one.
    wps = [Waypoint(p=np.array([4.5, -1.0])), Waypoint(p=np.array([4.8, 4.8]))]
    assert WaypointQueue(wps, tol_m=0.15).advance([4.73, -0.44], [0.51, 0.14]) == 1
    assert (
        WaypointQueue(wps, tol_m=0.15, ahead_radius_m=0.0).advance([4.73, -0.44], [0.51, 0.14]) == 0
    )  # the pass radius alone: orbits
    assert WaypointQueue(wps, tol_m=0.15).advance([5.5, 0.5], [0.0, 1.0]) == 0  # 1.8 m off
    assert WaypointQueue(wps, tol_m=0.15).advance([4.3, -1.4], [1.0, 1.0]) == 0  # before it
    # Beside it and only just beyond along the leg (0.8 m to the side, 0.1 m on): passed.
    up = [Waypoint(p=np.array([0.0, 0.0])), Waypoint(p=np.array([0.0, 10.0]))]
    assert WaypointQueue(up, tol_m=0.15).advance([0.8, 0.1], [1.0, 0.0]) == 1
    assert WaypointQueue(up, tol_m=0.15).advance([0.8, -0.1], [0.0, 1.0]) == 0


def test_waypoint_queue_moves_past_an_intermediate_waypoint_it_went_by():
    wps = [Waypoint(p=np.array([1.0, 0.0])), Waypoint(p=np.array([1.0, 3.0]))]
    q = WaypointQueue(wps, tol_m=0.1)  # pass radius 0.3 m
    # Cutting the corner 0.2 m inside: still approaching, then moving away.
    assert q.advance([0.8, -0.1], [1.0, 0.5]) == 0
    assert q.advance([0.85, -0.05], [1.0, 0.2]) == 0  # closest approach still ahead
    assert q.advance([1.2, -0.1], [1.0, -0.5]) == 1  # going away within 0.3 m: passed
    # Going away from it farther than the pass radius: not passed (it must come back).
    q = WaypointQueue(wps, tol_m=0.1)
    assert q.advance([0.5, 0.0], [-1.0, 0.0]) == 0
    # The final waypoint is never skipped, whatever the velocity.
    q = WaypointQueue(wps, tol_m=0.1)
    assert q.advance([1.0, 0.0], [0.0, 1.0]) == 1
    assert q.advance([1.0, 2.8], [0.0, -1.0]) == 1
    assert [w.p.tolist() for w in q.remaining()] == [[1.0, 3.0]]


def test_arrival_time_follows_the_limits():
    times = [arrival_time(d, 0.0, CFG2) for d in (0.1, 0.5, 1.0, 3.0, 10.0)]
    assert all(b > a for a, b in zip(times, times[1:], strict=False))
    assert arrival_time(10.0, 0.0, CFG2) >= 10.0 / CFG2.v_max_mps
    assert arrival_time(10.0, 1.0, CFG2) < arrival_time(10.0, 0.0, CFG2)
    # Too fast to stop before the goal: it takes longer than the naive distance/speed.
    assert arrival_time(0.05, 1.0, CFG2) > 0.5
    # Jerk-limited robots need longer for the same move.
    cfg4 = CFG4.updated(v_max_mps=1.0, a_max_mps2=2.0)
    assert arrival_time(3.0, 0.0, cfg4) > arrival_time(3.0, 0.0, CFG2)


def test_the_goal_is_held_every_stay_step_after_the_arrival():
    goal = [Waypoint(p=np.array([0.5, 0.0]))]
    p, v = np.zeros(2), np.zeros(2)
    plain = goal_terms(10.0, p, v, goal, CFG2.updated(arrival={"stay_step_s": 0.0})).goals
    held = goal_terms(10.0, p, v, goal, CFG2.updated(arrival={"stay_step_s": 0.5})).goals
    assert len(plain) == 2 and plain[-1][0] == pytest.approx(14.0)
    t_arr = plain[0][0]
    times = [t for t, _, _ in held]
    assert times[0] == t_arr and times[-1] == pytest.approx(14.0)
    assert np.allclose(np.diff(times[:-1]), 0.5) and 14.0 - times[-2] <= 0.5 + 1e-9
    assert len(times) == 2 + int((14.0 - t_arr - 1e-9) // 0.5)
    assert all(np.allclose(g, [0.5, 0.0]) for _, g, _ in held)
    # A final waypoint to pass at speed is not held: the arrival and the horizon end, as before.
    fly = [Waypoint(p=np.array([0.5, 0.0]), v=np.array([0.3, 0.0]))]
    assert len(goal_terms(10.0, p, v, fly, CFG2).goals) == 2
    with pytest.raises(ValueError, match="arrival.stay_step_s"):
        CFG2.updated(arrival={"stay_step_s": -0.5})


def test_goal_terms():
    p, v = np.zeros(2), np.zeros(2)
    # Timed, reachable, inside the horizon: an equality; then hold there.
    gt = goal_terms(10.0, p, v, [Waypoint(p=np.array([1.0, 0.0]), t=12.0)], CFG2)
    assert len(gt.equalities) == 1 and gt.equalities[0][0] == 12.0
    assert np.allclose(gt.goals[-1][1], [1.0, 0.0]) and gt.end_velocity is not None
    # Timed beyond the horizon: pulled to where it should be at the horizon end.
    gt = goal_terms(10.0, p, v, [Waypoint(p=np.array([4.0, 0.0]), t=18.0)], CFG2)
    assert not gt.equalities and np.allclose(gt.goals[0][1], [2.0, 0.0])
    # Timed but unreachable in time: treated as "as soon as possible".
    gt = goal_terms(10.0, p, v, [Waypoint(p=np.array([9.0, 0.0]), t=12.0)], CFG2)
    assert not gt.equalities
    # Untimed and far: a point on the way, no farther than the robot can get.
    gt = goal_terms(10.0, p, v, [Waypoint(p=np.array([30.0, 40.0]))], CFG2)
    ((t_g, g, _),) = gt.goals
    assert t_g == pytest.approx(14.0)
    assert np.allclose(g / np.hypot(*g), [0.6, 0.8]) and np.hypot(*g) <= 4.0 + 1e-9
    # Untimed and near: at its arrival time and held to the end, at rest.
    gt = goal_terms(10.0, p, v, [Waypoint(p=np.array([0.5, 0.0]))], CFG2)
    assert 10.0 < gt.goals[0][0] < 14.0 and gt.goals[-1][0] == pytest.approx(14.0)
    assert all(np.allclose(g, [0.5, 0.0]) for _, g, _ in gt.goals)
    assert np.allclose(gt.end_velocity[0], 0.0)
    # Nothing to do: come to rest where braking would stop, from when braking would have
    # stopped it (0.5 s at 2 m/s²) to the horizon end.
    gt = goal_terms(10.0, p, np.array([1.0, 0.0]), [], CFG2)
    assert all(np.allclose(g, [0.25, 0.0]) for _, g, _ in gt.goals)
    assert gt.goals[0][0] == pytest.approx(10.5) and gt.goals[-1][0] == pytest.approx(14.0)


@pytest.mark.parametrize("cfg, within_m", [(CFG2, 0.3), (CFG4, 0.7)])
def test_a_robot_with_nothing_to_do_stops_by_braking_not_by_drifting(cfg, within_m):
    # Re-planned every cycle from where it is, at ideal tracking, from 0.6 m/s. With the stop
    # point at the horizon end only, the plan spread the stop over the whole horizon every
    # cycle and never braked: after 3 s the disc was 0.58 m on and still moving, the
    # jerk-limited robot 0.92 m. With the stop point held from the braking time on: 0.22 m
    # (stopped at 1.2 s) and 0.53 m (1.8 s); within the limits they could stop in 0.09 and
    # 0.16 m, but 1 s knots do not let the acceleration change that fast.
    planner = Planner(cfg)
    p, v, a = np.zeros(2), np.array([0.6, 0.0]), np.zeros(2)
    t = 0.0
    for _ in range(50):  # 2 s
        traj = planner.plan(t, p, v, a, [], None, []).traj
        t += 0.04
        p, v, a = evaluate(traj, t), evaluate(traj, t, 1), evaluate(traj, t, 2)
    assert np.hypot(*v) < 0.05
    assert p[0] < within_m


def _plan_once(cfg, monkeypatch=None, fail=(), previous=None, tracks=(), wps=None):
    planner = Planner(cfg)
    for name in fail:
        monkeypatch.setattr(
            getattr(planner, name), "solve", lambda qp: SolveResult(None, -2, 3, 0.1)
        )
    t = 5.0
    p, v = np.array([0.0, 0.0]), np.array([0.5, 0.0])
    a = np.zeros(2)
    times = sample_times(t, cfg)
    pts = p + v * (times - t)[:, None]
    regions = build_static_regions(
        pts,
        [[Box([3.0, 0.0], [0.2, 1.0])]] * len(times),
        cfg.sensing_range_m,
        cfg.safety.max_obstacles,
        times_s=times,
    )
    wq = wps if wps is not None else [Waypoint(p=np.array([6.0, 1.5]))]
    res = planner.plan(t, p, v, a, wq, regions, tracks, static_times=times, previous=previous)
    return res, (t, p, v, a)


@pytest.mark.parametrize("cfg", [CFG2, CFG4])
def test_plan_solves_and_reports(cfg):
    res, (t, p, v, a) = _plan_once(cfg)
    assert res.fallback == "none" and res.status == 1 and res.iterations > 0
    assert res.traj.stamp == t and res.traj.t0 == t and res.traj.degree == cfg.order + 1
    assert np.allclose(evaluate(res.traj, t), p, atol=1e-6)
    assert np.allclose(evaluate(res.traj, t, 1), v, atol=1e-6)
    assert set(res.timings_ms) >= {"prediction", "contraction", "build", "solve"}
    assert len(res.regions) == len(res.region_times) == 41
    # Control points, plus slacks: the map's first segment (no neighbours here: no others).
    assert 2 * cfg.spec.n_ctrl <= res.qp_vars <= 2 * cfg.spec.n_ctrl + 1


@pytest.mark.parametrize("cfg", [CFG2, CFG4])
def test_fallback_knots(monkeypatch, cfg):
    res, (t, p, v, a) = _plan_once(cfg, monkeypatch, fail=("solver",))
    assert res.fallback == "knots" and res.status == -2
    assert np.allclose(evaluate(res.traj, t), p, atol=1e-6)
    assert np.allclose(evaluate(res.traj, t, 1), v, atol=1e-6)
    knots = t + cfg.spec.knot_times()
    lims = cfg.limits
    for r, lim in enumerate(lims, start=1):
        vals = np.linalg.norm(evaluate(res.traj, knots[1:], r), axis=1)
        assert vals.max() <= lim + 1e-5


def test_hull_mode_falls_back_to_the_sampled_qp_then_to_the_knots():
    cfg = CFG4.updated(safety={"mode": "hull"})
    ok, (t, *_) = _plan_once(cfg)
    assert ok.fallback == "none"
    res, (t, p, v, a) = _plan_once(cfg, pytest.MonkeyPatch(), fail=("solver",))
    assert res.fallback == "samples" and res.status == -2
    assert np.allclose(evaluate(res.traj, t), p, atol=1e-6)
    ts = sample_times(t, cfg)[:: cfg.safety.dyn_stride]
    ts = ts[ts > t]
    for r, lim in enumerate(cfg.limits, start=1):  # limits at the samples (octagon inside)
        assert np.linalg.norm(evaluate(res.traj, ts, r), axis=1).max() <= lim + 1e-5
    res, _ = _plan_once(cfg, pytest.MonkeyPatch(), fail=("solver", "samples_solver"))
    assert res.fallback == "knots"


@pytest.mark.parametrize("cfg", [CFG2, CFG4])
def test_fallback_previous(monkeypatch, cfg):
    first, (t, p, v, a) = _plan_once(cfg)
    prev = Trajectory(
        stamp=t - 0.04, t0=t - 0.04, dt_knot=1.0, degree=cfg.order + 1, ctrl=first.traj.ctrl
    )
    # Make its state at t the one we plan from.
    p, v = evaluate(prev, t), evaluate(prev, t, 1)
    planner = Planner(cfg)
    for name in ("solver", "relaxed_solver"):
        monkeypatch.setattr(
            getattr(planner, name), "solve", lambda qp: SolveResult(None, -2, 3, 0.1)
        )
    res = planner.plan(
        t, p, v, evaluate(prev, t, 2), [Waypoint(p=np.array([6.0, 1.5]))], None, (), previous=prev
    )
    assert res.fallback == "previous"
    assert res.traj.stamp == t and res.traj.t0 == prev.t0
    assert np.allclose(res.traj.ctrl, prev.ctrl)


@pytest.mark.parametrize("cfg", [CFG2, CFG4])
def test_fallback_brake_is_within_limits(monkeypatch, cfg):
    res, (t, p, v, a) = _plan_once(cfg, monkeypatch, fail=("solver", "relaxed_solver"))
    assert res.fallback == "brake"
    assert np.allclose(evaluate(res.traj, t), p, atol=1e-6)
    assert np.allclose(evaluate(res.traj, t, 1), v, atol=1e-6)
    speed, acc = speed_acc(res.traj, t)
    assert speed.max() <= cfg.v_max_mps * 1.05 + 1e-6
    assert acc.max() <= cfg.a_max_mps2 * 1.05 + 1e-6
    assert speed[-1] < 1e-3


def test_previous_that_runs_into_a_new_neighbour_is_not_reused(monkeypatch):
    first, (t, p, v, a) = _plan_once(CFG2)
    prev = first.traj
    ahead = evaluate(prev, t + 1.0)

    class Parked:  # a neighbour standing on the previous plan
        radius_m = 0.3

        def predict(self, ts):
            return np.tile(ahead, (len(ts), 1))

        def newest_state(self):
            return t, ahead, np.zeros(2), np.zeros(2)

    planner = Planner(CFG2)
    for name in ("solver", "relaxed_solver"):
        monkeypatch.setattr(
            getattr(planner, name), "solve", lambda qp: SolveResult(None, -2, 3, 0.1)
        )
    res = planner.plan(
        t, p, v, a, [Waypoint(p=np.array([6.0, 1.5]))], None, [Parked()], previous=prev
    )
    assert res.fallback == "brake"


def test_really_infeasible_problem_falls_back_without_solver_tricks():
    # A timed waypoint behind the wall: the regions forbid it, both QPs are infeasible.
    res, (t, p, v, a) = _plan_once(CFG2, wps=[Waypoint(p=np.array([3.5, 0.0]), t=9.0)])
    assert res.fallback in ("previous", "brake") and res.status != 1
    assert np.allclose(evaluate(res.traj, t), p, atol=1e-6)


@pytest.mark.parametrize("cfg", [CFG2, CFG4])
@pytest.mark.parametrize("speed", [0.0, 0.7, 1.6])
def test_brake_trajectory(cfg, speed):
    v = np.array([speed, 0.3 * speed])
    traj = brake_trajectory(2.0, np.array([1.0, 1.0]), v, np.zeros(2), cfg)
    assert np.allclose(evaluate(traj, 2.0), [1.0, 1.0]) and np.allclose(evaluate(traj, 2.0, 1), v)
    s, acc = speed_acc(traj, 2.0)
    assert s.max() <= max(cfg.v_max_mps, np.hypot(*v)) * 1.05 + 1e-6
    assert acc.max() <= cfg.a_max_mps2 * 1.05 + 1e-6
    assert s[-1] < 1e-3


def test_misaligned_static_regions_are_matched_by_time():
    times = sample_times(1.0, CFG2)
    pts = np.c_[times, np.zeros_like(times)]
    regions = build_static_regions(pts, [[]] * len(times), 5.0, times_s=times)
    later = sample_times(1.1, CFG2)  # one grid step later
    aligned = align_regions(regions, times, later)
    assert np.allclose(aligned.t, later)
    assert np.allclose(aligned.p[:-1], pts[1:])  # shifted by one sample
    assert np.allclose(aligned.p[-1], pts[-1])  # beyond the end: the last one
    same = align_regions(list(regions), None, times)
    assert np.allclose(same.p, pts)


def test_an_impact_sized_acceleration_is_clamped_to_the_limit():
    # Odometry right after a contact: 12 m/s^2 against a 2.5 m/s^2 limit. Planning from it
    # exactly is infeasible under the jerk limit; the planner plans from the clamped value.
    planner = Planner(CFG4)
    t, p, v = 3.0, np.zeros(2), np.array([-0.38, -0.07])
    res = planner.plan(
        t, p, v, np.array([12.17, -0.2]), [Waypoint(p=np.array([-3.0, 0.0]))], None, ()
    )
    assert res.fallback == "none"
    a0 = evaluate(res.traj, t, 2)
    assert np.hypot(*a0) == pytest.approx(CFG4.a_max_mps2, rel=1e-4)
    assert np.allclose(
        a0 / np.hypot(*a0), np.array([12.17, -0.2]) / np.hypot(12.17, -0.2), atol=1e-4
    )


def test_gap_shares_split_by_closing_speed_and_add_up_to_the_whole_gap():
    from drho_agent.planning.planner import gap_shares

    pa, pb = np.array([0.0, 0.0]), np.array([2.0, 0.0])
    st = lambda p, v: (0.0, p, np.asarray(v, float), np.zeros(2))  # noqa: E731
    # Head-on at equal speeds, or both still: the even split.
    assert gap_shares(pa, [1.0, 0.0], [st(pb, [-1.0, 0.0])])[0] == pytest.approx(0.5)
    assert gap_shares(pa, [0.0, 0.0], [st(pb, [0.0, 0.0])])[0] == pytest.approx(0.5)
    # A fast robot closing on a slow one takes more, the slow one the complement.
    va, vb = np.array([1.0, 0.3]), np.array([-0.15, 0.1])
    sa = gap_shares(pa, va, [st(pb, vb)])[0]
    sb = gap_shares(pb, vb, [st(pa, va)])[0]
    assert 0.5 < sa <= 0.8 and sa + sb == pytest.approx(1.0)
    # Moving away does not earn a share; clipped at the floor.
    assert gap_shares(pa, [-1.0, 0.0], [st(pb, [2.0, 0.0])])[0] == pytest.approx(0.5)
    assert gap_shares(pa, [0.0, 0.0], [st(pb, [-3.0, 0.0])])[0] == pytest.approx(0.2)


def test_jerk_limited_robots_keep_more_margin_the_faster_they_go():
    from drho_agent.planning.planner import neighbour_margin

    assert neighbour_margin([1.0, 0.0], CFG2) == pytest.approx(CFG2.neighbours.margin_m)
    assert neighbour_margin([0.0, 0.0], CFG4) == pytest.approx(CFG4.neighbours.margin_m)
    m = neighbour_margin([0.6, 0.8], CFG4)  # 1 m/s, a_max 2.5, j_max 8
    assert m == pytest.approx(
        CFG4.neighbours.margin_m + CFG4.neighbours.jerk_margin_factor * 2.5 / 8.0
    )
    assert CFG4.neighbours.jerk_margin_factor == pytest.approx(
        1.0
    )  # the default (see neighbour_margin)


class _Standing:
    """A neighbour standing at ``p`` (the predict / newest_state protocol of a track). Its newest
    state is stamped ``t_s``; by default it is heard all the time (never older than the cycle)."""

    def __init__(self, p, radius_m: float, t_s: float = 1e9) -> None:
        self.p, self.radius_m, self.t_s = np.asarray(p, float), radius_m, t_s

    def predict(self, ts):
        return np.tile(self.p, (len(np.atleast_1d(ts)), 1))

    def newest_state(self):
        return self.t_s, self.p, np.zeros(2), np.zeros(2)


@pytest.mark.parametrize("hull_dyn,brakes", [("samples", True), ("hull", False)])
def test_a_jerk_limited_robot_at_speed_brakes_for_a_robot_standing_ahead(hull_dyn, brakes):
    # A firefly-like robot (order 4, hull mode) at 1.36 m/s, 1.4 m short of a standing 0.3 m
    # robot. With the dynamic limits on the spline's control points (hull) the plan cannot brake
    # within its 1 s knot spans and runs into it at full speed (measured: min plan separation
    # 0.22 m for 0.6 m of radii); with the limits at the samples it slows to ~0.6 m/s and keeps
    # clear.
    cfg = PlannerConfig.from_model(
        None,
        {
            "order": 4,
            "radius_m": 0.3,
            "v_max_mps": 1.5,
            "a_max_mps2": 2.5,
            "j_max_mps3": 8.0,
            "sensing_range_m": 5.0,
            "safety": {"mode": "hull", "hull_dyn": hull_dyn},
            "neighbours": {"yield_intrusion_m": 0.0},
        },
    )
    planner = Planner(cfg)
    p, v, a = np.zeros(2), np.array([1.36, 0.0]), np.zeros(2)
    wps = [Waypoint(p=np.array([6.0, 0.0]))]
    nb = _Standing([1.4, 0.05], 0.3)
    planner.plan(0.0, p, v, a, wps, None, [])  # the last plan: straight on, fast
    for _ in range(3):
        res = planner.plan(0.0, p, v, a, wps, None, [nb])
    t = np.linspace(0.0, 2.0, 41)
    sep = np.linalg.norm(evaluate(res.traj, t) - nb.p, axis=1)
    speed = np.linalg.norm(evaluate(res.traj, t, 1), axis=1)
    assert res.fallback in ("none", "yield")
    assert (sep.min() > 0.6) == brakes, sep.min()
    assert (speed.min() < 0.8) == brakes, speed.min()


@pytest.mark.parametrize("yield_m", [0.05, 0.0])
def test_a_plan_that_cannot_keep_its_share_of_a_gap_stops_pressing_on(yield_m):
    # Two robots stand 0.6 m apart, 0.6 m ahead across the last plan, which runs between them: a
    # 0.4 m disc cannot keep its share of either gap. Pressing on, the opposing rows' penalties
    # tie and the plan heads for the goal at speed; yielding, with rows around where it is and a
    # rest goal, it stops short of them.
    cfg = PlannerConfig(
        order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0
    ).updated(neighbours={"yield_intrusion_m": yield_m})
    planner = Planner(cfg)
    p, v, a = np.zeros(2), np.array([0.8, 0.0]), np.zeros(2)
    wps = [Waypoint(p=np.array([6.0, 0.0]))]
    planner.plan(0.0, p, v, a, wps, None, [])  # the last plan: straight on
    pair = [_Standing([0.6, 0.3], 0.2), _Standing([0.6, -0.3], 0.2)]
    seen = set()
    for _ in range(3):
        res = planner.plan(0.0, p, v, a, wps, None, pair)
        seen.add(res.fallback)
    # Once it has yielded, the last plan stops short, the rows along it agree, and the next
    # cycles plan the stop without yielding. Neighbour rows reach neighbour_horizon_s ahead:
    # the plan waits that long (past it, the plan is a hope the next cycles' rows revise).
    t_rows = cfg.neighbours.horizon_s
    x_rows = evaluate(res.traj, np.linspace(0.0, t_rows, 21))[:, 0]
    x_end = float(evaluate(res.traj, 4.0)[0])  # measured: 0.44 m yielding, 3.13 m pressing on
    if yield_m:
        assert "yield" in seen
        assert x_rows.max() < 0.6 - 0.2  # short of the pair
    else:
        assert seen == {"none"}
        assert x_rows.max() > 1.5 and x_end > 2.5


@pytest.mark.parametrize("horizon_s", [2.0, 0.0])
def test_neighbour_rows_reach_only_the_neighbour_horizon(horizon_s):
    # A robot standing 1.5 m ahead: its rows are in the regions of the first 2 s only (or of
    # the whole 4 s with the paper's setting, 0), and the plan stays clear of it while they hold.
    cfg = PlannerConfig(
        order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0
    ).updated(neighbours={"horizon_s": horizon_s})
    planner = Planner(cfg)
    p, v, a = np.zeros(2), np.zeros(2), np.zeros(2)
    wps = [Waypoint(p=np.array([6.0, 0.0]))]
    nb = _Standing([1.5, 0.0], 0.2)
    for _ in range(3):
        res = planner.plan(0.0, p, v, a, wps, None, [nb])
    has_row = np.any(res.regions.valid & (res.regions.src == SRC_NEIGHBOUR), axis=1)
    lead = res.regions.t - 0.0
    last = cfg.horizon_s if horizon_s <= 0 else horizon_s
    assert np.all(has_row[lead <= last + 1e-9]) and not np.any(has_row[lead > last + 1e-9])
    t = np.linspace(0.0, last, 41)
    assert np.linalg.norm(evaluate(res.traj, t) - nb.p, axis=1).min() > 0.4


def test_closing_speeds_are_signed_along_the_line_between_the_robots():
    from drho_agent.planning.planner import approach_speeds, closing_speeds

    st = lambda p, v: (0.0, np.asarray(p, float), np.asarray(v, float), np.zeros(2))  # noqa: E731
    out = closing_speeds(
        approach_speeds(
            [0.0, 0.0],
            [1.0, 0.0],
            [
                st([2.0, 0.0], [-0.5, 0.0]),
                st([2.0, 0.0], [2.0, 0.0]),
                st([0.0, 3.0], [1.0, 0.0]),
                st([0.0, 0.0], [0.0, 0.0]),
            ],
        )
    )
    assert out == pytest.approx([1.5, -1.0, 0.0, 0.0])


def test_rows_are_tilted_only_toward_neighbours_closing_in():
    # One neighbour comes head-on (its row tilted), one drives away ahead (its row plain).
    cfg = PlannerConfig(
        order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0
    ).updated(neighbours={"yield_intrusion_m": 0.0})

    class _Moving(_Standing):
        def __init__(self, p, v):
            super().__init__(p, 0.2)
            self.v = np.asarray(v, float)

        def predict(self, ts):
            return self.p + np.outer(np.atleast_1d(ts), self.v)

        def newest_state(self):
            return 0.0, self.p, self.v, np.zeros(2)

    planner = Planner(cfg)
    p, v = np.zeros(2), np.array([0.5, 0.0])
    wps = [Waypoint(p=np.array([6.0, 0.0]))]
    for nb, tilted in (
        (_Moving([1.5, 0.0], [-0.5, 0.0]), True),
        (_Moving([1.0, 0.0], [1.0, 0.0]), False),
    ):
        res = planner.plan(0.0, p, v, np.zeros(2), wps, None, [nb])
        k0 = res.regions.src[0] == SRC_NEIGHBOUR
        a = res.regions.A[0][k0 & res.regions.valid[0]][0]
        angle = float(np.arctan2(a[1], a[0]))
        assert angle == pytest.approx(-cfg.neighbours.tilt_rad if tilted else 0.0, abs=1e-6)


@pytest.mark.parametrize("cfg", [CFG2, CFG4])
def test_a_robot_parked_on_its_goal_holds_without_a_qp_and_the_qp_agrees(cfg):
    # At rest on the final waypoint, its last plan a hold there, a wall nearby and a neighbour
    # standing well clear: the cycle returns the hold without a QP, and the QP's own plan for
    # the same cycle (parking off) stays within the park tolerance of it over the horizon.
    goal = np.array([1.0, 0.5])
    wps = [Waypoint(p=goal)]
    t = 8.0
    times = sample_times(t, cfg)
    regions = build_static_regions(
        np.tile(goal, (len(times), 1)),
        [[Box([2.5, 0.5], [0.2, 1.0])]] * len(times),
        cfg.sensing_range_m,
        cfg.safety.max_obstacles,
        times_s=times,
    )
    nb = _Standing([3.0, -1.5], 0.2)
    from drho_agent.planning.planner import hold_trajectory

    prev = hold_trajectory(t - 0.04, goal, cfg)
    zero = np.zeros(2)
    parked = Planner(cfg).plan(
        t, goal, zero, zero, wps, regions, [nb], static_times=times, previous=prev
    )
    assert parked.fallback == "hold" and parked.status == 0
    assert parked.traj.stamp == t and np.allclose(parked.traj.ctrl, goal)
    assert len(parked.regions) == len(times)  # the static regions, for Diag
    off = cfg.updated(arrival={"park": False})
    qp = Planner(off).plan(
        t, goal, zero, zero, wps, regions, [nb], static_times=times, previous=prev
    )
    assert qp.fallback == "none" and qp.status == 1
    tt = np.linspace(t, t + cfg.horizon_s, 201)
    assert np.abs(evaluate(qp.traj, tt) - goal).max() < cfg.arrival.park_tol_m


@pytest.mark.parametrize(
    "case",
    ["moving", "off_goal", "neighbour_near", "old_plan_moves", "timed_end_velocity", "not_final"],
)
def test_a_robot_is_parked_only_at_rest_on_its_goal_with_no_neighbour_near(case):
    from drho_agent.planning.planner import hold_trajectory

    cfg = CFG2
    goal = np.array([0.0, 0.0])
    p, v = goal.copy(), np.zeros(2)
    wps = [Waypoint(p=goal)]
    prev = hold_trajectory(4.96, goal, cfg)
    tracks = [_Standing([1.0, 0.0], 0.2)]  # 0.6 m of free gap: clear
    if case == "moving":
        v = np.array([0.05, 0.0])
    elif case == "off_goal":
        p = goal + [0.03, 0.0]
        prev = hold_trajectory(4.96, p, cfg)
    elif case == "neighbour_near":
        tracks = [_Standing([0.55, 0.0], 0.2)]  # 0.15 m of free gap, inside the clearance
    elif case == "old_plan_moves":
        prev = Trajectory(
            stamp=4.96,
            t0=4.96,
            dt_knot=prev.dt_knot,
            degree=prev.degree,
            ctrl=prev.ctrl + np.linspace(0.0, 0.5, len(prev.ctrl))[:, None],
        )
    elif case == "timed_end_velocity":
        wps = [Waypoint(p=goal, v=np.array([0.5, 0.0]))]
    elif case == "not_final":
        wps = [Waypoint(p=goal), Waypoint(p=np.array([3.0, 0.0]))]
    hold = Planner(cfg).plan(
        5.0,
        goal,
        np.zeros(2),
        np.zeros(2),
        [Waypoint(p=goal)],
        None,
        [_Standing([1.0, 0.0], 0.2)],
        previous=hold_trajectory(4.96, goal, cfg),
    )
    assert hold.fallback == "hold"  # the reference case parks
    res = Planner(cfg).plan(5.0, p, v, np.zeros(2), wps, None, tracks, previous=prev)
    assert res.fallback != "hold"


class _Driving:
    """A neighbour at ``p0`` at ``t0_s`` driving at constant ``v`` (the track protocol)."""

    def __init__(self, p0, v, radius_m: float, t0_s: float = 0.0) -> None:
        self.p0, self.v = np.asarray(p0, float), np.asarray(v, float)
        self.radius_m, self.t0_s = radius_m, t0_s

    def predict(self, ts):
        return self.p0 + np.outer(np.atleast_1d(ts) - self.t0_s, self.v)

    def newest_state(self):
        return self.t0_s, self.p0, self.v, np.zeros(2)


@pytest.mark.parametrize("hold", [True, False])
def test_a_robot_at_its_goal_is_not_pushed_by_a_neighbour_predicted_through_it(hold):
    # A robot resting on its goal; a neighbour 1.5 m off drives straight at it at 1 m/s. Its
    # extrapolated path runs through the robot; held where it would first touch (the neighbour
    # plans too and keeps its share of the gap), the robot stays put instead of backing away.
    cfg = PlannerConfig(radius_m=0.2).updated(
        neighbours={"hold_at_contact": hold, "yield_intrusion_m": 0.0}
    )
    t, p = 5.0, np.zeros(2)
    nb = _Driving([1.5, 0.0], [-1.0, 0.0], 0.2, t)
    res = Planner(cfg).plan(
        t,
        p,
        np.zeros(2),
        np.zeros(2),
        [Waypoint(p=p.copy())],
        None,
        [nb],
        previous=hold_trajectory(t - 0.04, p, cfg),
    )
    assert res.fallback == "none"  # no park: the neighbour is predicted within its clearance
    moved = np.max(np.linalg.norm(evaluate(res.traj, t + np.linspace(0.0, 2.0, 21)) - p, axis=1))
    if hold:
        assert moved < 0.05
    else:
        assert moved > 0.2  # the paper's prediction pushes it away (why the hold exists)


def test_a_follower_keeps_clear_of_where_the_robot_ahead_would_be_if_it_braked():
    # Both at 1 m/s along x, the neighbour (radius 0.2) 0.75 m ahead. Against its prediction
    # alone the follower keeps about its speed. Swept back to where the neighbour would stop
    # braking at 2.5 m/s^2 (0.2 m on, at 0.4 s), the follower's rows hold it to 0.36 m at 0.5 s
    # instead of 0.6 m, and it slows.
    t, p, v = 5.0, np.zeros(2), np.array([1.0, 0.0])
    nb = _Driving([0.75, 0.0], [1.0, 0.0], 0.2, t)
    wps = [Waypoint(p=np.array([20.0, 0.0]))]
    ahead = {}
    for brake in (0.0, 2.5):
        cfg = PlannerConfig(radius_m=0.2).updated(
            neighbours={"brake_mps2": brake, "yield_intrusion_m": 0.0}
        )
        res = Planner(cfg).plan(t, p, v, np.zeros(2), wps, None, [nb])  # rows from here
        assert res.fallback == "none"
        ahead[brake] = float(evaluate(res.traj, t + 0.5)[0])
    assert ahead[0.0] > 0.45
    assert ahead[2.5] < ahead[0.0] - 0.05


def test_a_neighbour_heard_from_long_ago_is_given_more_room():
    from drho_agent.planning.planner import stale_margin

    cfg = CFG2.updated(neighbours={"yield_intrusion_m": 0.0})
    assert stale_margin(0.04, cfg) == 0.0  # one broadcast period: fresh, as in lockstep
    assert stale_margin(0.45, cfg) == pytest.approx(0.5 * 2.5 * 0.4**2)
    # A robot standing just off the line: its newest state 0.45 s old (delayed, or lost since)
    # keeps the plan further off than a fresh one over the rows' horizon.
    wps = [Waypoint(p=np.array([6.0, 0.0]))]
    ts = np.linspace(0.0, cfg.neighbours.horizon_s, 61)
    room = {}
    for age in (0.0, 0.45):
        nb = _Standing([1.5, 0.45], 0.2, t_s=-age)
        res = Planner(cfg).plan(
            0.0, np.zeros(2), np.array([0.5, 0.0]), np.zeros(2), wps, None, [nb]
        )
        room[age] = float(np.min(np.hypot(*(evaluate(res.traj, ts) - nb.p).T)))
    assert room[0.45] > room[0.0] + 0.1
