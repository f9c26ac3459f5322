"""The B-spline QP (pure builder) and its PIQP adapter."""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.planning.bspline import SplineSpec, segment_of
from drho_agent.planning.qp import QP, PlanProblem, build_qp
from drho_agent.planning.regions import SRC_NEIGHBOUR, RegionSet, build_static_regions, contract
from drho_agent.planning.solver import STATUS_INVALID, STATUS_SOLVED, QPSolver
from drho_agent.tracking.robot_size import footprint
from protocol import Trajectory, evaluate
from protocol.geometry import Box, Circle, Triangle

OCT = np.cos(np.pi / 8)
DIRS = np.array(
    [[1.0, 0.0], [0.0, 1.0], [np.sqrt(0.5), np.sqrt(0.5)], [np.sqrt(0.5), -np.sqrt(0.5)]]
)


def scene(order: int):
    """A robot at the origin moving right, a cluttered map, two neighbours, a goal ahead."""
    obstacles = [
        Box([2.2, 1.2], [0.6, 0.3], 0.2),
        Circle([1.8, -1.0], 0.4),
        Triangle([[3.5, -0.2], [4.2, 0.4], [3.6, 0.8]]),
        Circle([-1.0, 1.0], 0.3),
    ]
    t0 = 10.02
    times = np.ceil(t0 / 0.1 - 1e-9) * 0.1 + 0.1 * np.arange(41)
    v0 = np.array([0.4, 0.1])
    pts = np.zeros((41, 2)) + v0 * np.minimum(times - t0, 1.5)[:, None]  # a plausible previous plan
    static = build_static_regions(pts, [obstacles] * 41, 5.0, times_s=times)
    nb_c = np.stack(
        [
            np.array([2.5, -2.0]) + np.outer(times - t0, [0.0, 0.5]),
            np.array([-1.5, -1.5]) + np.outer(times - t0, [0.2, 0.0]),
        ]
    )
    regions = contract(static, nb_c, [footprint([0.2]), footprint([0.14, 0.18, 0.19])], 0.2)
    init = np.array([[0.0, 0.0], v0, [0.1, 0.0]])[: min(order, 3)]
    lims = (1.0, 2.0) + ((8.0,) if order >= 3 else ())
    return obstacles, times, regions, init, lims, t0


def problem(order, region_mode="samples", dyn_mode="samples", **kw):
    obstacles, times, regions, init, lims, t0 = scene(order)
    pb = PlanProblem(
        spec=SplineSpec(order + 1, 4, 1.0),
        t0_s=t0,
        init=init,
        limits=lims,
        sample_t_s=times,
        regions=regions,
        region_mode=region_mode,
        dyn_mode=dyn_mode,
        order=order,
        goals=[(t0 + 4.0, np.array([6.0, 0.5]), 10.0)],
        obs_weight=1.0,
        ref_speed_mps=np.full(41, 0.4),
        **kw,
    )
    return pb, obstacles


def solve(pb: PlanProblem) -> tuple[Trajectory, QP]:
    qp = build_qp(pb)
    res = QPSolver().solve(qp)
    assert res.status == STATUS_SOLVED, res
    traj = Trajectory(
        stamp=pb.t0_s, t0=pb.t0_s, dt_knot=pb.spec.dt_s, degree=pb.spec.degree, ctrl=qp.ctrl(res.x)
    )
    return traj, qp


