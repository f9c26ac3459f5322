"""Tracks without ids: linear assignment on a gated cost, robust to the network's habits."""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.tracking.association import Tracker, TrackerConfig
from protocol import State

PERIOD = 0.04


def _line(p0, v, t):
    t = np.asarray(t, float)
    return p0 + np.multiply.outer(t, v), np.broadcast_to(v, t.shape + (2,))


def robot_a(t):
    """Drives right along y = 0 at 0.5 m/s."""
    return _line(np.zeros(2), np.array([0.5, 0.0]), t)


def robot_b(t):
    """Drives right 0.3 m beside A at almost the same speed: close all the time."""
    return _line(np.array([-0.1, 0.3]), np.array([0.52, 0.0]), t)


def robot_c(t):
    """Crosses both paths diagonally, passing within 0.26-0.3 m of A and of B."""
    return _line(np.array([-0.2, -0.5]), np.array([0.4, 0.6]), t)


def test_the_scene_is_physical():
    t = np.arange(0.0, 4.0, 0.01)
    paths = [robot_a(t)[0], robot_b(t)[0], robot_c(t)[0]]
    gaps = [
        np.linalg.norm(paths[i] - paths[j], axis=1).min() for i in range(3) for j in range(i + 1, 3)
    ]
    assert 0.2 < min(gaps) < 0.32  # close, but never overlapping (radius 0.1 each at least)


def state(fn, t, size=(0.2,)):
    p, v = fn(t)
    return State(stamp=t, p=p, v=v, a=np.zeros(2), size=np.asarray(size, float))


def purity(tracker, fns):
    """For each track, the robot whose path its whole window lies on (or None)."""
    owners = []
    for tr in tracker.tracks:
        t, p, _, _ = tr.window()
        who = [i for i, fn in enumerate(fns) if np.max(np.abs(fn(t)[0] - p)) < 1e-9]
        owners.append(who[0] if len(who) == 1 else None)
    return owners


@pytest.mark.parametrize("seed", range(6))
def test_shuffled_duplicated_dropped_states_keep_two_close_robots_apart(seed):
    rng = np.random.default_rng(seed)
    fns = [robot_a, robot_b, robot_c]
    tracker = Tracker()
    pending = []
    for c in range(100):
        now = c * PERIOD
        for fn in fns:
            if rng.random() < 0.2:  # dropped
                continue
            s = state(fn, now)
            pending.append((now + rng.uniform(0.0, 0.1), s))  # delayed, so reordered
            if rng.random() < 0.15:
                pending.append((now + rng.uniform(0.0, 0.12), s))  # duplicated
        batch = [s for arrive, s in pending if arrive <= now]
        pending = [(arrive, s) for arrive, s in pending if arrive > now]
        rng.shuffle(batch)
        tracker.update(batch, now)
        if c > 5:
            owners = purity(tracker, fns)
            assert None not in owners, f"cycle {c}: a track mixes robots"
            assert sorted(owners) == sorted(set(owners)), f"cycle {c}: a robot has two tracks"
    assert len(tracker.tracks) == 3
    assert tracker.counts["duplicate"] > 0


def test_exact_duplicates_in_one_batch_do_not_start_a_track():
    tracker = Tracker()
    s = state(robot_a, 1.0)
    tracker.update([s, s, state(robot_a, 1.0)], 1.0)
    assert len(tracker.tracks) == 1
    assert tracker.counts["duplicate"] == 2


def test_out_of_order_states_are_inserted_and_old_ones_ignored():
    cfg = TrackerConfig(window_s=1.0, timeout_s=5.0)
    tracker = Tracker(cfg)
    for t in (0.8, 0.96, 1.0):
        tracker.update([state(robot_a, t)], t)
    tracker.update([state(robot_a, 0.9)], 1.0)  # late but inside the window
    (tr,) = tracker.tracks
    assert tr.window()[0].tolist() == [0.8, 0.9, 0.96, 1.0]
    tracker.update([state(robot_a, 2.5)], 2.5)
    tracker.update([state(robot_a, 1.2)], 2.5)  # older than newest - window: ignored
    (tr,) = tracker.tracks
    assert 1.2 not in tr.window()[0].tolist()
    assert tr.newest_s == 2.5


