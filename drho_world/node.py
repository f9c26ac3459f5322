"""The world's runtime: one Zenoh session around a ``SimWorld``, and the loop that drives it.

Threads: Zenoh callbacks (trajectories, goals, liveliness, map queries) only decode, count and
hand over through a lock-protected latest-wins ``Mailbox``; the one sim thread (the caller of
``WorldNode.run``) owns the simulator, applies what arrived, steps, publishes and paces.

Publications (docs/design.md): ``clock`` at 100 Hz sim time (and at every lockstep boundary),
``robot/<name>/odom`` and ``world/truth`` at 50 Hz, ``robot/<name>/scan`` as revolutions
complete, ``world/map`` at 1 Hz (and as a queryable), ``world/events`` as they happen.

Time (docs/design.md): free-running, sim time follows ``rtf`` x wall time (``rtf`` 0: as fast as
the machine goes). In lockstep, at each plan-period boundary the world publishes clock and odom
and waits until every live agent (liveliness token at ``alive/<name>``) has sent a trajectory
stamped at or after a boundary, or a wall-clock timeout; ``rtf`` then only caps the speed.
``lockstep_lag`` 0 (the default): each plan takes effect at the boundary it answers (zero
latency; the world and the agents take turns). Lag 1 is pipelined: the world simulates the next
period while the agents plan, and at the next boundary waits for the answers to the previous one,
applies them and only then publishes the new boundary, so every plan takes effect exactly one
period after its odometry: a deterministic plan latency. Measured on the default fleet (2 cores,
lockstep capped at real time): lag 1 did not run faster (0.85x against 0.89x real time: the
machine is CPU-bound, not waiting on turns), and both circle-16 and default collided with lag 1
(2-4 contacts of 2-4 mm) and not with lag 0: the planner does not compensate its latency yet. In
lockstep, inbound messages are applied only at boundaries, so a run does not depend on when an
answer arrives within a period.

The scheduling, pacing, lockstep and drop-counting parts are small pure classes, testable without
a network; ``WorldNode`` wires them to Zenoh.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

import protocol
from protocol import Keys, ProtocolError

# Tolerance when comparing sim times that were accumulated step by step, s.
TIME_EPS_S = 1e-6
# Distinct (key, reason) drop counters kept before lumping under a wildcard key, so a hostile
# sender inventing robot names cannot grow memory without bound.
MAX_DROP_KEYS = 256


class NodeError(RuntimeError):
    """The world node could not be set up."""


# -- pure parts ---------------------------------------------------------------------------------


class Periodic:
    """A rate in sim time: ``due(t)`` is True once per period, at the first call at or after each
    multiple of ``period_s`` (from ``start_s``). Multiples are computed, not accumulated, so a
    long run does not drift; a late call skips the periods it missed instead of bursting."""

    def __init__(self, period_s: float, start_s: float = 0.0) -> None:
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        self.start_s = float(start_s)
        self.next_s = float(start_s)

    def due(self, t_s: float) -> bool:
        if t_s < self.next_s - TIME_EPS_S:
            return False
        k = math.floor((t_s - self.start_s + TIME_EPS_S) / self.period_s) + 1
        self.next_s = self.start_s + k * self.period_s
        return True


class Pacer:
    """Keeps sim time at ``rtf`` x wall time.

    ``delay_s(sim_t, wall_t)`` is how long to sleep before going on (0 when behind or ``rtf`` is
    0). Falling behind by more than ``max_lag_s`` of wall time (a slow machine, a lockstep wait)
    rebases instead of racing to catch up, so sim time never runs in bursts faster than ``rtf``.
    """

    def __init__(self, rtf: float, max_lag_s: float = 0.25) -> None:
        if not (rtf >= 0.0 and math.isfinite(rtf)):
            raise ValueError(f"rtf must be a finite number >= 0, got {rtf}")
        self.rtf = float(rtf)
        self.max_lag_s = float(max_lag_s)
        self._sim0 = 0.0
        self._wall0: float | None = None

    def rebase(self, sim_t_s: float, wall_t_s: float) -> None:
        self._sim0, self._wall0 = sim_t_s, wall_t_s

    def delay_s(self, sim_t_s: float, wall_t_s: float) -> float:
        if self.rtf == 0.0:
            return 0.0
        if self._wall0 is None:
            self.rebase(sim_t_s, wall_t_s)
        target = self._wall0 + (sim_t_s - self._sim0) / self.rtf
        ahead = target - wall_t_s
        if ahead < -self.max_lag_s:
            self.rebase(sim_t_s, wall_t_s)
            return 0.0
        return max(0.0, ahead)


class LockstepGate:
    """Who the world still waits for at a plan-period boundary (sim-thread only).

    ``live``: robots whose agent's liveliness token is present. A robot's latest trajectory
    stamp answers a boundary ``t_p`` when it is >= ``t_p - tol_s``.
    """

    def __init__(self, robots: list[str], tol_s: float = TIME_EPS_S) -> None:
        self.robots = list(robots)
        self.tol_s = tol_s
        self.live: set[str] = set()
        self.last_stamp: dict[str, float] = {}
        self.timeouts = 0
        self.timed_out_robots: dict[str, int] = {}

    def set_live(self, name: str, alive: bool) -> None:
        if name not in self.robots:
            return
        if alive:
            self.live.add(name)
        else:
            self.live.discard(name)

    def note_trajectory(self, name: str, stamp_s: float) -> None:
        prev = self.last_stamp.get(name, -math.inf)
        self.last_stamp[name] = max(prev, stamp_s)

    def waiting_for(self, t_p_s: float) -> list[str]:
        """Live robots that have not answered the boundary at ``t_p_s`` (in scenario order)."""
        return [
            n
            for n in self.robots
            if n in self.live and self.last_stamp.get(n, -math.inf) < t_p_s - self.tol_s
        ]

    def all_present(self) -> bool:
        return all(n in self.live for n in self.robots)

    def missing(self) -> list[str]:
        return [n for n in self.robots if n not in self.live]

    def note_timeout(self, names: list[str]) -> None:
        self.timeouts += 1
        for n in names:
            self.timed_out_robots[n] = self.timed_out_robots.get(n, 0) + 1


class DropLog:
    """Counts dropped inbound messages per (key, reason) and logs them, rate-limited.

    Thread-safe: called from Zenoh callbacks and the sim thread. The first drop of each
    (key, reason) is logged with its detail; after that at most one line per ``interval_s``.
    """

    def __init__(
        self,
        write: Callable[[str], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
        interval_s: float = 2.0,
    ) -> None:
        self._write = write or _stderr_line
        self._clock = clock
        self.interval_s = interval_s
        self._lock = threading.Lock()
        self.counts: dict[tuple[str, str], int] = {}
        self._last_log: dict[tuple[str, str], float] = {}

    def drop(self, key: str, reason: str, detail: str = "") -> None:
        with self._lock:
            k = (key, reason)
            if k not in self.counts and len(self.counts) >= MAX_DROP_KEYS:
                k = (_wildcard_key(key), reason)
            n = self.counts.get(k, 0) + 1
            self.counts[k] = n
            now = self._clock()
            last = self._last_log.get(k)
            if last is not None and now - last < self.interval_s:
                return
            self._last_log[k] = now
        more = f" ({n} so far)" if n > 1 else ""
        self._write(
            f"drho-world: dropped message on {k[0]}: {reason}"
            + (f": {detail}" if detail else "")
            + more
        )

    @property
    def total(self) -> int:
        with self._lock:
            return sum(self.counts.values())

    def by_reason(self) -> dict[str, int]:
        """``{"<key>: <reason>": count}``, sorted by key."""
        with self._lock:
            return {f"{k}: {r}": n for (k, r), n in sorted(self.counts.items())}

    def summary(self) -> str:
        items = self.by_reason()
        if not items:
            return "dropped 0"
        return (
            f"dropped {sum(items.values())} ("
            + "; ".join(f"{k} x{n}" for k, n in items.items())
            + ")"
        )


def _wildcard_key(key: str) -> str:
    parts = key.split("/")
    if len(parts) == 3 and parts[0] == "robot":
        return f"robot/*/{parts[2]}"
    return "*"


def _stderr_line(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def same_waypoints(a, b) -> bool:
    """Whether two waypoint lists are the same goal (positions, times and velocities)."""
    if len(a) != len(b):
        return False
    for wa, wb in zip(a, b, strict=True):
        if not np.allclose(wa.p, wb.p, rtol=0.0, atol=1e-9) or wa.t != wb.t:
            return False
        if (wa.v is None) != (wb.v is None) or (
            wa.v is not None and not np.allclose(wa.v, wb.v, rtol=0.0, atol=1e-9)
        ):
            return False
    return True


@dataclass
class Inbound:
    """What arrived since the last drain: latest trajectory/goal per robot, liveliness changes."""

    trajs: dict[str, protocol.Trajectory] = field(default_factory=dict)
    goals: dict[str, protocol.Goal] = field(default_factory=dict)
    live: dict[str, bool] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return bool(self.trajs or self.goals or self.live)


class Mailbox:
    """Latest-wins hand-over from Zenoh callbacks to the sim thread; ``put_*`` never blocks
    for longer than a dict assignment."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._box = Inbound()

    def put_traj(self, name: str, traj: protocol.Trajectory) -> None:
        with self._cv:
            self._box.trajs[name] = traj
            self._cv.notify()

    def put_goal(self, name: str, goal: protocol.Goal) -> None:
        with self._cv:
            self._box.goals[name] = goal
            self._cv.notify()

    def put_live(self, name: str, alive: bool) -> None:
        with self._cv:
            self._box.live[name] = alive
            self._cv.notify()

    def drain(self) -> Inbound:
        with self._cv:
            box, self._box = self._box, Inbound()
        return box

    def wait(self, timeout_s: float) -> bool:
        """Block up to ``timeout_s`` until something is pending; True if something is."""
        with self._cv:
            if not self._box and timeout_s > 0:
                self._cv.wait(timeout_s)
            return bool(self._box)