@pytest.mark.parametrize("order", [2, 4])
def test_samples_mode_meets_every_constraint_at_the_samples(order):
    pb, _ = problem(order, waypoints=[])
    t_w, p_w = pb.t0_s + 2.5, np.array([1.1, 0.2])
    pb.waypoints = [(t_w, p_w, np.array([0.5, 0.0]))]
    assert all(reg.contains(p_w) for reg in pb.regions)  # a reachable, safe waypoint
    traj, qp = solve(pb)
    # Initial state.
    for r in range(pb.init.shape[0]):
        assert np.allclose(evaluate(traj, pb.t0_s, r), pb.init[r], atol=1e-5)
    # Waypoint (position and velocity).
    assert np.allclose(evaluate(traj, t_w), p_w, atol=1e-5)
    assert np.allclose(evaluate(traj, t_w, 1), [0.5, 0.0], atol=1e-5)
    # Every region row at its sample time (including the rows the builder left out as
    # unreachable: they must hold anyway).
    for t_k, reg in zip(pb.sample_t_s, pb.regions, strict=True):
        x = evaluate(traj, t_k)
        assert np.all(reg.A @ x <= reg.b_safe + 1e-5)
    # Dynamic limits at the constrained samples (every dyn_stride-th).
    t_dyn = pb.sample_t_s[:: pb.dyn_stride]
    for r, lim in enumerate(pb.limits, start=1):
        vals = evaluate(traj, t_dyn[t_dyn > pb.t0_s], r)
        assert np.max(np.abs(vals @ DIRS.T)) <= lim * OCT + 1e-5
    assert qp.meta["rows_region"] < qp.meta["rows_region_total"]  # unreachable rows dropped


