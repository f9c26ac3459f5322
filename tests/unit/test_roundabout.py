"""Roundabouts: meeting points, the ring, the clockwise tangent, and the planner's pull."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drho_agent.planning.planner import GoalTerms, PlannerConfig, _add_roundabout
from drho_agent.planning.roundabout import (
    meeting_points,
    ring_radius_m,
    roundabout_direction,
    tangent_direction,
)
from protocol import Waypoint

CFG = PlannerConfig(order=2, radius_m=0.2, v_max_mps=1.0, a_max_mps2=2.0, sensing_range_m=5.0)


def _circle(n: int, r: float = 4.0):
    """n robots on a circle of radius r, each heading for its antipode at 1 m/s."""
    ang = 2 * np.pi * np.arange(n) / n
    p = r * np.stack([np.cos(ang), np.sin(ang)], 1)
    return p, -p / r


def _nb(*rows):
    """Neighbour rows (p, v, radius) as the arrays meeting_points takes."""
    return (
        np.array([r[0] for r in rows], float).reshape(-1, 2),
        np.array([r[1] for r in rows], float).reshape(-1, 2),
        np.array([r[2] for r in rows], float),
    )


def _cross(a, b) -> float:
    return float(a[0] * b[1] - a[1] * b[0])


def test_a_head_on_neighbour_meets_halfway_and_one_parting_or_beside_does_not():
    u = np.array([1.0, 0.0])
    pts = meeting_points([0, 0], u, 1.0, 0.2, *_nb(([4.0, 0.0], [-1.0, 0.0], 0.2)), 3.0, 0.3)
    assert pts.shape == (1, 2) and np.allclose(pts[0], [2.0, 0.0])
    parting = ([-2.0, 0.0], [-1.0, 0.0], 0.2)  # behind, driving away
    beside = ([0.0, 1.5], [1.0, 0.0], 0.2)  # alongside at the same speed: no relative motion
    passing_wide = ([4.0, 1.0], [-1.0, 0.0], 0.2)  # 1.0 m apart at closest: > 0.2+0.2+0.3
    assert (
        len(meeting_points([0, 0], u, 1.0, 0.2, *_nb(parting, beside, passing_wide), 3.0, 0.3)) == 0
    )


def test_a_meeting_beyond_the_horizon_counts_only_if_still_close_at_its_end():
    u = np.array([1.0, 0.0])
    far = ([10.0, 0.0], [-1.0, 0.0], 0.2)  # would meet at 5 s, 6 m apart at 2 s
    assert len(meeting_points([0, 0], u, 1.0, 0.2, *_nb(far), 2.0, 0.3)) == 0
    assert len(meeting_points([0, 0], u, 1.0, 0.2, *_nb(far), 5.0, 0.3)) == 1


def test_the_ring_has_room_for_everyone_and_never_less_than_one_robot():
    assert ring_radius_m(16, 0.2, 0.4) == pytest.approx(16 * 0.8 / (2 * math.pi))
    assert ring_radius_m(16, 0.2, 0.4) * 2 * math.pi >= 16 * 0.8 - 1e-12
    assert ring_radius_m(1, 0.2, 0.4) == pytest.approx(0.4)


def test_the_tangent_keeps_the_centre_on_the_right():
    p, target, centre = np.array([-4.0, 0.0]), np.array([4.0, 0.0]), np.zeros(2)
    d = tangent_direction(p, target, centre, 1.5)
    assert d is not None and np.hypot(*d) == pytest.approx(1.0)
    assert _cross(d, centre - p) < 0  # the centre lies to the right of the heading
    # tangent: the line from p along d passes the centre at exactly the ring's radius
    assert abs(_cross(d, centre - p)) == pytest.approx(1.5)
    # inside the ring: the clockwise tangential direction
    d_in = tangent_direction([0.0, 1.0], [0.0, -4.0], centre, 1.5)
    assert np.allclose(d_in, [1.0, 0.0])


@pytest.mark.parametrize(
    "p,target",
    [
        ([-4.0, 0.0], [-4.0, 4.0]),  # the run misses the ring
        ([2.0, 0.0], [4.0, 0.0]),  # the centre is behind
        ([-4.0, 0.0], [-2.0, 0.0]),  # the run ends before the ring
    ],
)
def test_nothing_to_go_round_gives_none(p, target):
    assert tangent_direction(p, target, [0.0, 0.0], 1.0) is None


def test_a_circle_swap_goes_round_the_middle_all_the_same_way():
    p, v = _circle(16)
    dirs = []
    for i in range(16):
        nbs = _nb(*[(p[j], v[j], 0.2) for j in range(16) if j != i])
        d = roundabout_direction(p[i], -p[i], 1.0, 0.2, *nbs, 5.0, 0.3, 0.4, 2)
        assert d is not None
        dirs.append(d)
    # every robot keeps the middle on its right, by the same angle (the layout's symmetry)
    turn = [_cross(d, -p[i]) / 4.0 for i, d in enumerate(dirs)]
    assert all(x < 0 for x in turn)
    assert np.ptp(turn) < 1e-9


def test_one_conflict_is_below_the_default_threshold():
    nbs = _nb(([4.0, 0.0], [-1.0, 0.0], 0.2))
    assert roundabout_direction([0, 0], [8, 0], 1.0, 0.2, *nbs, 3.0, 0.3, 0.4, 2) is None
    assert roundabout_direction([0, 0], [8, 0], 1.0, 0.2, *nbs, 3.0, 0.3, 0.4, 1) is not None


def _add(terms, t_now, p, target, tracks):
    """The planner's call: each track's newest state and radius."""
    return _add_roundabout(
        terms,
        t_now,
        p,
        target,
        [tr.newest_state() for tr in tracks],
        np.array([tr.radius_m for tr in tracks]),
        CFG,
    )


class _Moving:
    """A neighbour track: newest state at ``t_s`` (the protocol the planner reads)."""

    def __init__(self, p, v, t_s: float, radius_m: float = 0.2) -> None:
        self.p, self.v = np.asarray(p, float), np.asarray(v, float)
        self.t_s, self.radius_m = t_s, radius_m

    def newest_state(self):
        return self.t_s, self.p, self.v, np.zeros(2)


def test_the_planner_adds_one_pull_along_the_tangent_in_a_crowd():
    p, v = _circle(16)
    tracks = [_Moving(p[j], v[j], 0.0) for j in range(1, 16)]
    terms = GoalTerms()
    assert _add(terms, 0.0, p[0], Waypoint(p=-p[0]), tracks)
    ((t, q, w),) = terms.goals
    assert t == pytest.approx(CFG.roundabout.lead_s) and w == CFG.roundabout.weight
    step = q - p[0]
    assert np.hypot(*step) == pytest.approx(CFG.roundabout.lead_s * CFG.v_max_mps)
    assert _cross(step, -p[0]) < 0  # the middle on the right


def test_the_planner_adds_nothing_near_the_waypoint_alone_or_for_a_broken_state():
    p, v = _circle(16)
    tracks = [_Moving(p[j], v[j], 0.0) for j in range(1, 16)]
    near = Waypoint(p=p[0] + [-0.5, 0.0])  # inside roundabout_min_dist_m
    assert not _add(GoalTerms(), 0.0, p[0], near, tracks)
    lone = [_Moving([0.0, 6.0], [0.0, 1.0], 0.0)]
    assert not _add(GoalTerms(), 0.0, p[0], Waypoint(p=-p[0]), lone)
    broken = [_Moving([np.nan, 0.0], [0.0, 0.0], 0.0) for _ in range(15)]
    assert not _add(GoalTerms(), 0.0, p[0], Waypoint(p=-p[0]), broken)


def test_old_states_are_carried_to_now():
    # A neighbour heard 1 s ago 1 m further out, driving in: the same meeting as one heard now.
    tracks_now = [_Moving([-1.0, 0.2], [1.0, 0.0], 5.0), _Moving([-1.0, -0.2], [1.0, 0.0], 5.0)]
    tracks_old = [_Moving([-2.0, 0.2], [1.0, 0.0], 4.0), _Moving([-2.0, -0.2], [1.0, 0.0], 4.0)]
    a, b = GoalTerms(), GoalTerms()
    here, goal = np.array([2.0, 0.1]), Waypoint(p=np.array([-5.0, 0.1]))
    assert _add(a, 5.0, here, goal, tracks_now)
    assert _add(b, 5.0, here, goal, tracks_old)
    assert np.allclose(a.goals[0][1], b.goals[0][1])


@pytest.mark.parametrize(
    "field,value",
    [
        ("horizon_s", 0.0),
        ("lead_s", -1.0),
        ("gap_m", -0.1),
        ("weight", math.inf),
        ("min_conflicts", 0),
    ],
)
def test_bad_roundabout_settings_are_refused_by_name(field, value):
    with pytest.raises(ValueError, match=f"roundabout.{field}"):
        PlannerConfig().updated(roundabout={field: value})


def test_a_jittered_circle_crowd_circles_as_one():
    # The whole crowd keeps the pull until it leaves the ring only if every neighbour whose run
    # comes near counts (roundabout_clear_m): with the first 0.3 m, robots bent off their
    # straight runs dropped it and cut across the middle, and this layout of circle-8 took
    # 12.16 s; the twelve --jitter 0.03 layouts took 10.5-12.2 s then, 10.1-10.2 s now.
    from drho_agent.bench.crowd import run_crowd
    from protocol.scenario import jitter_starts, load_scenario

    res = run_crowd(jitter_starts(load_scenario("circle-8"), 0.03, 5))
    assert res.reached == 8 and res.min_separation_m > 0.0
    assert res.makespan_s <= 10.6
