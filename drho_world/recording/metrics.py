"""Run metrics from recorded messages (pure: decoded messages in, the ``inspect`` dict out).

Feed every recorded message in file order to ``RunMetrics.add(key, msg)`` (``key`` relative to
the namespace, ``msg`` decoded or None for a payload that failed to decode), then call
``result()``. Memory stays bounded over long runs: truth samples are folded into running figures
in blocks (clearance, path length, goal stays, stalls), only each robot's last few seconds are
kept; diag keeps a few scalars per cycle for the percentiles.

Definitions (all lengths m, times s of sim time unless named ``_ms``):

- ``reached``: robots within their ``goal_tol`` (from ``world/map``) of their latest goal
  (truth's ``goal``) at the last truth sample; without a map, truth's own ``reached`` flag.
- time to goal: the sim time (the world's clock starts at 0 with the run, so this holds for a
  recording that began late too) at which the robot's final uninterrupted stay within tolerance of
  its final goal began (a pass through the goal before leaving again does not count).
  ``makespan_s`` is the latest of these; ``duration_s`` the sim time of the last truth sample.
- ``collisions``: ``collision_begin`` events, one per episode of a pair (a begin while the same
  pair is already in contact, e.g. the other robot's report of it, is not counted again).
- ``min_clearance_m``: over all truth samples, the smallest gap between two robot discs or a robot
  disc and an obstacle (signed: negative = overlap).
- ``stalled``: robots whose net displacement over some ``STALL_WINDOW_S`` window was below
  ``STALL_DISPLACEMENT_M`` while not within tolerance of their goal at both ends of the window.
- per robot, ``modes_s``: sim time in each planner mode (Diag ``mode``; a cycle lasts until the
  next), ``last_mode`` and ``no_progress_s`` (the stall trigger's time since the robot last got
  closer to its target) of its last cycle; for a robot that did not reach, ``last_position_m``.
"""

from __future__ import annotations

import math
from array import array
from dataclasses import dataclass, field

import numpy as np

from protocol import geometry
from protocol.messages import Diag, Event, Map, Obstacle, Truth

STALL_WINDOW_S = 5.0
STALL_DISPLACEMENT_M = 0.05
BLOCK_SAMPLES = 256
# Truth samples held while waiting for the first world/map (it carries radii and tolerances).
MAX_PENDING_WITHOUT_MAP = 3000
_EPS_T = 1e-9


# ---------------------------------------------------------------------------------------------
# Geometry (vectorized over points)


def obstacle_outline(ob: Obstacle) -> tuple[str, np.ndarray, float] | None:
    """``("circle", centre, r)`` or ``("polygon", vertices, 0)``; None for an incomplete record."""
    if not geometry.is_complete(ob):
        return None
    if ob.kind == "circle":
        return "circle", np.asarray(ob.c, float), float(ob.r)
    return "polygon", geometry.obstacle_vertices(ob), 0.0


def obstacle_signed_distance(ob: Obstacle, pts: np.ndarray) -> np.ndarray | None:
    """Signed distance (m) of points (k x 2) to one map obstacle; None if the record is unusable."""
    if not geometry.is_complete(ob):
        return None
    return geometry.obstacle_distances(ob, pts)


def percentiles(values, qs=(50, 95, 99)) -> dict:
    """``{"p50": .., "p95": .., ..., "max": ..}`` of ``values`` (nulls when empty)."""
    a = np.asarray(values, float)
    keys = [f"p{q}" for q in qs] + ["max"]
    if a.size == 0:
        return dict.fromkeys(keys)
    out = {f"p{q}": _num(np.percentile(a, q)) for q in qs}
    out["max"] = _num(a.max())
    return out


def _num(x) -> float | None:
    if x is None:
        return None
    x = float(x)
    return round(x, 6) if math.isfinite(x) else None


# ---------------------------------------------------------------------------------------------
# Accumulator