@pytest.mark.parametrize("order", [2, 4])
@pytest.mark.parametrize("hull_samples", [0, 1])
def test_hull_mode_is_safe_and_within_limits_on_a_dense_grid(order, hull_samples):
    pb, obstacles = problem(order, region_mode="hull", dyn_mode="hull", hull_samples=hull_samples)
    traj, _ = solve(pb)
    spec = pb.spec
    dense = pb.t0_s + np.linspace(0.0, spec.horizon_s, 801)
    seg_dense = segment_of(spec, dense - pb.t0_s)
    seg_k = segment_of(spec, pb.sample_t_s - pb.t0_s)
    x = evaluate(traj, dense)
    for j in range(spec.n_seg):
        xs = x[seg_dense == j]
        ks = np.flatnonzero(seg_k == j)
        if j == 0:  # the first segment: map rows at its samples
            xs, ks_used = evaluate(traj, pb.sample_t_s[ks]), ks
            for xk, k in zip(xs, ks_used, strict=True):
                reg = pb.regions[k]
                static = reg.src != SRC_NEIGHBOUR
                assert np.all(reg.A[static] @ xk <= reg.b_safe[static] + 1e-5)
            continue
        for k in ks if hull_samples == 0 else ks[len(ks) // 2 : len(ks) // 2 + 1]:
            reg = pb.regions[k]
            static = reg.src != SRC_NEIGHBOUR
            assert np.all(xs @ reg.A[static].T <= reg.b_safe[static] + 1e-5)
    # Clear of every obstacle by the robot radius, everywhere, not just at the samples.
    for obs in obstacles:
        assert np.min(obs.signed_distance_many(x)) >= pb.own_radius_m - 1e-5
    for r, lim in enumerate(pb.limits, start=1):
        vals = evaluate(traj, dense, r)
        assert np.max(np.abs(vals @ DIRS.T)) <= lim * OCT + 1e-5
    # Neighbour rows hold at their samples.
    for t_k, reg in zip(pb.sample_t_s, pb.regions, strict=True):
        nb = reg.src == SRC_NEIGHBOUR
        assert np.all(reg.A[nb] @ evaluate(traj, t_k) <= reg.b_safe[nb] + 1e-5)
    for r in range(pb.init.shape[0]):
        assert np.allclose(evaluate(traj, pb.t0_s, r), pb.init[r], atol=1e-5)


def test_knots_mode_limits_only_at_the_knots():
    pb, _ = problem(2, dyn_mode="knots")
    traj, qp = solve(pb)
    knots = pb.t0_s + pb.spec.knot_times()
    for r, lim in enumerate(pb.limits, start=1):
        vals = evaluate(traj, knots[1:] if r == 1 else knots, r)
        assert np.max(np.abs(vals @ DIRS.T)) <= lim * OCT + 1e-5
    assert qp.meta["rows_dyn"] <= 2 * 4 * len(knots)


def test_goal_and_end_velocity_terms_pull_the_plan():
    spec = SplineSpec(3, 4, 1.0)
    pb = PlanProblem(
        spec=spec,
        t0_s=0.0,
        init=np.zeros((2, 2)),
        limits=(1.0, 2.0),
        goals=[(2.0, np.array([1.0, 0.5]), 50.0), (4.0, np.array([1.0, 0.5]), 50.0)],
        end_velocity=(np.zeros(2), 10.0),
        region_mode="none",
    )
    traj, _ = solve(pb)
    assert np.allclose(evaluate(traj, 2.0), [1.0, 0.5], atol=0.05)
    assert np.allclose(evaluate(traj, 4.0), [1.0, 0.5], atol=0.02)
    assert np.hypot(*evaluate(traj, 4.0, 1)) < 0.05


def test_state_above_the_limit_is_allowed_to_come_down():
    # Moving at 1.3 m/s with a 1 m/s limit (pushed): still solvable, and decelerating.
    spec = SplineSpec(3, 4, 1.0)
    pb = PlanProblem(
        spec=spec,
        t0_s=0.0,
        init=np.array([[0.0, 0.0], [1.3, 0.0]]),
        limits=(1.0, 2.0),
        sample_t_s=0.1 * np.arange(41),
        goals=[(4.0, np.array([8.0, 0.0]), 10.0)],
        region_mode="none",
    )
    traj, _ = solve(pb)
    speed = np.linalg.norm(evaluate(traj, np.linspace(0.2, 4.0, 20), 1), axis=1)
    assert speed[0] < 1.3 and speed[-1] <= 1.0 + 1e-3


# ---- the adapter --------------------------------------------------------------------------


def tiny_qp(n_rows: int = 3, shift: float = 0.0) -> QP:
    spec = SplineSpec(1, 1, 1.0)
    G = np.vstack([np.eye(4)[: min(n_rows, 4)], np.ones((max(0, n_rows - 4), 4))])
    return QP(
        P=np.eye(4),
        c=np.array([-1.0, -2.0, 0.5, shift]),
        A=np.zeros((0, 4)),
        b=np.zeros(0),
        G=G,
        h_l=np.full(n_rows, -np.inf),
        h_u=np.full(n_rows, 1.5),
        x_l=None,
        x_u=None,
        spec=spec,
        t0_s=0.0,
        origin=np.zeros(2),
    )


def test_adapter_sets_up_once_and_updates_on_the_same_structure():
    s = QPSolver()
    r1 = s.solve(tiny_qp())
    r2 = s.solve(tiny_qp(shift=-3.0))
    assert r1.solved and r2.solved
    assert np.allclose(r1.x, [1.0, 1.5, -0.5, 0.0], atol=1e-5)
    assert np.isclose(r2.x[3], 3.0, atol=1e-5)
    assert (s.setups, s.updates) == (1, 1)
    s.solve(tiny_qp(n_rows=5))  # structure changed: a fresh setup, never a wrong-size update
    assert s.setups == 2


def test_adapter_pads_rows_to_keep_updating():
    s = QPSolver(pad_to=8)
    xs = [s.solve(tiny_qp(n_rows=n)).x for n in (3, 4, 5, 6)]
    assert s.setups == 1 and s.updates == 3
    ref = [QPSolver().solve(tiny_qp(n_rows=n)).x for n in (3, 4, 5, 6)]
    for a, b in zip(xs, ref, strict=True):
        assert np.allclose(a, b, atol=1e-5)


def test_adapter_rejects_bad_shapes_and_values_without_calling_piqp():
    s = QPSolver()
    bad = tiny_qp()
    bad.h_u = np.ones(2)
    r = s.solve(bad)
    assert r.status == STATUS_INVALID and r.x is None and "G/h" in r.message
    nan = tiny_qp()
    nan.P = nan.P.copy()
    nan.P[0, 0] = np.nan
    assert s.solve(nan).status == STATUS_INVALID
    crossed = tiny_qp()
    crossed.h_l = np.full(3, 2.0)
    assert s.solve(crossed).status == STATUS_INVALID
    assert s.setups == 0
    assert s.solve(tiny_qp()).solved  # still usable


def test_adapter_reports_infeasible_problems():
    qp = tiny_qp(n_rows=3)
    qp.A = np.array([[1.0, 0.0, 0.0, 0.0]])
    qp.b = np.array([3.0])  # x0 = 3 but x0 <= 1.5
    r = QPSolver().solve(qp)
    assert r.status == -2 and r.x is None


@pytest.mark.parametrize("order,mode", [(2, "samples"), (4, "hull")])
def test_soft_rows_return_the_hard_solution_when_it_exists(order, mode):
    dyn = "hull" if mode == "hull" else "samples"
    hard, _ = solve(problem(order, region_mode=mode, dyn_mode=dyn)[0])
    soft, qp = solve(
        problem(
            order, region_mode=mode, dyn_mode=dyn, nb_slack_weight=1000.0, map_slack_weight=10000.0
        )[0]
    )
    assert 1 <= qp.meta["slack_vars"] <= 2 * qp.spec.n_seg
    dense = hard.t0 + np.linspace(0.0, 4.0, 81)
    assert np.max(np.abs(evaluate(hard, dense) - evaluate(soft, dense))) < 1e-3


@pytest.mark.parametrize("order,mode", [(2, "samples"), (4, "hull")])
def test_soft_map_rows_turn_an_infeasible_start_into_the_least_intrusion(order, mode):
    # The robot already 5 cm past a map row of the first samples' regions and moving deeper
    # (pushed off its plan): hard rows are infeasible; soft ones give a plan that intrudes at
    # most by the cap, turns back and meets every row later in the horizon.
    pb, _ = problem(order, region_mode=mode, dyn_mode="samples")
    a = np.array([[1.0, 0.0]])
    pb.regions = list(pb.regions)
    for reg in pb.regions[:8]:
        reg.A, reg.b = np.r_[reg.A, a], np.r_[reg.b, -0.05]
        reg.src, reg.shrink = np.r_[reg.src, 0].astype(np.uint8), np.r_[reg.shrink, 0.0]
    assert QPSolver().solve(build_qp(pb)).status == -2
    pb.map_slack_weight = 10000.0
    pb.map_slack_max_m = 0.25  # jerk-limited braking from 0.4 m/s alone goes ~0.14 m past it
    traj, qp = solve(pb)
    assert qp.meta["slack_vars"] == 1  # map rows are soft on the first segment only
    x = evaluate(traj, pb.sample_t_s)
    viol = np.array(
        [np.max(reg.A @ xk - reg.b_safe) for reg, xk in zip(pb.regions, x, strict=True)]
    )
    assert np.all(viol[:8] <= pb.map_slack_max_m + 1e-4)
    assert np.all(viol[10:] <= 1e-4)  # the next segments meet every row
    assert viol[7] < np.max(viol[:8])  # it turns back


def test_an_impossible_neighbour_row_does_not_loosen_the_others_of_the_first_second():
    # Sample 8 (0.8 s ahead) asks for x <= -1 m, out of braking reach; sample 3 asks for
    # y <= -0.01 m (the plan would pass at -0.0004 m), which the state can meet. Each sample of
    # the first second has its own slack, so the impossible row costs its own intrusion and the
    # possible one still holds (with one slack per segment it was ignored).
    pb, _ = problem(2, nb_slack_weight=1000.0)
    pb.regions = list(pb.regions)
    for k, (a, b) in ((8, ([1.0, 0.0], -1.0)), (3, ([0.0, 1.0], -0.01))):
        reg = pb.regions[k]
        reg.A, reg.b = np.r_[reg.A, [a]], np.r_[reg.b, b]
        reg.src = np.r_[reg.src, SRC_NEIGHBOUR].astype(np.uint8)
        reg.shrink = np.r_[reg.shrink, 0.0]
    traj, qp = solve(pb)
    x3, x8 = evaluate(traj, pb.sample_t_s[3]), evaluate(traj, pb.sample_t_s[8])
    assert x8[0] > -1.0 + 0.3  # the impossible row is intruded ...
    assert x3[1] <= -0.01 + 1e-4  # ... and buys no leeway for the possible one


@pytest.mark.parametrize("modes", [("samples", "samples"), ("hull", "hull"), ("samples", "knots")])
def test_cached_blocks_do_not_leak_into_the_qp(modes):
    """build_qp returns fresh arrays: changing one QP in place changes neither the caches nor the
    next build of the same problem."""
    pb, _ = problem(
        4, *modes, nb_slack_weight=1000.0, map_slack_weight=1e4, end_velocity=(np.zeros(2), 2.0)
    )
    first = build_qp(pb)
    assert first.meta["slack_vars"] > 0
    ref = {k: getattr(first, k).copy() for k in ("P", "c", "A", "b", "G", "h_l", "h_u")}
    for k in ref:
        getattr(first, k)[...] = 7.0
    again = build_qp(pb)
    for k, v in ref.items():
        assert np.array_equal(getattr(again, k), v)


def test_end_time_insertion_is_numpys_unique():
    from drho_agent.planning.qp import _with_end

    rng = np.random.default_rng(0)
    for _ in range(200):
        t = np.sort(rng.choice(np.arange(0.0, 4.4, 0.1), int(rng.integers(1, 30)), replace=False))
        for end in (4.0, float(t[-1]), float(t[0]) - 0.05, 0.05 + float(t[len(t) // 2])):
            assert np.array_equal(_with_end(t, end), np.unique(np.append(t, end)))
    t = np.array([0.3, 0.1, 0.1, 0.2])  # not increasing: numpy's own
    assert np.array_equal(_with_end(t, 0.2), np.unique(np.append(t, 0.2)))


def test_slack_layout_numbers_groups_like_unique():
    from drho_agent.planning.qp import _slack_layout

    rng = np.random.default_rng(1)
    for _ in range(100):
        g1 = rng.integers(0, 12, int(rng.integers(1, 20)))
        g2 = np.zeros(int(rng.integers(1, 5)), int)
        groups = [
            (1000.0, (np.arange(len(g1)), g1), 10.0),
            (1e4, (100 + np.arange(len(g2)), g2), 0.1),
        ]
        r_i, c_i, w, caps = _slack_layout(groups, 20)
        u1, inv1 = np.unique(g1, return_inverse=True)
        assert np.array_equal(c_i[: len(g1)], 20 + inv1)
        assert np.array_equal(c_i[len(g1) :], np.full(len(g2), 20 + len(u1)))
        assert np.array_equal(w, np.r_[np.full(len(u1), 1000.0), 1e4])
        assert np.array_equal(caps, np.r_[np.full(len(u1), 10.0), 0.1])
        assert np.array_equal(r_i, np.r_[np.arange(len(g1)), 100 + np.arange(len(g2))])


def test_hull_vertices_are_convexhulls():
    from scipy.spatial import ConvexHull

    from drho_agent.planning.qp import _hull_vertices_2d

    rng = np.random.default_rng(2)
    for k in range(300):
        pts = rng.normal(size=(int(rng.integers(3, 30)), 2))
        if k % 3 == 1:
            pts = np.repeat(pts[: max(1, len(pts) // 3)], 3, axis=0)  # duplicates
        if k % 3 == 2:
            pts = rng.integers(-2, 3, pts.shape).astype(float)  # collinear points
        pts = np.vstack([pts, np.zeros((1, 2))])
        try:
            ref = ConvexHull(pts).vertices
        except Exception as exc:  # degenerate: the same qhull error
            with pytest.raises(type(exc)):
                _hull_vertices_2d(pts)
            continue
        assert np.array_equal(_hull_vertices_2d(pts), ref)


def test_an_impossible_row_toward_one_neighbour_does_not_loosen_another_neighbours_rows():
    # Second segment (samples 10-19): neighbour column A asks for x <= -5 m at sample 12, out of
    # reach (the plan backs off as far as it can, ending near y = -0.2 m); neighbour column B asks
    # for y >= 0.1 m at sample 14, which the plan can meet while backing off. Slacks are per
    # neighbour, so A's intrusion does not pay for B's (with one slack for every neighbour row of
    # the segment, B's row came for free: y = -0.22 m at sample 14).
    pb, _ = problem(2, nb_slack_weight=1000.0)
    base = RegionSet.from_regions(pb.regions)
    n_k, n_r = base.b.shape

    def pad(x, fill):  # two more row slots per region
        return np.concatenate([x, np.full((n_k, 2) + x.shape[2:], fill, x.dtype)], 1)

    A, b = pad(base.A, 0.0), pad(base.b, 0.0)
    src, valid, shrink = pad(base.src, SRC_NEIGHBOUR), pad(base.valid, False), pad(base.shrink, 0.0)
    A[12, n_r], b[12, n_r], valid[12, n_r] = [1.0, 0.0], -5.0, True
    A[14, n_r + 1], b[14, n_r + 1], valid[14, n_r + 1] = [0.0, -1.0], -0.1, True
    pb.regions = RegionSet(base.t, base.p, A, b, src, valid, shrink)
    traj, qp = solve(pb)
    x12, x14 = evaluate(traj, pb.sample_t_s[12]), evaluate(traj, pb.sample_t_s[14])
    assert x12[0] > -5.0 + 1.0  # the impossible row is intruded ...
    assert x14[1] >= 0.1 - 1e-4  # ... and the other neighbour's still holds


@pytest.mark.parametrize("n_dirs", [2, 4, 8])
def test_limit_reach_is_the_polygon_of_the_limit_rows(n_dirs):
    # Along every direction, the largest vector the limit rows let through (found by a line
    # search against the rows themselves) has the length limit_reach says; the inscribed
    # polygons touch the norm limit at their vertices and lose cos(pi / 2n) on their faces.
    from drho_agent.planning.qp import _dirs, limit_reach

    dirs, fac = _dirs(n_dirs)
    reach = []
    for th in np.linspace(0.0, 2 * np.pi, 1441):  # every 0.25 deg: vertices and faces
        u = np.array([np.cos(th), np.sin(th)])
        longest = fac / np.abs(dirs @ u).max()
        assert np.abs(dirs @ (u * longest)).max() == pytest.approx(fac)
        assert limit_reach(n_dirs, u) == pytest.approx(longest)
        reach.append(longest)
    if n_dirs == 2:
        assert max(reach) == pytest.approx(np.sqrt(2.0), abs=1e-3) and min(reach) == 1.0
    else:
        assert max(reach) == pytest.approx(1.0, abs=1e-3)
        assert min(reach) == pytest.approx(np.cos(np.pi / (2 * n_dirs)))
    turned = limit_reach(n_dirs, [1.0, 0.0], yaw_rad=np.pi / (2 * n_dirs))
    assert turned == pytest.approx(1.0 if n_dirs > 2 else np.sqrt(2.0))


def test_a_sixteen_gon_limit_lets_a_run_along_an_octagon_face_go_faster():
    from drho_agent.planning.planner import Planner, PlannerConfig
    from protocol import Waypoint, evaluate

    top = {}
    for n_dirs in (4, 8):
        cfg = PlannerConfig(
            order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0
        ).updated(safety={"limit_dirs": n_dirs})
        res = Planner(cfg).plan(
            0.0, np.zeros(2), np.zeros(2), np.zeros(2), [Waypoint(p=np.array([6.0, 0.0]))], None, []
        )
        speed = np.linalg.norm(evaluate(res.traj, np.linspace(0.0, 4.0, 801), 1), axis=1)
        assert speed.max() <= 1.0 + 1e-6
        top[n_dirs] = float(speed.max())
    assert top[4] < np.cos(np.pi / 8) + 1e-3 < np.cos(np.pi / 16) - 0.03 < top[8]