def test_tracks_expire():
    tracker = Tracker(TrackerConfig(timeout_s=0.5))
    tracker.update([state(robot_a, 0.0), state(robot_b, 0.0)], 0.0)
    assert len(tracker.tracks) == 2
    tracker.update([state(robot_a, 0.4)], 0.4)
    assert len(tracker.tracks) == 2
    tracker.update([state(robot_a, 0.8)], 0.8)
    assert len(tracker.tracks) == 1
    assert tracker.counts["expired"] == 1


def test_sizes_separate_robots_at_the_same_place():
    tracker = Tracker()
    tracker.update([state(robot_a, 0.0, (0.2,)), state(robot_a, 0.0, (0.14, 0.18, 0.19))], 0.0)
    tracker.update([state(robot_a, 0.04, (0.14, 0.18, 0.19)), state(robot_a, 0.04, (0.2,))], 0.04)
    sizes = sorted(len(tr.size) for tr in tracker.tracks)
    assert sizes == [1, 3]
    assert all(tr.n_states == 2 for tr in tracker.tracks)


def test_track_interface_for_perception_and_planner():
    tracker = Tracker()
    for c in range(20):
        t = c * PERIOD
        tracker.update([state(robot_a, t, (0.3, 0.4, 0.2))], t)
    (tr,) = tracker.tracks
    assert tr.radius_m == pytest.approx(0.25)  # half the 0.3 x 0.4 diagonal
    assert tr.footprint.kind == "square" and tr.footprint.half_m == pytest.approx(0.25)
    times = np.array([0.8, 1.0, 1.5])
    pred = tr.predict(times)
    assert pred.shape == (3, 2)
    assert np.allclose(pred, [robot_a(t)[0] for t in times], atol=1e-3)


def test_states_from_the_future_or_the_past_are_rejected():
    tracker = Tracker(TrackerConfig(timeout_s=1.0, max_future_s=0.5))
    tracker.update([state(robot_a, 1e6), state(robot_a, 3.0)], 5.0)
    assert tracker.tracks == [] and tracker.counts["future"] == 1
    assert tracker.counts["stale"] == 1


def test_a_flood_of_strangers_is_bounded():
    tracker = Tracker(TrackerConfig(max_tracks=10))
    states = [
        State(
            stamp=0.0,
            p=np.array([10.0 * i, 0.0]),
            v=np.zeros(2),
            a=np.zeros(2),
            size=np.array([0.2]),
        )
        for i in range(50)
    ]
    tracker.update(states, 0.0)
    assert len(tracker.tracks) == 10
    assert tracker.counts["too_many"] == 40


def test_seen_keys_expire_like_the_window():
    """Duplicate detection forgets a key once it is older than timeout + window (the heap keeps
    exactly the keys the plain filter would)."""
    cfg = TrackerConfig()
    tr = Tracker(cfg)
    t = 0.0
    for _ in range(150):
        p, v = robot_a(t)
        tr.update([State(stamp=t, p=p, v=v, a=np.zeros(2), size=np.array([0.2]))], t)
        oldest = t - cfg.timeout_s - cfg.window_s
        assert all(s >= oldest for s in tr._seen.values())
        assert sorted(s for s, _ in tr._seen_heap) == sorted(tr._seen.values())
        t += PERIOD
    assert 0 < len(tr._seen) <= (cfg.timeout_s + cfg.window_s) / PERIOD + 2


def test_single_state_match_is_the_linear_assignment():
    from scipy.optimize import linear_sum_assignment

    from drho_agent.tracking.association import _single_match

    rng = np.random.default_rng(0)
    for _ in range(200):
        cost = rng.uniform(0, 2, (1, int(rng.integers(1, 8))))
        cost[rng.random(cost.shape) < 0.4] = np.inf
        pair = _single_match(cost)
        if not np.isfinite(cost).any():
            assert pair == ([], [])
            continue
        rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
        assert pair == (rows.tolist(), cols.tolist())
    assert _single_match(np.array([[0.5, 0.5, np.inf]])) is None  # a tie: the general solver