@dataclass
class _Robot:
    """Running figures of one robot's truth track."""

    path_m: float = 0.0
    first_p: np.ndarray | None = None
    last_p: np.ndarray | None = None
    goal: np.ndarray | None = None
    within: bool = False
    stay_start_s: float | None = None
    tail_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    tail_p: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    tail_in: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    stalled: bool = False


@dataclass
class _DiagSeries:
    stamp: array = field(default_factory=lambda: array("d"))
    feedback_ms: array = field(default_factory=lambda: array("d"))
    solve_ms: array = field(default_factory=lambda: array("d"))
    latency_ms: array = field(default_factory=lambda: array("d"))
    infeasible: int = 0
    fallbacks: int = 0
    yields: int = 0  # cycles whose plan came to rest instead of pressing on (not a fallback)
    holds: int = 0  # cycles parked at the goal, planned without a QP (not a fallback)
    modes_s: dict = field(default_factory=dict)  # sim s per planner mode
    last_mode: str | None = None
    last_no_progress_s: float | None = None


class RunMetrics:
    """Streaming accumulator of a run's metrics."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.malformed = 0
        self.malformed_override: int | None = None  # e.g. the recorder's own tally
        self.map: Map | None = None
        self._radius: dict[str, float] = {}
        self._tol: dict[str, float] = {}
        self._start: dict[str, np.ndarray] = {}
        self._order: list[str] = []
        self._robots: dict[str, _Robot] = {}
        self._pending: list[Truth] = []
        self._t_first: float | None = None
        self._t_last: float | None = None
        self._clock_last: float | None = None
        self._clearance = math.inf
        self._events: list[tuple[float, int, Event]] = []
        self._diag: dict[str, _DiagSeries] = {}
        self._world_seen = False

    # -- input ----------------------------------------------------------------------------

    def add(self, key: str, msg) -> None:
        """One recorded message on relative ``key``: decoded, or None if it failed to decode."""
        self.counts[key] = self.counts.get(key, 0) + 1
        if msg is None:
            self.malformed += 1
        elif isinstance(msg, Truth):
            self._add_truth(msg)
        elif isinstance(msg, Event):
            self._world_seen = True
            self._events.append((msg.stamp, len(self._events), msg))
        elif isinstance(msg, Diag):
            parts = key.split("/")
            name = parts[1] if len(parts) == 3 and parts[0] == "robot" else key
            self._add_diag(name, msg)
        elif isinstance(msg, Map):
            self._add_map(msg)
        elif key == "clock" and hasattr(msg, "stamp"):
            self._clock_last = msg.stamp

    def add_undecoded(self, key: str) -> None:
        """Count a message the caller chose not to decode."""
        self.counts[key] = self.counts.get(key, 0) + 1

    def _note_robot(self, name: str) -> None:
        if name not in self._robots:
            self._robots[name] = _Robot()
            self._order.append(name)

    def _add_map(self, m: Map) -> None:
        self._world_seen = True
        if self.map is not None:
            return  # the map is static; the first one wins
        self.map = m
        for info in m.robots:
            self._radius[info.name] = info.radius
            self._tol[info.name] = info.goal_tol
            self._start[info.name] = np.asarray(info.start, float)
            self._note_robot(info.name)
        if self._pending:
            self._flush()

    def _add_truth(self, t: Truth) -> None:
        self._world_seen = True
        if (
            len(t.names) != len(t.p)
            or len(t.p) != len(t.v)
            or len(t.goal) != len(t.p)
            or len(t.reached) != len(t.p)
        ):
            self.malformed += 1  # decodes, but its arrays disagree: unusable
            return
        if self._t_last is not None and t.stamp <= self._t_last:
            return  # duplicate or out of order: a path needs increasing time
        if self._t_first is None:
            self._t_first = t.stamp
        self._t_last = t.stamp
        for n in t.names:
            self._note_robot(n)
        self._pending.append(t)
        if len(self._pending) >= BLOCK_SAMPLES and (
            self.map is not None or len(self._pending) >= MAX_PENDING_WITHOUT_MAP
        ):
            self._flush()

    def _add_diag(self, name: str, d: Diag) -> None:
        self._note_robot(name)
        s = self._diag.setdefault(name, _DiagSeries())
        s.stamp.append(d.stamp)
        s.feedback_ms.append(d.feedback_ms)
        s.solve_ms.append(d.solve_ms)
        s.latency_ms.append(d.latency_ms)
        # A parked cycle ("hold") ran no QP: neither infeasible nor a fallback.
        s.infeasible += d.qp_status != 1 and d.fallback != "hold"
        s.fallbacks += d.fallback not in ("none", "yield", "hold")
        s.yields += d.fallback == "yield"
        s.holds += d.fallback == "hold"
        if s.last_mode is not None and len(s.stamp) > 1:
            dt = max(0.0, s.stamp[-1] - s.stamp[-2])
            s.modes_s[s.last_mode] = s.modes_s.get(s.last_mode, 0.0) + dt
        s.last_mode = d.mode
        s.last_no_progress_s = d.no_progress_s

    # -- truth blocks ---------------------------------------------------------------------

    def _flush(self) -> None:
        """Fold pending truth samples into the running figures, a run of equal names at a time."""
        pending, self._pending = self._pending, []
        i = 0
        while i < len(pending):
            names = tuple(pending[i].names)
            j = i + 1
            while j < len(pending) and tuple(pending[j].names) == names:
                j += 1
            block = pending[i:j]
            self._fold(
                names,
                np.array([m.stamp for m in block]),
                np.stack([m.p for m in block]),
                np.stack([m.goal for m in block]),
                np.stack([m.reached for m in block]).astype(bool),
            )
            i = j

    def _fold(
        self, names: tuple, t: np.ndarray, p: np.ndarray, goal: np.ndarray, flag: np.ndarray
    ) -> None:
        """One block: ``t`` (T,), ``p`` and ``goal`` (T, n, 2), ``flag`` truth's reached (T, n)."""
        n = len(names)
        if n == 0:
            return
        self._fold_clearance(names, p)
        for j, name in enumerate(names):
            self._fold_robot(
                self._robots[name], self._tol.get(name), t, p[:, j], goal[:, j], flag[:, j]
            )

    def _fold_clearance(self, names: tuple, p: np.ndarray) -> None:
        r = np.array([self._radius.get(nm, np.nan) for nm in names])
        known = ~np.isnan(r)
        if not known.any():
            return
        pk, rk = p[:, known], r[known]
        k = rk.size
        if k >= 2:
            iu, ju = np.triu_indices(k, 1)
            gap = np.linalg.norm(pk[:, iu] - pk[:, ju], axis=-1) - (rk[iu] + rk[ju])
            self._clearance = min(self._clearance, float(gap.min()))
        if self.map is not None and self.map.obstacles:
            pts = pk.reshape(-1, 2)
            rr = np.tile(rk, pk.shape[0])
            for ob in self.map.obstacles:
                sd = obstacle_signed_distance(ob, pts)
                if sd is not None:
                    self._clearance = min(self._clearance, float((sd - rr).min()))

    @staticmethod
    def _fold_robot(
        rb: _Robot,
        tol: float | None,
        t: np.ndarray,
        p: np.ndarray,
        goal: np.ndarray,
        flag: np.ndarray,
    ) -> None:
        if rb.first_p is None:
            rb.first_p = p[0].copy()
        seq = p if rb.last_p is None else np.vstack([rb.last_p[None], p])
        rb.path_m += float(np.linalg.norm(np.diff(seq, axis=0), axis=1).sum())
        rb.last_p = p[-1].copy()

        within = np.linalg.norm(p - goal, axis=1) <= tol if tol is not None else flag
        carried = goal[0] if rb.goal is None else rb.goal
        prev_goal = np.vstack([carried[None], goal[:-1]])
        changed = np.any(goal != prev_goal, axis=1)
        if rb.goal is None:
            changed[0] = True
        prev_in = np.concatenate([[rb.within], within[:-1]])
        starts = within & (changed | ~prev_in)
        if within[-1]:
            idx = np.flatnonzero(starts)
            if idx.size:
                rb.stay_start_s = float(t[idx[-1]])
            # else: the stay that began in an earlier block goes on
        else:
            rb.stay_start_s = None
        rb.within = bool(within[-1])
        rb.goal = goal[-1].copy()

        # Stalls: compare each new sample with the latest one at least a window earlier.
        tc = np.concatenate([rb.tail_t, t])
        pc = np.vstack([rb.tail_p, p])
        inc = np.concatenate([rb.tail_in, within])
        new = np.arange(rb.tail_t.size, tc.size)
        back = np.searchsorted(tc, tc[new] - STALL_WINDOW_S + _EPS_T, side="right") - 1
        ok = back >= 0
        if ok.any() and not rb.stalled:
            i, b = new[ok], back[ok]
            disp = np.linalg.norm(pc[i] - pc[b], axis=1)
            rb.stalled = bool(np.any((disp < STALL_DISPLACEMENT_M) & ~inc[i] & ~inc[b]))
        keep = max(0, int(np.searchsorted(tc, tc[-1] - STALL_WINDOW_S + _EPS_T, "right")) - 1)
        rb.tail_t, rb.tail_p, rb.tail_in = tc[keep:], pc[keep:], inc[keep:]

    # -- output ---------------------------------------------------------------------------

    def result(self) -> dict:
        """The inspect dict (see the module docstring); fields without data are None."""
        self._flush()
        truth = self._t_first is not None
        names = list(self._order)
        per_robot: dict[str, dict] = {}
        reach_times: list[float] = []
        n_reached = 0
        path_total = straight_total = 0.0
        for name in names:
            rb = self._robots[name]
            seen = rb.last_p is not None
            reached = bool(rb.within) if seen else None
            ttg = None
            if reached and rb.stay_start_s is not None:
                ttg = rb.stay_start_s  # sim time: the world's clock starts at 0 with the run
                reach_times.append(ttg)
            n_reached += bool(reached)
            start = self._start.get(name, rb.first_p)
            straight = None
            if seen and start is not None and rb.goal is not None:
                straight = float(np.linalg.norm(rb.goal - start))
                path_total += rb.path_m
                straight_total += straight
            ds = self._diag.get(name)
            per_robot[name] = {
                "reached": reached,
                "time_to_goal_s": _num(ttg),
                "path_length_m": _num(rb.path_m) if seen else None,
                "straight_m": _num(straight),
                "feedback_ms_p95": percentiles(ds.feedback_ms, (95,))["p95"] if ds else None,
                "latency_ms_p95": percentiles(ds.latency_ms, (95,))["p95"] if ds else None,
                "rate_hz": _num(_rate_hz(ds)) if ds else None,
                "modes_s": {k: round(v, 3) for k, v in sorted(ds.modes_s.items())} if ds else None,
                "last_mode": ds.last_mode if ds else None,
                "no_progress_s": _num(ds.last_no_progress_s) if ds else None,
            }
            if seen and not reached:
                per_robot[name]["last_position_m"] = [round(float(x), 3) for x in rb.last_p]

        all_reached = truth and bool(names) and n_reached == len(names)
        collisions, max_depth = self._collisions()
        success = None
        if truth and collisions is not None:
            success = bool(
                all_reached and collisions["robot_robot"] == 0 and collisions["robot_obstacle"] == 0
            )

        duration = None
        if truth:
            duration = self._t_last
        elif self._clock_last is not None:
            duration = self._clock_last

        return {
            "scenario": self.map.scenario if self.map is not None else None,
            "duration_s": _num(duration),
            "robots": len(names) if names else None,
            "reached": n_reached if truth else None,
            "success": success,
            "collisions": collisions,
            "max_penetration_m": _num(max_depth),
            "min_clearance_m": _num(self._clearance) if math.isfinite(self._clearance) else None,
            "makespan_s": _num(max(reach_times)) if all_reached and reach_times else None,
            "mean_time_to_goal_s": _num(np.mean(reach_times)) if reach_times else None,
            "path_length_ratio": (
                _num(path_total / straight_total) if straight_total > 1e-9 else None
            ),
            "plan": self._plan(),
            "messages": dict(sorted(self.counts.items())),
            "malformed_dropped": (
                self.malformed if self.malformed_override is None else self.malformed_override
            ),
            "stalled": [n for n in names if self._robots[n].stalled] if truth else None,
            "latency_ms": self._latency(),
            "per_robot": per_robot,
        }

    def _collisions(self) -> tuple[dict | None, float | None]:
        if not self._world_seen:
            return None, None
        counts = {"robot_robot": 0, "robot_obstacle": 0}
        robots = set(self._order)
        open_pairs: set = set()
        depth = None
        for _, _, ev in sorted(self._events, key=lambda e: (e[0], e[1])):
            if ev.kind not in ("collision_begin", "collision_end"):
                continue
            if ev.depth is not None:
                depth = ev.depth if depth is None else max(depth, ev.depth)
            other_robot = ev.b is not None and (ev.b in robots or not ev.b.startswith("obstacle"))
            pair = frozenset((ev.a, ev.b)) if other_robot else (ev.a, ev.b)
            if ev.kind == "collision_begin":
                if pair not in open_pairs:
                    open_pairs.add(pair)
                    counts["robot_robot" if other_robot else "robot_obstacle"] += 1
            else:
                open_pairs.discard(pair)
        return counts, depth

    def _plan(self) -> dict:
        series = list(self._diag.values())
        cycles = sum(len(s.stamp) for s in series)
        fb = np.concatenate([np.asarray(s.feedback_ms) for s in series]) if series else []
        sv = np.concatenate([np.asarray(s.solve_ms) for s in series]) if series else []
        rates = [r for r in (_rate_hz(s) for s in series) if r is not None]
        return {
            "cycles": cycles,
            "rate_hz": _num(np.mean(rates)) if rates else None,
            "feedback_ms": percentiles(fb),
            "solve_ms": percentiles(sv),
            "infeasible": sum(s.infeasible for s in series) if series else None,
            "fallbacks": sum(s.fallbacks for s in series) if series else None,
            "yields": sum(s.yields for s in series) if series else None,
            "holds": sum(s.holds for s in series) if series else None,
        }

    def _latency(self) -> dict:
        series = list(self._diag.values())
        lat = np.concatenate([np.asarray(s.latency_ms) for s in series]) if series else []
        return percentiles(lat, (50, 95))


