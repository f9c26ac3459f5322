"""Neighbour tracks from anonymous ``fleet/state`` messages (docs/planner.md).

States carry no id. Each batch is sorted by stamp and split into groups of (nearly) equal stamps:
one robot sends at most one state per stamp, so within a group the states are matched one-to-one
to tracks by linear assignment (``scipy.optimize.linear_sum_assignment``) on a gated cost of
position and velocity error against each track's short-term prediction at the state's stamp.
Unmatched states start tracks; tracks expire ``timeout_s`` after their newest state.

Robustness to the network:

- exact duplicates (same stamp and content, seen recently) are dropped before matching;
- a state older than a track's newest by more than ``window_s`` is ignored, one with a stamp that
  track already holds is dropped: out-of-order states inside the window are simply inserted;
- dropped messages only leave gaps; the gate widens with the time since a track's newest state;
- the size numbers must match (a robot's size does not change), which separates unlike robots;
- a state stamped well ahead of the receiver's clock is rejected (it would make a track that
  never expires); so is anything older than the timeout. Every rejection is counted (``counts``).

The short-term prediction used for matching is constant acceleration from each track's newest
state, vectorised over tracks: over the few tens of ms between messages it is as good as the
window fit and costs nothing. The fit (``prediction.Predictor``) is what ``Track.predict`` gives
the planner over its horizon. Times s, lengths m.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from drho_agent.tracking.prediction import (
    PredictionConfig,
    Predictor,
    _fit_padded,
    _set_many,
    evaluate_many,
)
from drho_agent.tracking.robot_size import Footprint, RobotSizeError, footprint, radius


@dataclass(frozen=True)
class TrackerConfig:
    window_s: float = 1.5  # sliding window of states kept per track
    max_states: int = 60
    timeout_s: float = 1.0  # a track without a state for this long expires
    # Gate: |p - p_hat| <= gate_pos_m + gate_acc_mps2 * dt^2 / 2 and |v - v_hat| <= gate_vel_mps
    # + gate_acc_mps2 * |dt|, dt = time from the track's newest state. The base position gate is
    # below half the smallest distance between two robots' centres (they cannot overlap), so a
    # robot appearing next to a track starts its own track.
    gate_pos_m: float = 0.1
    gate_vel_mps: float = 0.3
    gate_acc_mps2: float = 4.0
    group_eps_s: float = 1e-4  # stamps closer than this form one group
    max_future_s: float = 0.5  # states stamped further ahead of now are rejected (clock skew)
    max_tracks: int = 256
    prediction: PredictionConfig = field(default_factory=PredictionConfig)


class Track:
    """One anonymous neighbour: its window of states, size and prediction.

    ``radius_m`` and ``predict(t_s)`` are what perception and the planner use; ``footprint`` is
    the rotation-free shape the planner keeps out of its regions.
    """

    def __init__(self, state, cfg: TrackerConfig) -> None:
        self.cfg = cfg
        self.size = np.asarray(state.size, float).reshape(-1).copy()
        self._size_pad = _pad_size(self.size)  # for _sizes_match
        self.footprint: Footprint = footprint(self.size)
        self.radius_m: float = radius(self.size)
        # Window rows [t, px, py, vx, vy, ax, ay], sorted by t; rows 0..n-1 in use.
        self._buf = np.empty((max(2, cfg.max_states), 7))
        self._n = 0
        self._predictor = Predictor(cfg.prediction)
        self._dirty = True
        self.add(state)

    @property
    def newest_s(self) -> float:
        return float(self._buf[self._n - 1, 0])

    @property
    def n_states(self) -> int:
        return self._n

    def newest_state(self) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        r = self._buf[self._n - 1]
        return float(r[0]), r[1:3], r[3:5], r[5:7]

    def add(self, state) -> bool:
        """Insert a state (any order). False if too old or a stamp already held."""
        t = float(state.stamp)
        row = np.empty(7)
        row[0] = t
        row[1:3] = np.asarray(state.p, float).reshape(2)
        row[3:5] = np.asarray(state.v, float).reshape(2)
        row[5:7] = np.asarray(state.a, float).reshape(2)
        buf, n = self._buf, self._n
        if n and t <= buf[n - 1, 0] + 1e-9:
            if t < buf[n - 1, 0] - self.cfg.window_s:
                return False
            ts = buf[:n, 0]
            if np.any(np.abs(ts - t) <= 1e-9):
                return False
            i = int(np.searchsorted(ts, t))
        else:
            i = n
        if n == len(buf):  # full: drop the oldest (it is the first to leave the window anyway)
            if i == 0:
                return False
            buf[:-1] = buf[1:].copy()
            n -= 1
            i -= 1
        buf[i + 1 : n + 1] = buf[i:n].copy()
        buf[i] = row
        n += 1
        first = int(np.searchsorted(buf[:n, 0], buf[n - 1, 0] - self.cfg.window_s))
        if first:
            buf[: n - first] = buf[first:n].copy()
            n -= first
        self._n = n
        self._dirty = True
        return True

    def window(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The window as arrays: t (n), p, v, a (n x 2 each)."""
        w = self._buf[: self._n]
        return w[:, 0], w[:, 1:3], w[:, 3:5], w[:, 5:7]

    def predict_state(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Predicted positions and velocities (n x 2 each), m and m/s."""
        if self._dirty:
            self._predictor.refit(*self.window())
            self._dirty = False
        return self._predictor.evaluate(np.asarray(t_s, float))

    def predict(self, t_s) -> np.ndarray:
        """Predicted centres (n x 2, m) at times ``t_s`` (s)."""
        return self.predict_state(t_s)[0]

    def __repr__(self) -> str:
        t, p = self.newest_s, self._buf[self._n - 1, 1:3]
        return (
            f"Track(newest={t:.3f}, p={p.round(3).tolist()}, n={self.n_states}, "
            f"size={self.size.tolist()})"
        )


class Tracker:
    """Tracks without ids; ``update(states, now_s)`` once per cycle, then read ``tracks``."""

    def __init__(self, cfg: TrackerConfig | None = None) -> None:
        self.cfg = cfg or TrackerConfig()
        self._tracks: list[Track] = []
        self._seen: dict[bytes, float] = {}
        # (stamp, key) of every key in _seen with a comparable stamp, to expire them in order;
        # keys stamped NaN are dropped at the end of the update that added them.
        self._seen_heap: list[tuple[float, bytes]] = []
        self.counts = {
            "duplicate": 0,
            "stale": 0,
            "future": 0,
            "bad_size": 0,
            "too_many": 0,
            "rejected": 0,
            "created": 0,
            "expired": 0,
        }

    @property
    def tracks(self) -> list[Track]:
        return list(self._tracks)

    def update(self, states, now_s: float) -> None:
        """Associate a batch of ``protocol.State`` (any order) and expire old tracks."""
        cfg = self.cfg
        fresh = []
        nan_keys = []
        for s in states:
            if float(s.stamp) < now_s - cfg.timeout_s:
                self.counts["stale"] += 1
                continue
            if float(s.stamp) > now_s + cfg.max_future_s:  # would never expire
                self.counts["future"] += 1
                continue
            key = _state_key(s)
            if key in self._seen:
                self.counts["duplicate"] += 1
                continue
            stamp = float(s.stamp)
            self._seen[key] = stamp
            if stamp == stamp:
                heapq.heappush(self._seen_heap, (stamp, key))
            else:
                nan_keys.append(key)
            fresh.append(s)
        fresh.sort(key=lambda s: float(s.stamp))
        i = 0
        while i < len(fresh):
            j = i + 1
            while j < len(fresh) and fresh[j].stamp - fresh[i].stamp < cfg.group_eps_s:
                j += 1
            self._assign(fresh[i:j])
            i = j
        horizon = now_s - cfg.timeout_s
        before = len(self._tracks)
        self._tracks = [t for t in self._tracks if t.newest_s >= horizon]
        self.counts["expired"] += before - len(self._tracks)
        # Forget keys stamped before horizon - window_s (as {k: t for ... if t >= that}).
        heap, seen, oldest = self._seen_heap, self._seen, horizon - cfg.window_s
        while heap and not heap[0][0] >= oldest:
            del seen[heapq.heappop(heap)[1]]
        for key in nan_keys:
            seen.pop(key, None)

    def _assign(self, group: list) -> None:
        cfg = self.cfg
        unmatched = list(range(len(group)))
        if self._tracks:
            cost = self._cost(group)
            pair = _single_match(cost) if len(group) == 1 else None
            if pair is not None:
                rows, cols = pair
            else:
                rows, cols = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
                rows, cols = rows.tolist(), cols.tolist()
            matched = set()
            for r, c in zip(rows, cols, strict=True):
                if math.isfinite(cost[r, c]):
                    if not self._tracks[c].add(group[r]):
                        self.counts["rejected"] += 1
                    matched.add(r)
            unmatched = [r for r in unmatched if r not in matched]
        for r in unmatched:
            if len(self._tracks) >= cfg.max_tracks:
                self.counts["too_many"] += 1
                continue
            try:
                self._tracks.append(Track(group[r], cfg))
                self.counts["created"] += 1
            except RobotSizeError:
                self.counts["bad_size"] += 1

    def _cost(self, group: list) -> np.ndarray:
        """Gated cost (states x tracks); +inf outside the gate."""
        cfg = self.cfg
        t = np.array([float(s.stamp) for s in group])
        p = np.array([np.asarray(s.p, float) for s in group])
        v = np.array([np.asarray(s.v, float) for s in group])
        newest = np.array([tr._buf[tr._n - 1] for tr in self._tracks])  # [t, p, v, a] rows
        t0 = newest[:, 0]
        p0, v0, a0 = newest[:, 1:3], newest[:, 3:5], newest[:, 5:7]
        dt = t[:, None] - t0[None, :]  # states x tracks
        dtc = np.clip(dt, -0.5, 0.5)[..., None]
        p_hat = p0 + v0 * dt[..., None] + 0.5 * a0 * dtc * dtc
        v_hat = v0 + a0 * dtc
        e_p = _norm(p[:, None, :] - p_hat)
        e_v = _norm(v[:, None, :] - v_hat)
        g_p = cfg.gate_pos_m + 0.5 * cfg.gate_acc_mps2 * dt * dt
        g_v = cfg.gate_vel_mps + cfg.gate_acc_mps2 * np.abs(dt)
        cost = (e_p / g_p) ** 2 + (e_v / g_v) ** 2
        sizes_ok = _sizes_match_padded(
            np.array([_pad_size(s.size) for s in group]),
            np.array([tr._size_pad for tr in self._tracks]),
        )
        ok = (e_p <= g_p) & (e_v <= g_v) & sizes_ok
        return np.where(ok, cost, np.inf)


def _norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` for a last axis of 2 (the same arithmetic)."""
    return np.sqrt(np.einsum("...i,...i->...", x, x))


def _single_match(cost: np.ndarray):
    """The assignment of a one-state group: its cheapest track if that is the only one at the
    minimum (what the linear assignment returns then); None for the general solver (ties)."""
    row = cost[0]
    fin = np.isfinite(row)
    if not fin.any():
        return [], []  # nothing inside the gate: the state is unmatched either way
    best = row[fin].min()
    cols = np.flatnonzero(row == best)
    if len(cols) != 1:
        return None
    return [0], [int(cols[0])]


def _pad_size(size) -> np.ndarray:
    """The first three size numbers, NaN-padded (3,)."""
    pad = np.full(3, np.nan)
    sz = np.asarray(size, float).reshape(-1)[:3]
    pad[: sz.size] = sz
    return pad


def _sizes_match(state_sizes: list, track_sizes: list) -> np.ndarray:
    """(states x tracks) whether the size numbers agree (a robot's size does not change)."""
    return _sizes_match_padded(
        np.array([_pad_size(sz) for sz in state_sizes]).reshape(-1, 3),
        np.array([_pad_size(sz) for sz in track_sizes]).reshape(-1, 3),
    )


def _sizes_match_padded(pad: np.ndarray, tpad: np.ndarray) -> np.ndarray:
    same = np.abs(pad[:, None, :] - tpad[None, :, :]) <= 1e-6
    both_nan = np.isnan(pad)[:, None, :] & np.isnan(tpad)[None, :, :]
    return np.all(same | both_nan, axis=-1)


def _state_key(s) -> bytes:
    parts = [np.float64(s.stamp).tobytes()]
    for x in (s.p, s.v, s.a, s.size):
        parts.append(np.asarray(x, np.float64).tobytes())
    return b"".join(parts)


def predict_centres(tracks, t_s: np.ndarray) -> np.ndarray:
    """Predicted centres (N x K x 2, m) of many tracks at the times ``t_s``.

    ``Track``s are refitted and evaluated together (one batched solve); any other object with
    ``predict(t_s)`` (the perception ``Neighbour`` protocol) is asked one by one.
    """
    t = np.asarray(t_s, float).reshape(-1)
    tracks = list(tracks)
    out = np.empty((len(tracks), t.size, 2))
    ours = [i for i, tr in enumerate(tracks) if isinstance(tr, Track)]
    for i, tr in enumerate(tracks):
        if not isinstance(tr, Track):
            out[i] = np.asarray(tr.predict(t), float).reshape(t.size, 2)
    if ours:
        ensure_fitted(tracks[i] for i in ours)
        out[ours] = evaluate_many([tracks[i]._predictor for i in ours], t)
    return out


def ensure_fitted(tracks) -> None:
    """Refit, together, the tracks whose windows changed since their last fit."""
    dirty = [tr for tr in tracks if isinstance(tr, Track) and tr._dirty]
    if dirty:
        _refit(dirty)


def _refit(tracks: list) -> None:
    """Refit several tracks together, straight from their window buffers (sorted by stamp): one
    batched solve (``prediction.fit_windows``) and the newest state and top speed of all windows
    in a few array operations."""
    cfg = tracks[0].cfg.prediction
    counts = [tr._n for tr in tracks]
    n_max = max(counts)
    W = np.zeros((len(tracks), n_max, 7))
    for r, tr in enumerate(tracks):
        W[r, : tr._n] = tr._buf[: tr._n]
    # Stamps are sorted and distinct (``Track.add``): the newest is the last row, and a window's
    # span is last - first.
    last = np.array(counts) - 1
    rows = np.arange(len(tracks))
    newest = W[rows, last]
    span = newest[:, 0] - W[:, 0, 0]
    v_seen = np.sqrt(W[..., 3] * W[..., 3] + W[..., 4] * W[..., 4]).max(axis=1)
    use = [
        r for r in range(len(tracks)) if counts[r] >= cfg.min_states and span[r] >= cfg.min_span_s
    ]
    fits = [None] * len(tracks)
    if use:
        n_use = max(counts[r] for r in use)
        fits = _fit_padded(
            lambda r: tracks[r].window(),
            len(tracks),
            use,
            W[use, :n_use],
            np.array([counts[r] for r in use]),
            cfg,
        )
    _set_many([tr._predictor for tr in tracks], newest, v_seen.tolist(), fits)
    for tr in tracks:
        tr._dirty = False