class Progress:
    """The once-per-wall-second status line ``t=12.3s rtf=1.00 reached=3/7 dropped=0``."""

    def __init__(
        self,
        write: Callable[[str], object],
        tty: bool,
        interval_s: float = 1.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._write = write
        self.tty = tty
        self.interval_s = interval_s
        self._clock = clock
        self._last: tuple[float, float] | None = None  # (wall, sim)
        self.wrote = False

    def ready(self) -> bool:
        """Whether ``maybe`` would do anything now (so callers can skip building its inputs)."""
        return self._last is None or self._clock() - self._last[0] >= self.interval_s

    def maybe(self, sim_t_s: float, reached: int, n: int, dropped: int, extra: str = "") -> None:
        now = self._clock()
        if self._last is None:
            self._last = (now, sim_t_s)
            return
        wall0, sim0 = self._last
        if now - wall0 < self.interval_s:
            return
        self._last = (now, sim_t_s)
        line = format_progress(sim_t_s, (sim_t_s - sim0) / (now - wall0), reached, n, dropped)
        if extra:
            line += " " + extra
        self._write(("\r" + line + "\x1b[K") if self.tty else (line + "\n"))
        self.wrote = True

    def finish(self) -> None:
        if self.tty and self.wrote:
            self._write("\n")


def format_progress(sim_t_s: float, rtf: float, reached: int, n: int, dropped: int) -> str:
    return f"t={sim_t_s:.1f}s rtf={rtf:.2f} reached={reached}/{n} dropped={dropped}"


@dataclass
class NodeOptions:
    """How the world runs. Times in s (sim unless marked wall)."""

    duration_s: float = 60.0
    rtf: float = 1.0
    stop_when_reached: bool = False
    reached_hold_s: float = 1.0
    lockstep: bool = False
    plan_period_s: float = 0.04
    lockstep_timeout_s: float = 2.0  # wall
    lockstep_lag: int = 0  # plan periods between an odometry boundary and its plan taking effect
    wait_agents_s: float = 0.0  # wall; hold sim time at 0 until every agent is live
    clock_period_s: float = 0.01
    odom_period_s: float = 0.02
    truth_period_s: float = 0.02
    map_period_s: float = 1.0
    republish_wall_s: float = 0.25  # wall; re-send clock/odom to agents we are waiting for
    progress: bool = True


@dataclass
class RunSummary:
    sim_s: float
    wall_s: float
    ended_by: str  # "duration", "reached", "stopped"
    reached: int
    robots: int
    drops: dict[str, int]
    dropped: int
    lockstep_timeouts: int
    published: dict[str, int]
    hold_s: float = 0.0  # wall s of wall_s spent holding sim time at 0 for the agents

    def line(self) -> str:
        rtf = self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")
        run_s = self.wall_s - self.hold_s
        after = (
            f"; {self.sim_s / run_s:.2f} after {self.hold_s:.1f} s waiting for agents"
            if self.hold_s > 0.05 and run_s > 0
            else ""
        )
        drops = "; ".join(f"{k} x{n}" for k, n in self.drops.items())
        return (
            f"drho-world run: sim {self.sim_s:.2f} s, wall {self.wall_s:.2f} s "
            f"(rtf {rtf:.2f}{after}), ended by {self.ended_by}, reached {self.reached}/"
            f"{self.robots}"
            f", lockstep timeouts {self.lockstep_timeouts}, dropped {self.dropped}"
            + (f" ({drops})" if drops else "")
        )


# -- the runtime ---------------------------------------------------------------------------------


class WorldNode:
    """Publishes a ``SimWorld`` on Zenoh and feeds it the agents' trajectories and goals.

    Lifecycle: ``open()`` (declare everything), ``run()`` (blocks until the end or ``stop()``),
    ``close()`` (undeclare). ``stop()`` is safe from a signal handler or another thread.
    """

    def __init__(
        self,
        sim,
        session,
        keys: Keys,
        opts: NodeOptions,
        *,
        sim_error: type[Exception] = Exception,
        write_err: Callable[[str], object] | None = None,
        err_is_tty: bool = False,
        wall_clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
        impairment=None,
    ) -> None:
        self.sim = sim
        # Fault injection on the trajectories and goal answers the world receives (None: off).
        self.impairment = impairment
        self._line = None
        self._impair_t = -math.inf
        self.session = session
        self.keys = keys
        self.opts = opts
        self._sim_error = sim_error
        self._write_err = write_err or (lambda s: (sys.stderr.write(s), sys.stderr.flush()))
        self._err_tty = err_is_tty
        self._now = wall_clock
        self._sleep = sleep
        self.robots: list[str] = list(sim.robot_names)
        self._robot_set = frozenset(self.robots)
        self.drops = DropLog(write=lambda line: self._write_err(line + "\n"), clock=wall_clock)
        self.mailbox = Mailbox()
        self.gate = LockstepGate(self.robots)
        self.published: dict[str, int] = {}
        self._stopping = False
        self._pubs: dict[str, object] = {}
        self._decls: list[object] = []
        self._map_lock = threading.Lock()
        self._map_bytes = b""
        self._reached = 0
        self._truth_stamp: float | None = None
        self._alive_prefix = keys.prefix + "/alive/"
        self._robot_prefix = keys.prefix + "/robot/"
        # Key strings of the streams published every few steps, built once.
        self._key_clock, self._key_truth = keys.clock(), keys.truth()
        self._key_events, self._key_map = keys.events(), keys.world_map()
        self._key_odom: dict[str, str] = {}
        self._key_scan: dict[str, str] = {}

    # -- setup -----------------------------------------------------------------------------
    def open(self) -> None:
        import zenoh

        block, drop = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP
        k = self.keys

        def pub(key: str, cc, express: bool = False, priority=None) -> None:
            kw = {"congestion_control": cc, "express": express}
            if priority is not None:
                kw["priority"] = priority
            self._pubs[key] = self.session.declare_publisher(key, **kw)

        # Clock and odom are latency-critical (high priorities); the rest must not be lost by
        # the recorder (block on a full queue rather than drop). Clock drops are harmless: the
        # next one supersedes it. None is express: an express put is flushed on its own, one
        # write per message per link, which made the 16 odometries and the clock of each 20 ms a
        # third of the world's CPU; batched, they share the recorder's writes, at no latency
        # measured (loopback round trip p50 0.6 ms either way on this loaded box).
        pub(k.clock(), drop, priority=zenoh.Priority.REAL_TIME)
        pub(k.truth(), block)
        pub(k.world_map(), block)
        pub(k.events(), block)
        if self.impairment is not None:
            from protocol.impair import DelayLine

            pub(k.impair(), block)
            self._line = DelayLine(lambda item: self._inbound(*item), name="impair-world")
        for n in self.robots:
            pub(k.odom(n), block, priority=zenoh.Priority.INTERACTIVE_HIGH)
            pub(k.scan(n), block)
        self._set_map(protocol.encode(self.sim.map_message()))

        self._decls.append(
            self.session.declare_subscriber(f"{k.prefix}/robot/*/traj", self._on_traj)
        )
        # The world judges arrival against the goal each agent says it plans to, not against
        # what was sent on robot/<name>/goal: a goal the agent never heard or refused must not
        # move the finish line.
        self._decls.append(
            self.session.declare_subscriber(f"{k.prefix}/robot/*/goal_ack", self._on_goal_ack)
        )
        self._decls.append(self.session.declare_queryable(k.world_map(), self._on_map_query))
        self._decls.append(
            self.session.liveliness().declare_subscriber(
                k.alive_all(), self._on_alive, history=True
            )
        )

    def close(self) -> None:
        if self._line is not None:
            self._line.close()
        for d in self._decls + list(self._pubs.values()):
            try:
                d.undeclare()
            except Exception:  # already gone with a closed session
                pass
        self._decls.clear()
        self._pubs.clear()

    def stop(self) -> None:
        """Ask ``run`` to return soon (signal-safe: only sets a flag)."""
        self._stopping = True

    # -- Zenoh callbacks (never block, never raise) -----------------------------------------
    def _robot_of(self, key: str) -> str | None:
        if not key.startswith(self._robot_prefix):
            return None
        return key[len(self._robot_prefix) :].split("/", 1)[0]

    def _on_inbound(self, sample, cls, put: Callable[[str, object], None]) -> None:
        key = str(sample.key_expr)
        if self._line is None:
            self._inbound(key, sample.payload.to_bytes(), cls, put)
            return
        try:
            rel = self.keys.relative(key)
            payload = sample.payload.to_bytes()
            for release_s in self.impairment.schedule(rel, self._line.clock()):
                self._line.put(release_s, (key, payload, cls, put))
        except Exception as exc:  # a callback must never die: count it like any bad input
            self.drops.drop(key, "internal error", repr(exc))

    def _inbound(self, key: str, payload: bytes, cls, put: Callable[[str, object], None]) -> None:
        try:
            rel = self.keys.relative(key)
        except ProtocolError:
            rel = key
        try:
            name = self._robot_of(key)
            if name not in self._robot_set:
                self.drops.drop(rel, "unknown robot", f"not in the scenario ({name!r})")
                return
            try:
                msg = protocol.decode(cls, payload)
            except ProtocolError as exc:
                self.drops.drop(rel, f"bad {exc.field or 'message'}", str(exc))
                return
            put(name, msg)
        except Exception as exc:  # a callback must never die: count it like any bad input
            self.drops.drop(rel, "internal error", repr(exc))

    def _on_traj(self, sample) -> None:
        self._on_inbound(sample, protocol.Trajectory, self.mailbox.put_traj)

    def _on_goal_ack(self, sample) -> None:
        def put(name: str, ack: protocol.GoalAck) -> None:
            if ack.waypoints:  # the waypoints the agent plans to now, accepted or not
                self.mailbox.put_goal(name, protocol.Goal(stamp=ack.stamp, waypoints=ack.waypoints))

        self._on_inbound(sample, protocol.GoalAck, put)

    def _on_alive(self, sample) -> None:
        import zenoh

        try:
            key = str(sample.key_expr)
            if not key.startswith(self._alive_prefix):
                return
            name = key[len(self._alive_prefix) :]
            self.mailbox.put_live(name, sample.kind != zenoh.SampleKind.DELETE)
        except Exception as exc:
            self.drops.drop("alive", "internal error", repr(exc))

    def _on_map_query(self, query) -> None:
        try:
            with self._map_lock:
                data = self._map_bytes
            query.reply(self.keys.world_map(), data)
        except Exception as exc:
            self.drops.drop("world/map", "query reply failed", repr(exc))

    # -- sim thread ------------------------------------------------------------------------
    def _set_map(self, data: bytes) -> None:
        with self._map_lock:
            self._map_bytes = data

    def _put(self, key: str, msg) -> None:
        self._put_bytes(key, protocol.encode(msg))

    def _put_bytes(self, key: str, data: bytes) -> None:
        self._pubs[key].put(data)
        self.published[key] = self.published.get(key, 0) + 1

    def _odom_key(self, name: str) -> str:
        key = self._key_odom.get(name)
        if key is None:
            key = self._key_odom[name] = self.keys.odom(name)
        return key

    def _scan_key(self, name: str) -> str:
        key = self._key_scan.get(name)
        if key is None:
            key = self._key_scan[name] = self.keys.scan(name)
        return key

    def _publish_map(self) -> None:
        data = protocol.encode(self.sim.map_message())  # encoded once: queryable and stream
        self._set_map(data)
        self._put_bytes(self._key_map, data)

    def _apply_inbound(self) -> None:
        box = self.mailbox.drain()
        for name, alive in box.live.items():
            was = name in self.gate.live
            self.gate.set_live(name, alive)
            if name in self._robot_set and not alive:
                # Its last plan would drive the robot blind until it goes stale: brake now.
                self.sim.drop_plan(name)
                if was:
                    self._log(f"agent {name} gone at t={self.sim.t:.3f}s: its robot brakes")
            elif name in self._robot_set and was != alive and self.opts.lockstep:
                self._log(f"agent {name} up at t={self.sim.t:.3f}s")
        for name, goal in box.goals.items():
            if same_waypoints(self.sim.waypoints(name), goal.waypoints):
                continue  # the agent repeats its active goal every second
            try:
                self.sim.set_goal(name, goal)
            except self._sim_error as exc:
                self.drops.drop(f"robot/{name}/goal_ack", "rejected by the sim", str(exc))
        for name, traj in box.trajs.items():
            # An answer counts for lockstep even when the sim rejects it: waiting longer for the
            # same agent would not give a better one.
            self.gate.note_trajectory(name, traj.stamp)
            try:
                self.sim.set_trajectory(name, traj)
            except self._sim_error as exc:
                self.drops.drop(f"robot/{name}/traj", "rejected by the sim", str(exc))

    def _publish_odom(self, names) -> None:
        for n in names:
            self._put(self._odom_key(n), self.sim.odom(n))

    def _publish_truth(self) -> None:
        truth = self.sim.truth()
        self._reached = int(sum(int(r) for r in truth.reached))
        self._truth_stamp = self.sim.t
        self._put(self._key_truth, truth)

    def _publish(self, sched: dict[str, Periodic], boundary: bool) -> None:
        t = self.sim.t
        if sched["clock"].due(t) | boundary:
            self._put(self._key_clock, protocol.Clock(stamp=t))
        if sched["odom"].due(t) | boundary:
            self._publish_odom(self.robots)
        for name, scan in self.sim.pop_scans():
            if name in self._robot_set:
                self._put(self._scan_key(name), scan)
        for ev in self.sim.pop_events():
            self._put(self._key_events, ev)
        if sched["truth"].due(t):
            self._publish_truth()
        if sched["map"].due(t):
            self._publish_map()
        if self._line is not None and t - self._impair_t >= 1.0:
            self._publish_impair()

    def _publish_impair(self) -> None:
        import json

        from protocol.impair import to_text

        stats = {"specs": self.impairment.stats(), "line": self._line.stats()}
        self._impair_t = self.sim.t
        self._put(
            self.keys.impair(),
            protocol.ImpairReport(
                stamp=self.sim.t,
                specs=tuple(to_text(s) for s in self.impairment.specs),
                stats=json.dumps(stats, separators=(",", ":")),
            ),
        )

    def _log(self, msg: str) -> None:
        # Rare lines (agents up/gone, lockstep timeouts): printed even with --quiet.
        self._write_err(("\r\x1b[K" if self._err_tty else "") + f"drho-world: {msg}\n")

    def _hold_for_agents(self, sched_wall: dict[str, Periodic]) -> None:
        """Hold sim time at its start until every scenario robot's agent is live (or timeout),
        publishing clock, odom and map so agents can initialise."""
        wall0 = self._now()
        deadline = wall0 + self.opts.wait_agents_s
        self._apply_inbound()
        if self.gate.all_present() or self._stopping:
            return
        self._log(f"holding t={self.sim.t:.2f}s for agents: {', '.join(self.gate.missing())}")
        while not self._stopping:
            self._apply_inbound()
            if self.gate.all_present():
                self._log(f"all {len(self.robots)} agents up after {self._now() - wall0:.1f} s")
                return
            now = self._now()
            if now >= deadline:
                self._log(
                    f"--wait-agents {self.opts.wait_agents_s:g} s passed; missing: "
                    f"{', '.join(self.gate.missing())}; starting anyway"
                )
                return
            t_rel = now - wall0
            t = self.sim.t
            if sched_wall["odom"].due(t_rel):
                self._put(self._key_clock, protocol.Clock(stamp=t))
                self._publish_odom(self.robots)
            if sched_wall["map"].due(t_rel):
                self._publish_map()
            self.mailbox.wait(min(0.05, max(0.0, deadline - now)))

    def _lockstep_wait(self, t_p: float) -> None:
        """Wait until every live agent answered the boundary ``t_p`` or the timeout passes."""
        wall0 = self._now()
        deadline = wall0 + self.opts.lockstep_timeout_s
        next_republish = wall0 + self.opts.republish_wall_s
        while not self._stopping:
            self._apply_inbound()
            missing = self.gate.waiting_for(t_p)
            if not missing:
                return
            now = self._now()
            if now >= deadline:
                self.gate.note_timeout(missing)
                if self.gate.timeouts <= 3 or self.gate.timeouts % 50 == 0:
                    self._log(
                        f"lockstep: no trajectory from {', '.join(missing)} for "
                        f"t={t_p:.3f}s within {self.opts.lockstep_timeout_s:g} s "
                        f"(timeout {self.gate.timeouts})"
                    )
                return
            if now >= next_republish:
                # The boundary odom may have reached an agent before its subscriber did.
                self._put(self._key_clock, protocol.Clock(stamp=self.sim.t))
                self._publish_odom(missing)
                next_republish = now + self.opts.republish_wall_s
            self.mailbox.wait(min(next_republish, deadline) - now)

    def run(self) -> RunSummary:
        o = self.opts
        wall0 = self._now()
        sched = {
            "clock": Periodic(o.clock_period_s),
            "odom": Periodic(o.odom_period_s),
            "truth": Periodic(o.truth_period_s),
            "map": Periodic(o.map_period_s),
        }
        plan = Periodic(o.plan_period_s)
        pacer = Pacer(o.rtf)
        progress = Progress(self._write_err, self._err_tty) if o.progress else None
        end_eps = 0.5 * self.sim.physics_dt_s
        ended_by = "stopped"
        reached_since: float | None = None

        if o.wait_agents_s > 0:
            self._hold_for_agents({"odom": Periodic(0.1), "map": Periodic(1.0)})
        hold_s = self._now() - wall0
        self._publish(sched, boundary=o.lockstep and plan.due(self.sim.t))
        if o.lockstep:
            self._lockstep_wait(self.sim.t)
        pacer.rebase(self.sim.t, self._now())

        lag = o.lockstep and o.lockstep_lag > 0
        answered_to = self.sim.t  # the boundary whose answers were last waited for
        while not self._stopping:
            if not o.lockstep:
                self._apply_inbound()
            if self.sim.t >= o.duration_s - end_eps:
                ended_by = "duration"
                break
            self.sim.step()
            t = self.sim.t
            boundary = o.lockstep and plan.due(t)
            if boundary and lag and t < o.duration_s - end_eps:
                # The answers to the previous boundary (planned while this period was
                # simulated) take effect now, before the agents hear of this boundary.
                self._lockstep_wait(answered_to)
                answered_to = t
            self._publish(sched, boundary)
            if o.stop_when_reached:
                if self.sim.all_reached():
                    if reached_since is None:
                        reached_since = t
                    elif t - reached_since >= o.reached_hold_s - end_eps:
                        ended_by = "reached"
                        break
                else:
                    reached_since = None
            if boundary and not lag and t < o.duration_s - end_eps:
                self._lockstep_wait(t)
            delay = pacer.delay_s(t, self._now())
            while delay > 0 and not self._stopping:
                self._sleep(min(delay, 0.1))
                delay = pacer.delay_s(t, self._now())
            if progress is not None and progress.ready():
                progress.maybe(
                    t,
                    self._reached,
                    len(self.robots),
                    self.drops.total,
                    f"lockstep_timeouts={self.gate.timeouts}" if o.lockstep else "",
                )
        if progress is not None:
            progress.finish()
        if self._truth_stamp != self.sim.t:
            self._publish_truth()  # so the record ends at the final state
        return RunSummary(
            sim_s=self.sim.t,
            wall_s=self._now() - wall0,
            ended_by=ended_by,
            reached=self._reached,
            robots=len(self.robots),
            drops=self.drops.by_reason(),
            dropped=self.drops.total,
            lockstep_timeouts=self.gate.timeouts,
            published={self.keys.relative(k): n for k, n in sorted(self.published.items())},
            hold_s=hold_s,
        )