def _rate_hz(s: _DiagSeries) -> float | None:
    """Plan cycles per sim second over the span the robot planned."""
    if len(s.stamp) < 2:
        return None
    span = max(s.stamp) - min(s.stamp)
    return (len(s.stamp) - 1) / span if span > 0 else None


def compute(items, malformed_override: int | None = None) -> dict:
    """The inspect dict of ``(relative_key, decoded message or None)`` pairs in file order."""
    acc = RunMetrics()
    acc.malformed_override = malformed_override
    for key, msg in items:
        acc.add(key, msg)
    return acc.result()


# ---------------------------------------------------------------------------------------------
# Text


def _f(x, unit: str = "", digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{digits}f}{unit}"
    return f"{x}{unit}"


def format_summary(m: dict) -> str:
    """A human-readable summary of an inspect dict."""
    col = m["collisions"] or {}
    plan = m["plan"]
    fb, sv, lat = plan["feedback_ms"], plan["solve_ms"], m["latency_ms"]
    rows = [
        ("scenario", _f(m["scenario"])),
        ("duration", _f(m["duration_s"], " s", 2)),
        ("robots reached", f"{_f(m['reached'])} / {_f(m['robots'])}"),
        ("success", _f(m["success"])),
        (
            "collisions",
            f"robot-robot {_f(col.get('robot_robot'))}, "
            f"robot-obstacle {_f(col.get('robot_obstacle'))}",
        ),
        ("max penetration", _f(m["max_penetration_m"], " m", 4)),
        ("min clearance", _f(m["min_clearance_m"], " m", 3)),
        ("makespan", _f(m["makespan_s"], " s", 2)),
        ("mean time to goal", _f(m["mean_time_to_goal_s"], " s", 2)),
        ("path length ratio", _f(m["path_length_ratio"], "", 3)),
        ("stalled", "-" if m["stalled"] is None else (", ".join(m["stalled"]) or "none")),
        ("plan cycles", f"{plan['cycles']} at {_f(plan['rate_hz'], ' Hz', 1)} per robot"),
        (
            "feedback ms",
            f"p50 {_f(fb['p50'])}  p95 {_f(fb['p95'])}  p99 {_f(fb['p99'])}  max {_f(fb['max'])}",
        ),
        (
            "solve ms",
            f"p50 {_f(sv['p50'])}  p95 {_f(sv['p95'])}  p99 {_f(sv['p99'])}  max {_f(sv['max'])}",
        ),
        ("latency ms", f"p50 {_f(lat['p50'])}  p95 {_f(lat['p95'])}  max {_f(lat['max'])}"),
        ("infeasible / fallbacks", f"{_f(plan['infeasible'])} / {_f(plan['fallbacks'])}"),
        ("yields", _f(plan.get("yields"))),
        ("parked (hold, no QP)", _f(plan.get("holds"))),
        ("malformed dropped", _f(m["malformed_dropped"])),
    ]
    w = max(len(k) for k, _ in rows)
    lines = [f"{k:<{w}}  {v}" for k, v in rows]
    if m["per_robot"]:
        lines.append("")
        hdr = (
            "robot",
            "reached",
            "t_goal s",
            "path m",
            "straight m",
            "fb p95 ms",
            "lat p95 ms",
            "rate Hz",
        )
        table = [hdr]
        for name, r in m["per_robot"].items():
            table.append(
                (
                    name,
                    _f(r["reached"]),
                    _f(r["time_to_goal_s"], "", 2),
                    _f(r["path_length_m"], "", 2),
                    _f(r["straight_m"], "", 2),
                    _f(r["feedback_ms_p95"], "", 2),
                    _f(r["latency_ms_p95"], "", 2),
                    _f(r["rate_hz"], "", 1),
                )
            )
        widths = [max(len(row[i]) for row in table) for i in range(len(hdr))]
        for row in table:
            lines.append(
                "  ".join(
                    c.ljust(widths[i]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(row)
                )
            )
    held = [(n, r) for n, r in (m["per_robot"] or {}).items() if r.get("reached") is False]
    if held:
        lines.append("")
        for name, r in held:
            x, y = r.get("last_position_m") or (math.nan, math.nan)
            modes = ", ".join(f"{k} {v:.1f} s" for k, v in (r.get("modes_s") or {}).items())
            lines.append(
                f"not reached: {name} at ({x:.2f}, {y:.2f}), last mode {_f(r.get('last_mode'))}, "
                f"no progress for {_f(r.get('no_progress_s'), ' s', 1)}; modes: {modes or '-'}"
            )
    if m["messages"]:
        lines.append("")
        lines.append("messages")
        kw = max(len(k) for k in m["messages"])
        for key, n in m["messages"].items():
            lines.append(f"  {key:<{kw}}  {n:>8}")
    return "\n".join(lines)
