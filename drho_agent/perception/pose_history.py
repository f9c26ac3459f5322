"""The robot's own pose over the last few seconds, from odometry, queried at arbitrary times.

A LiDAR revolution is measured while the robot moves, so perception needs the pose at each ray's
time (or each cluster's median time, as the paper does). Odometry arrives at ~50 Hz; poses in
between are interpolated linearly in position and along the shortest arc in yaw.

Outside the stored span the pose is extrapolated with the end velocity for at most
``extrapolate_s`` (the newest rays of a scan are often a few ms newer than the last odometry),
then held constant. ``extrapolate_s = 0`` gives pure clamping.
"""

from __future__ import annotations

import bisect

import numpy as np


class PoseHistoryError(ValueError):
    """A query on an empty history, or a non-finite pose."""


class PoseHistory:
    """Buffer of ``(t_s, x_m, y_m, yaw_rad)`` fed from Odom; out-of-order and duplicate tolerant.

    ``horizon_s``: samples older than the newest minus this are dropped.
    """

    def __init__(self, horizon_s: float = 5.0, extrapolate_s: float = 0.1) -> None:
        self.horizon_s = float(horizon_s)
        self.extrapolate_s = float(extrapolate_s)
        self._t: list[float] = []
        self._rows: list[tuple[float, float, float]] = []
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._t)

    @property
    def span_s(self) -> tuple[float, float] | None:
        """``(oldest, newest)`` sample times, or None when empty."""
        return (self._t[0], self._t[-1]) if self._t else None

    def add(self, t_s: float, xy, yaw_rad: float) -> None:
        """Store one pose. A repeated time replaces the stored pose; late samples are inserted."""
        t = float(t_s)
        x, y = (float(v) for v in np.asarray(xy, dtype=float).reshape(2))
        yaw = float(yaw_rad)
        if not all(np.isfinite((t, x, y, yaw))):
            raise PoseHistoryError(f"non-finite pose at t={t_s!r}")
        if self._t and t < self._t[-1] - self.horizon_s:
            return  # older than anything we keep
        i = bisect.bisect_left(self._t, t)
        if i < len(self._t) and self._t[i] == t:
            self._rows[i] = (x, y, yaw)
        else:
            self._t.insert(i, t)
            self._rows.insert(i, (x, y, yaw))
        cut = bisect.bisect_left(self._t, self._t[-1] - self.horizon_s)
        if cut:
            del self._t[:cut]
            del self._rows[:cut]
        self._cache = None

    def copy(self) -> PoseHistory:
        """An independent snapshot (the runtime hands one to the preparation thread)."""
        other = PoseHistory(self.horizon_s, self.extrapolate_s)
        other._t = list(self._t)
        other._rows = list(self._rows)
        other._cache = self._cache
        return other

    def _arrays(self) -> tuple[np.ndarray, np.ndarray]:
        if self._cache is None:
            t = np.asarray(self._t, dtype=float)
            rows = np.asarray(self._rows, dtype=float).reshape(-1, 3)
            rows[:, 2] = np.unwrap(rows[:, 2])  # shortest-arc interpolation between samples
            self._cache = (t, rows)
        return self._cache

    def at(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """Poses at times ``t_s`` (n,): ``(xy (n x 2) m, yaw (n,) rad)``, yaw in [-pi, pi)."""
        if not self._t:
            raise PoseHistoryError("pose history is empty")
        tq = np.atleast_1d(np.asarray(t_s, dtype=float))
        t, rows = self._arrays()
        if len(t) == 1:
            out = np.broadcast_to(rows[0], (tq.size, 3)).copy()
        else:
            out = np.empty((tq.size, 3))
            for k in range(3):
                out[:, k] = np.interp(tq, t, rows[:, k])
            if self.extrapolate_s > 0.0:
                out += self._extrapolation(tq, t, rows)
        yaw = np.mod(out[:, 2] + np.pi, 2.0 * np.pi) - np.pi
        return out[:, :2], yaw

    def _extrapolation(self, tq: np.ndarray, t: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """Offsets (n x 3) that continue the end velocities for at most ``extrapolate_s``."""
        add = np.zeros((tq.size, 3))
        after = tq > t[-1]
        before = tq < t[0]
        if after.any():
            dt = t[-1] - t[-2]
            if dt > 0:
                vel = (rows[-1] - rows[-2]) / dt
                add[after] = np.minimum(tq[after] - t[-1], self.extrapolate_s)[:, None] * vel
        if before.any():
            dt = t[1] - t[0]
            if dt > 0:
                vel = (rows[1] - rows[0]) / dt
                add[before] = np.maximum(tq[before] - t[0], -self.extrapolate_s)[:, None] * vel
        return add
