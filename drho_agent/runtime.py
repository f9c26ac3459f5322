"""One robot's brain as a process: Zenoh in and out, and the two real-time-iteration threads.

The agent's process: its Zenoh session and threads (docs/design.md, "The agent"):

- Zenoh callbacks decode and hand over through an ``Inbox`` (latest-wins slots for clock, odom,
  scan and goal; a bounded queue for the anonymous ``fleet/state``); they never block.
- The **preparation** thread: scan -> points -> shapes -> local map, then safe regions along the
  last plan at the next cycle's sample times (paper §Method overview, "Moving Volume"). Each
  build is published as a ``PrepTrace``, so a replay can redo it in the same place.
- The **feedback** thread, at the plan rate on the sim clock (triggered by the odometry that
  crosses the next cycle boundary): latest state -> associate and predict neighbours -> contract
  -> QP -> publish trajectory, own state and diag. Only this phase lies between a new odometry
  message and the trajectory planned from it; that latency is measured and reported in Diag.

Both threads step one ``AgentCore`` (``drho_agent.core``), the robot's state without threads or
network, which ``drho-agent replay`` steps from a recording.

Lost clock or odometry for ``lost_timeout_s`` of wall time: a braking trajectory is published
once and the agent waits. SIGINT/SIGTERM: threads stop, the token is undeclared, exit 0.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np

from drho_agent.core import (
    AgentCore,
    debug_message,
    frozen_tracks,
    mode_fields,
    plan_t0,
    region_fields,
)
from drho_agent.inbox import Inbox
from protocol import (
    Clock,
    Diag,
    Goal,
    GoalAck,
    ImpairReport,
    Keys,
    Odom,
    PrepTrace,
    ProtocolError,
    Regions,
    Scan,
    State,
    Trajectory,
    decode,
    encode,
)

# Sim s between repeats of the goal the agent plans to.
ACK_PERIOD_S = 1.0
# Sim s between Debug messages while a viewer watches the robot (at most 5 Hz).
DEBUG_PERIOD_S = 0.2


@dataclass
class RuntimeOptions:
    plan_period_s: float = 0.04
    # Regions along the last plan are rebuilt on every scan and otherwise at most this often (sim
    # s): they are aligned by time to each cycle's samples, and rebuilding them every 40 ms cycle
    # cost as much CPU as the feedback phase itself, which starves a 7-agent fleet on 2 cores.
    regions_period_s: float = 0.12
    lost_timeout_s: float = 1.0
    perception_method: str | None = None  # None = the perception module's default
    regions_wait_s: float = 0.03  # wall s the feedback waits for a region rebuild it asked for
    # Scans wait (the newest kept) until the feedback thread has run this many cycles: before,
    # the neighbours' first states may not be in, and a neighbour the scan sees but the tracker
    # does not know is mapped as an obstacle for good.
    map_after_cycles: int = 3
    # Plan ahead of the latency measured in sim time (odometry says when the world received the
    # newest plan; less the plan's stamp: 0 in lockstep, where the world waits for plans),
    # smoothed with this weight per new measurement and capped.
    lead_latency: bool = True
    lead_ewma: float = 0.2
    max_lead_s: float = 0.25


class AgentRuntime:
    """Wires one robot's planner to Zenoh. ``start()``, then ``stop()`` (idempotent)."""

    def __init__(
        self,
        session,
        keys: Keys,
        robot,
        planner_cfg,
        opts: RuntimeOptions | None = None,
        log=sys.stderr,
        impairment=None,
    ) -> None:
        from drho_agent.perception.pose_history import PoseHistory

        self.session = session
        self.keys = keys
        self.robot = robot
        self.name = robot.name
        self.opts = opts or RuntimeOptions()
        self.log = log
        self.inbox = Inbox(log=log)
        self.poses = PoseHistory()
        self.poses_lock = threading.Lock()
        self.core = AgentCore(robot, planner_cfg, self.opts.perception_method)
        self.local_map = self.core.local_map
        self.tracker = self.core.tracker
        self.step = self.core.step
        self.cfg = planner_cfg
        self.size = np.asarray(robot.model.size, dtype=float)
        self._stop = threading.Event()
        # The preparation thread's work, under one condition: a scan to map, and region rebuilds
        # the feedback thread asked for against the newest one finished (see _await_regions).
        # Counts, not an event, so a wake cannot be lost between a wait timing out and a clear.
        self._prep_cond = threading.Condition()
        self._scan_pending = False
        self._prep_req = 0
        self._prep_done = 0
        # Shared between the threads: replaced whole (atomic reference swaps), never mutated.
        self._plan: Trajectory | None = None
        self._next_cycle_s: float | None = None
        # (seq, times, regions) from the preparation thread, and the sim time it was built at.
        self._static: tuple | None = None
        self._static_t = -1e9
        self._prep_seq = 0
        # (cycle, frozen tracks): the neighbours as the newest feedback cycle left them.
        self._neighbours: tuple[int, tuple] = (-1, ())
        self._prep_ms = 0.0
        self._lead_s = 0.0  # sim s the next plan starts after its odometry
        # (plan stamp the world reported last, sim latency measured for it) from the odometry.
        self._heard_plan_s = -1.0
        self._latency_s: float | None = None
        self._ack_t = -math.inf
        self._threads: list[threading.Thread] = []
        self._subs: list = []
        self._clock_sub = None  # declared only while odometry is overdue (see _watch_clock)
        self._pubs: dict = {}
        self._token = None
        self.cycles = 0
        self.errors = 0
        # CPU s each of the two threads used (time.thread_time at its loop's end), for the stop
        # report: what the rest of the process (Zenoh's threads, decoding) costs is the remainder.
        self.thread_cpu_s: dict[str, float] = {}
        # Fault injection on what this agent receives (protocol.impair), None when off.
        self.impairment = impairment
        self._line = None
        self._impair_t = -math.inf
        # Viewers watching this robot (their debug tokens: Debug is built only while any is
        # declared), from the liveliness subscriber's thread; and when Debug last went out.
        self._watchers: set[str] = set()
        self._debug_sub = None
        self._debug_t = -math.inf
        self.debug_sent = 0

    # -- Zenoh ------------------------------------------------------------------------------
    def _subscribe(self, key: str, cls, on_msg, remote_only: bool = False, crc: bool = False):
        """``on_msg(msg)``, or ``on_msg(msg, crc32 of the payload)`` with ``crc``."""
        import zlib

        import zenoh

        rel = self.keys.relative(key)

        def deliver(payload: bytes) -> None:
            try:
                msg = decode(cls, payload)
            except ProtocolError as exc:
                self.inbox.reject(rel, str(exc))
                return
            except Exception as exc:  # never let a callback raise into Zenoh
                self.inbox.reject(rel, f"unexpected: {exc!r}")
                return
            if crc:
                on_msg(msg, zlib.crc32(payload))
            else:
                on_msg(msg)

        def cb(sample) -> None:
            if self._line is None:
                deliver(sample.payload.to_bytes())
                return
            try:
                payload = sample.payload.to_bytes()
                for release_s in self.impairment.schedule(rel, self._line.clock()):
                    self._line.put(release_s, (deliver, payload))
            except Exception as exc:
                self.inbox.reject(rel, f"unexpected: {exc!r}")

        kwargs = {"allowed_origin": zenoh.Locality.REMOTE} if remote_only else {}
        sub = self.session.declare_subscriber(key, cb, **kwargs)
        self._subs.append(sub)
        return sub

    def _watch_clock(self, on: bool) -> None:
        """Hear the clock only while odometry is overdue (feedback thread only). The clock tells
        a pausing world (lockstep waits for a slow agent: the clock goes on, odometry stops)
        from a lost one, which is all it is needed for; heard all the time, its 100 Hz were a
        third of the messages an agent received (each ~75 us of CPU in Zenoh and Python)."""
        if on and self._clock_sub is None:
            self.inbox.take("clock")  # a clock from an earlier watch says nothing about now
            self._clock_sub = self._subscribe(
                self.keys.clock(), Clock, lambda m: self.inbox.put("clock", m, wake=False)
            )
        elif not on and self._clock_sub is not None:
            sub, self._clock_sub = self._clock_sub, None
            self._subs.remove(sub)
            _quietly(sub.undeclare)

    def _on_odom(self, msg: Odom) -> None:
        with self.poses_lock:
            self.poses.add(msg.stamp, msg.p, msg.yaw)
        if msg.plan_stamp > self._heard_plan_s:
            self._heard_plan_s = float(msg.plan_stamp)
            self._latency_s = max(0.0, msg.plan_since - msg.plan_stamp)
        # Wake the feedback thread only for the odometry that starts a cycle (half of it at 50
        # Hz odometry and 25 Hz plans). The boundary read here only grows, and only after the
        # feedback thread took the odometry that was due: a stale read wakes it for nothing,
        # never misses a cycle.
        due = self._next_cycle_s
        self.inbox.put("odom", msg, wake=due is None or msg.stamp >= due - 1e-9)

    def start(self) -> None:
        import zenoh

        k = self.keys
        if self.impairment is not None:
            from protocol.impair import DelayLine

            self._line = DelayLine(lambda item: item[0](item[1]), name=f"impair-{self.name}")
        self._pubs = {
            "traj": self.session.declare_publisher(k.traj(self.name), express=True),
            "state": self.session.declare_publisher(k.fleet_state(), express=True),
            # Diag blocks on a full queue rather than drop: it is the cycle's record (with the
            # default, drop, a tenth of the diags of a loaded 7-robot fleet never reached the
            # recorder). It is put after the trajectory, so a wait never delays a plan.
            "diag": self.session.declare_publisher(
                k.diag(self.name), congestion_control=zenoh.CongestionControl.BLOCK
            ),
            "goal_ack": self.session.declare_publisher(
                k.goal_ack(self.name), congestion_control=zenoh.CongestionControl.BLOCK
            ),
            "impair": self.session.declare_publisher(
                k.impair(self.name), congestion_control=zenoh.CongestionControl.BLOCK
            ),
            "prep": self.session.declare_publisher(
                k.prep(self.name), congestion_control=zenoh.CongestionControl.BLOCK
            ),
            # The cycle's regions, put right after its diag, as the diag is (they were a Diag's
            # fields: ~5 KB a cycle that every viewer of the timings had to take too).
            "regions": self.session.declare_publisher(
                k.regions(self.name), congestion_control=zenoh.CongestionControl.BLOCK
            ),
            # For a viewer: dropped rather than waited for.
            "debug": self.session.declare_publisher(k.debug(self.name)),
        }
        # Only odometry wakes the feedback thread (it waits for the odometry that crosses a cycle
        # boundary); scan and goal are read when it runs, the clock only while odometry is late.
        self._subscribe(k.odom(self.name), Odom, self._on_odom)
        self._subscribe(k.scan(self.name), Scan, self._on_scan)
        self._subscribe(k.goal(self.name), Goal, lambda m: self.inbox.put("goal", m, wake=False))
        self._subscribe(k.fleet_state(), State, self.inbox.push_state, remote_only=True, crc=True)
        self._token = self.session.liveliness().declare_token(k.alive(self.name))
        self._debug_sub = self.session.liveliness().declare_subscriber(
            k.debug_tokens(self.name), self._on_debug_token, history=True
        )
        for target, name in (
            (self._preparation_loop, "preparation"),
            (self._feedback_loop, "feedback"),
        ):
            t = threading.Thread(target=self._guard, args=(target,), name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def _on_debug_token(self, sample) -> None:
        """A viewer declared or undeclared this robot's debug token."""
        import zenoh

        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.PUT:
            self._watchers = self._watchers | {key}
        else:
            self._watchers = self._watchers - {key}

    @property
    def watched(self) -> bool:
        """Whether a viewer's debug token for this robot is declared."""
        return bool(self._watchers)

    def _on_scan(self, msg: Scan) -> None:
        self.inbox.put("scan", msg, wake=False)
        with self._prep_cond:
            self._scan_pending = True
            self._prep_cond.notify_all()

    def stop(self) -> None:
        self._stop.set()
        with self._prep_cond:
            self._prep_cond.notify_all()
        with self.inbox.cond:
            self.inbox.cond.notify_all()
        for t in self._threads:
            t.join(timeout=5.0)
        for s in self._subs:
            _quietly(s.undeclare)
        self._subs.clear()
        if self._debug_sub is not None:
            _quietly(self._debug_sub.undeclare)
            self._debug_sub = None
        if self._line is not None:
            self._line.close()
        if self._token is not None:
            _quietly(self._token.undeclare)
            self._token = None
        for p in self._pubs.values():
            _quietly(p.undeclare)
        self._pubs.clear()

    def _guard(self, loop) -> None:
        """Run a thread's loop; an unexpected exception is logged and the loop restarted, so one
        bad cycle never silently kills planning."""
        try:
            self._guarded(loop)
        finally:
            self.thread_cpu_s[threading.current_thread().name] = time.thread_time()

    def _guarded(self, loop) -> None:
        while not self._stop.is_set():
            try:
                loop()
                return
            except Exception as exc:  # pragma: no cover - defensive
                self.errors += 1
                print(
                    f"drho-agent {self.name}: {threading.current_thread().name} thread error: "
                    f"{exc!r}",
                    file=self.log,
                    flush=True,
                )
                import traceback

                traceback.print_exc(file=self.log)
                time.sleep(0.05)

    # -- preparation ------------------------------------------------------------------------
    def _preparation_loop(self) -> None:
        early_scan = None
        while not self._stop.is_set():
            with self._prep_cond:
                # (With an Event that was set and cleared, a request whose wake came between the
                # wait timing out and the clear was lost, and the next cycle waited for it in
                # vain: the whole wait, on turtlebots, whose 5 Hz scans were the only other wake.)
                woken = self._prep_cond.wait_for(
                    lambda: (
                        self._stop.is_set()
                        or self._scan_pending
                        or self._prep_req > self._prep_done
                    ),
                    0.1,
                )
                self._scan_pending = False
                req = self._prep_req  # the requests this build answers (it reads the newest plan)
            if self._stop.is_set():
                return
            if not woken and self._static is not None:
                continue  # no scan and no new plan due: nothing to rebuild
            odom = self.inbox.get("odom")
            if odom is None:
                continue
            t0 = time.perf_counter()
            robot_xy = odom.msg.p
            nb_cycle, neighbours = self._neighbours
            scan = self.inbox.take("scan")
            if scan is None:
                scan, early_scan = early_scan, None
            if scan is not None and self.cycles < self.opts.map_after_cycles:
                early_scan, scan = scan, None  # mapped once the neighbours are known
            pose_stamp = -1.0
            if scan is not None:
                with self.poses_lock:
                    poses = self.poses.copy()
                span = poses.span_s
                pose_stamp = span[1] if span else -1.0
                self.core.map_scan(scan.msg, poses, neighbours, robot_xy)
            # Regions along the last plan, for the sample times of the next feedback cycle.
            t_next = self._next_cycle_s if self._next_cycle_s is not None else odom.msg.stamp
            plan = self._plan
            times, regions = self.core.prepare(
                float(odom.msg.stamp), robot_xy, t_next, plan, neighbours
            )
            seq = self._prep_seq
            self._prep_seq += 1
            self._static = (seq, times, regions)
            self._static_t = float(odom.msg.stamp)
            self._prep_ms = (time.perf_counter() - t0) * 1e3
            with self._prep_cond:
                self._prep_done = max(self._prep_done, req)
                self._prep_cond.notify_all()
            trace = PrepTrace(
                stamp=float(odom.msg.stamp),
                seq=seq,
                t_next=float(t_next),
                plan_t0=plan_t0(plan),
                scan_stamp=float(scan.msg.stamp) if scan is not None else -1.0,
                pose_stamp=float(pose_stamp),
                neighbours_cycle=nb_cycle,
                config_crc=self.core.config_crc,
            )
            self._pubs["prep"].put(encode(trace))

    # -- feedback ---------------------------------------------------------------------------
    def _feedback_loop(self) -> None:
        period = self.opts.plan_period_s
        last_odom_seq = -1
        braking = False
        while not self._stop.is_set():
            got = self.inbox.wait(
                lambda due=self._next_cycle_s, seen=last_odom_seq: (
                    self._stop.is_set() or self._odom_due(due, seen)
                ),
                0.1,
            )
            if self._stop.is_set():
                return
            if not got:
                late = self._odom_age_s() > 0.5 * self.opts.lost_timeout_s
                self._watch_clock(late)
                if not braking and self._lost():
                    braking = True
                    self._publish_brake()
                continue
            self._watch_clock(False)
            odom = self.inbox.get("odom")
            last_odom_seq = odom.seq
            braking = False
            t = odom.msg.stamp
            self._next_cycle_s = (math.floor(t / period + 1e-6) + 1) * period
            self._cycle(odom)

    def _odom_due(self, due: float | None, seen_seq: int) -> bool:
        """A new odometry message at or past the next cycle boundary (called under the lock)."""
        o = self.inbox.peek_locked("odom")
        return o is not None and o.seq != seen_seq and (due is None or o.msg.stamp >= due - 1e-9)

    def _odom_age_s(self) -> float:
        """Wall seconds since the newest odometry arrived (0 before any: nothing is late)."""
        odom = self.inbox.get("odom")
        return 0.0 if odom is None else time.perf_counter() - odom.wall_s

    def _lost(self) -> bool:
        """No odometry for ``lost_timeout_s`` wall, and the world is not just pausing (lockstep
        keeps publishing the clock while it waits for slow agents)."""
        now = time.perf_counter()
        odom = self.inbox.get("odom")
        clock = self.inbox.get("clock")
        if odom is None:
            return False  # nothing to brake from yet
        odom_age = now - odom.wall_s
        clock_age = now - clock.wall_s if clock else math.inf
        sim_gap = (clock.msg.stamp - odom.msg.stamp) if clock else 0.0
        return odom_age > self.opts.lost_timeout_s and (
            clock_age > self.opts.lost_timeout_s or sim_gap > self.opts.lost_timeout_s
        )

    def _publish_brake(self) -> None:
        from drho_agent.planning.planner import brake_trajectory

        odom = self.inbox.get("odom").msg
        traj = brake_trajectory(odom.stamp, odom.p, odom.v, odom.a, self.cfg)
        self._pubs["traj"].put(encode(traj))
        self._plan = traj
        print(
            f"drho-agent {self.name}: lost clock/odometry for {self.opts.lost_timeout_s:g} s; "
            "braking and waiting",
            file=self.log,
            flush=True,
        )

    def _cycle(self, odom) -> None:
        t_start = time.perf_counter()
        o: Odom = odom.msg
        states, crcs = self.inbox.take_states()
        tracks = self.core.track(states, o.stamp)
        self._neighbours = (self.cycles, frozen_tracks(tracks))
        goal = self.inbox.take("goal")
        if goal is not None:
            self._answer_goal(goal.msg, o)
        used = []

        def static():
            self._await_regions()
            built = self._static
            if built is None:
                return None
            used.append(built[0])
            return built[1], built[2]

        lead = self._lead_s if self.opts.lead_latency else 0.0
        result = self.core.plan(
            o.stamp, o.p, o.v, o.a, tracks, static=static, previous=self._plan, lead_s=lead
        )
        self._pubs["traj"].put(encode(result.traj))
        measured, self._latency_s = self._latency_s, None
        if measured is not None:
            self._lead_s = self._next_lead(self._lead_s, measured)
        latency_ms = (time.perf_counter() - odom.wall_s) * 1e3
        feedback_ms = (time.perf_counter() - t_start) * 1e3
        self._plan = result.traj
        if self._static is None or o.stamp - self._static_t >= self.opts.regions_period_s:
            with self._prep_cond:
                self._prep_req += 1
                self._prep_cond.notify_all()
        self._pubs["state"].put(encode(State(stamp=o.stamp, p=o.p, v=o.v, a=o.a, size=self.size)))
        if o.stamp - self._ack_t >= ACK_PERIOD_S:  # for late joiners: the world, a recorder
            self._publish_ack(o.stamp, self.core.active_goal[0], True, "")
        if self._line is not None and o.stamp - self._impair_t >= ACK_PERIOD_S:
            self._publish_impair(o.stamp)
        self._pubs["diag"].put(
            encode(
                self._diag(
                    o.stamp,
                    result,
                    feedback_ms,
                    latency_ms,
                    len(tracks),
                    used[0] if used else -1,
                    crcs,
                    lead,
                )
            )
        )
        self._pubs["regions"].put(
            encode(Regions(stamp=o.stamp, cycle=self.cycles, **region_fields(result)))
        )
        if self._watchers and o.stamp - self._debug_t >= DEBUG_PERIOD_S - 1e-9:
            self._publish_debug(o, result)
        self.cycles += 1

    def _publish_debug(self, o: Odom, result) -> None:
        """What this cycle planned around, for the viewer watching: the map's shapes and the
        neighbours (the frozen copies: the live tracks are left alone) predicted at the
        cycle's sample times."""
        msg = debug_message(
            o.stamp,
            self.cycles,
            self.core.map_shapes,
            self._neighbours[1],
            result.region_times,
            o.p,
        )
        self._pubs["debug"].put(encode(msg))
        self._debug_t = float(o.stamp)
        self.debug_sent += 1

    def _next_lead(self, lead_s: float, measured_s: float) -> float:
        """The lead for the next plan: a new sim-time latency folded into the average."""
        w = self.opts.lead_ewma
        return min(self.opts.max_lead_s, max(0.0, (1.0 - w) * lead_s + w * max(0.0, measured_s)))

    def _answer_goal(self, goal: Goal, o: Odom) -> None:
        """Plan to ``goal`` unless it is refused, and say which (a ``GoalAck``)."""
        ans = self.core.answer_goal(goal, o.p)
        if not ans.accepted and not ans.logged:
            print(
                f"drho-agent {self.name}: goal {goal.id} refused: {ans.reason}",
                file=self.log,
                flush=True,
            )
        self._publish_ack(o.stamp, goal.id, ans.accepted, ans.reason)

    def _publish_impair(self, stamp: float) -> None:
        import json

        from protocol.impair import to_text

        stats = {"specs": self.impairment.stats(), "line": self._line.stats()}
        report = ImpairReport(
            stamp=stamp,
            specs=tuple(to_text(s) for s in self.impairment.specs),
            stats=json.dumps(stats, separators=(",", ":")),
        )
        self._pubs["impair"].put(encode(report))
        self._impair_t = stamp

    def _publish_ack(self, stamp: float, goal_id: int, accepted: bool, reason: str) -> None:
        ack = GoalAck(
            stamp=stamp,
            id=goal_id,
            accepted=accepted,
            reason=reason,
            waypoints=self.core.active_goal[1],
        )
        self._pubs["goal_ack"].put(encode(ack))
        self._ack_t = stamp

    def _await_regions(self) -> None:
        """Wait (at most ``regions_wait_s`` wall) for the region rebuild asked for by an earlier
        cycle. It normally finished long ago (1-4 ms of work in a 40 ms period); on a loaded
        machine it may not have run yet, and planning with regions built along a plan several
        cycles old let robots into each other (a 1 mm contact in a 4-robot circle swap, seen only
        while a benchmark loaded both cores). Lockstep waits for plans anyway; free-running, the
        wait is bounded and rare."""
        with self._prep_cond:
            if self._prep_done < self._prep_req:
                self._prep_cond.wait_for(
                    lambda: self._prep_done >= self._prep_req or self._stop.is_set(),
                    self.opts.regions_wait_s,
                )

    def _diag(
        self, stamp, result, feedback_ms, latency_ms, n_tracks, prep_seq, crcs, lead_s
    ) -> Diag:
        t = result.timings_ms
        return Diag(
            stamp=stamp,
            feedback_ms=feedback_ms,
            preparation_ms=self._prep_ms,
            solve_ms=float(t.get("solve", 0.0)),
            latency_ms=latency_ms,
            qp_status=int(result.status),
            iterations=int(result.iterations),
            fallback=result.fallback,
            tracks=n_tracks,
            obstacles=len(self.local_map),
            dropped=self.inbox.dropped_total,
            cycle=self.cycles,
            prep_seq=prep_seq,
            states_crc=np.asarray(crcs, np.uint32),
            lead_s=lead_s,
            **mode_fields(result),
        )


def _quietly(fn) -> None:
    try:
        fn()
    except Exception:
        pass
