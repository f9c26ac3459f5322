"""The world node's pure parts (rates, pacing, lockstep bookkeeping, drop counting) and its loop
driven against a fake simulator and a fake Zenoh session (no network)."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
import zenoh

import protocol
from drho_world.node import (
    MAX_DROP_KEYS,
    DropLog,
    LockstepGate,
    Mailbox,
    NodeOptions,
    Pacer,
    Periodic,
    Progress,
    WorldNode,
    format_progress,
)
from protocol import Keys

# -- Periodic -----------------------------------------------------------------------------------


def test_periodic_fires_once_per_period_at_or_after_each_multiple():
    p = Periodic(0.02)
    assert p.due(0.0)
    assert not p.due(0.0)
    assert not p.due(0.0199)
    assert p.due(0.02 - 1e-9)  # accumulated float error must not skip a period
    assert not p.due(0.03)
    assert p.due(0.04)


def test_periodic_skips_missed_periods_instead_of_bursting():
    p = Periodic(0.02)
    assert p.due(0.0)
    assert p.due(0.071)
    assert not p.due(0.079)
    assert p.due(0.08)


def test_periodic_does_not_drift_over_a_long_run():
    dt, period, n = 0.005, 0.02, 40_000  # 200 s at 200 Hz
    p = Periodic(period)
    t, fired = 0.0, 0
    for _ in range(n + 1):
        fired += p.due(t)
        t += dt
    assert fired == n // 4 + 1


def test_periodic_rejects_nonpositive_period():
    with pytest.raises(ValueError):
        Periodic(0.0)


# -- Pacer --------------------------------------------------------------------------------------


def test_pacer_sleeps_until_sim_time_matches_rtf_times_wall():
    p = Pacer(rtf=2.0)
    p.rebase(0.0, 100.0)
    assert p.delay_s(1.0, 100.2) == pytest.approx(0.3)  # 1 s sim at 2x = 0.5 s wall
    assert p.delay_s(1.0, 100.6) == 0.0


def test_pacer_rtf_zero_never_sleeps():
    p = Pacer(rtf=0.0)
    assert p.delay_s(1e6, 0.0) == 0.0


def test_pacer_rebases_after_a_long_stall_rather_than_catching_up():
    p = Pacer(rtf=1.0, max_lag_s=0.25)
    p.rebase(0.0, 0.0)
    assert p.delay_s(1.0, 3.0) == 0.0  # 2 s behind: rebase at (1.0, 3.0)
    # Now 0.1 s of sim time needs 0.1 s of wall time again, not 0.
    assert p.delay_s(1.1, 3.0) == pytest.approx(0.1)


@pytest.mark.parametrize("rtf", [-1.0, math.inf, math.nan])
def test_pacer_rejects_bad_rtf(rtf):
    with pytest.raises(ValueError):
        Pacer(rtf)


# -- LockstepGate -------------------------------------------------------------------------------


def test_gate_waits_only_for_live_agents_without_an_answer():
    g = LockstepGate(["a", "b", "c"])
    assert g.waiting_for(0.0) == []  # nobody live: nobody waited for
    g.set_live("a", True)
    g.set_live("c", True)
    g.set_live("zz", True)  # not a scenario robot: ignored
    assert g.live == {"a", "c"}
    assert g.waiting_for(0.04) == ["a", "c"]
    g.note_trajectory("a", 0.04 - 5e-7)  # within tolerance
    g.note_trajectory("c", 0.02)  # stale
    assert g.waiting_for(0.04) == ["c"]
    g.note_trajectory("c", 0.08)
    g.note_trajectory("c", 0.0)  # an older, reordered answer does not regress
    assert g.waiting_for(0.08) == ["a"]
    g.set_live("a", False)  # agent gone: stop waiting for it
    assert g.waiting_for(0.08) == []
    assert g.missing() == ["a", "b"]
    assert not g.all_present()


def test_gate_counts_timeouts_per_robot():
    g = LockstepGate(["a", "b"])
    g.note_timeout(["a"])
    g.note_timeout(["a", "b"])
    assert g.timeouts == 2
    assert g.timed_out_robots == {"a": 2, "b": 1}


# -- DropLog ------------------------------------------------------------------------------------


def test_droplog_counts_every_drop_and_rate_limits_the_log():
    lines, now = [], [0.0]
    d = DropLog(write=lines.append, clock=lambda: now[0], interval_s=2.0)
    for _ in range(5):
        d.drop("robot/a/traj", "bad message", "not msgpack")
    d.drop("robot/b/traj", "unknown robot")
    assert d.total == 6
    assert d.by_reason() == {"robot/a/traj: bad message": 5, "robot/b/traj: unknown robot": 1}
    assert len(lines) == 2  # the first of each (key, reason)
    now[0] = 2.5
    d.drop("robot/a/traj", "bad message")
    assert len(lines) == 3 and "6 so far" in lines[-1]
    assert "robot/a/traj: bad message x6" in d.summary()


def test_droplog_bounds_distinct_keys():
    d = DropLog(write=lambda s: None)
    for i in range(MAX_DROP_KEYS + 50):
        d.drop(f"robot/r{i}/traj", "unknown robot")
    assert len(d.counts) <= MAX_DROP_KEYS + 1
    assert d.total == MAX_DROP_KEYS + 50
    assert d.counts[("robot/*/traj", "unknown robot")] == 50


# -- Mailbox ------------------------------------------------------------------------------------


def _traj(stamp: float, degree: int = 2) -> protocol.Trajectory:
    ctrl = np.column_stack([np.linspace(0, 1, 6), np.zeros(6)])
    return protocol.Trajectory(stamp=stamp, t0=stamp, dt_knot=0.5, degree=degree, ctrl=ctrl)


def test_mailbox_is_latest_wins_and_drain_empties_it():
    m = Mailbox()
    m.put_traj("a", _traj(0.1))
    m.put_traj("a", _traj(0.2))
    m.put_live("a", True)
    m.put_live("a", False)
    assert m.wait(10.0)  # pending: returns at once
    box = m.drain()
    assert box.trajs["a"].stamp == 0.2 and box.live == {"a": False}
    assert not m.drain()
    assert not m.wait(0.01)


def test_mailbox_wait_wakes_on_put_from_another_thread():
    m = Mailbox()
    threading.Timer(0.05, lambda: m.put_goal("a", object())).start()
    assert m.wait(5.0)


# -- Progress -----------------------------------------------------------------------------------


def test_progress_line_once_per_interval_with_measured_rtf():
    out, now = [], [0.0]
    p = Progress(out.append, tty=False, interval_s=1.0, clock=lambda: now[0])
    p.maybe(0.0, 0, 3, 0)
    now[0] = 0.5
    p.maybe(1.0, 0, 3, 0)
    assert out == []
    now[0] = 1.0
    p.maybe(2.0, 1, 3, 4)
    assert out == [format_progress(2.0, 2.0, 1, 3, 4) + "\n"]
    assert out[0] == "t=2.0s rtf=2.00 reached=1/3 dropped=4\n"


def test_progress_uses_carriage_return_only_on_a_tty():
    out, now = [], [0.0]
    p = Progress(out.append, tty=True, clock=lambda: now[0])
    p.maybe(0.0, 0, 1, 0)
    now[0] = 1.0
    p.maybe(1.0, 0, 1, 0)
    p.finish()
    assert out[0].startswith("\r") and not out[0].endswith("\n") and out[-1] == "\n"


# -- the loop, against fakes --------------------------------------------------------------------


class FakeSimError(Exception):
    pass


class FakeSim:
    """Moves nothing; records what the node gives it; a scan every 0.1 s, an event at 0.05 s."""

    def __init__(self, names=("a", "b"), reached_after_s=math.inf):
        self.t = 0.0
        self.physics_dt_s = 0.005
        self.robot_names = list(names)
        self.trajs: dict[str, list] = {n: [] for n in names}
        self.applied_at: dict[str, list] = {}  # (trajectory stamp, sim time it was applied)
        self.goals: dict[str, list] = {n: [] for n in names}
        self.dropped_plans: list = []
        self.reached_after_s = reached_after_s
        self._steps = 0
        self._scans: list = []
        self._events: list = []

    def step(self):
        self._steps += 1
        self.t = self._steps * self.physics_dt_s
        if self._steps % 20 == 0:
            for n in self.robot_names:
                self._scans.append(
                    (
                        n,
                        protocol.Scan(
                            stamp=self.t - 0.1,
                            dt=0.1 / 4,
                            angle_min=0.0,
                            angle_inc=math.pi / 2,
                            range_min=0.1,
                            range_max=5.0,
                            ranges=np.full(4, np.inf, np.float32),
                        ),
                    )
                )
        if self._steps == 10:
            self._events.append(
                protocol.Event(
                    stamp=self.t, kind="collision_begin", a="a", b="obstacle:0", depth=0.01
                )
            )

    def set_trajectory(self, name, traj):
        if traj.degree > 5:
            raise FakeSimError("degree above 5")
        self.trajs[name].append(traj)
        self.applied_at.setdefault(name, []).append((traj.stamp, self.t))

    def set_goal(self, name, goal):
        self.goals[name].append(goal)

    def drop_plan(self, name):
        self.dropped_plans.append((name, self.t))

    def waypoints(self, name):
        return self.goals[name][-1].waypoints if self.goals[name] else ()

    def odom(self, name):
        z = np.zeros(2)
        return protocol.Odom(stamp=self.t, p=z, v=z, a=z, yaw=0.0, yaw_rate=0.0)

    def pop_scans(self):
        out, self._scans = self._scans, []
        return out

    def pop_events(self):
        out, self._events = self._events, []
        return out

    def all_reached(self):
        return self.t >= self.reached_after_s

    def truth(self):
        n = len(self.robot_names)
        return protocol.Truth(
            stamp=self.t,
            names=tuple(self.robot_names),
            p=np.zeros((n, 2)),
            v=np.zeros((n, 2)),
            yaw=np.zeros(n),
            goal=np.zeros((n, 2)),
            reached=np.full(n, int(self.all_reached()), np.uint8),
        )

    def map_message(self):
        return protocol.Map(stamp=self.t, scenario="fake", obstacles=(), robots=())


class _Payload:
    def __init__(self, data: bytes):
        self._data = data

    def to_bytes(self) -> bytes:
        return self._data


class FakeSample:
    def __init__(self, key, data=b"", kind=zenoh.SampleKind.PUT):
        self.key_expr = key
        self.payload = _Payload(data)
        self.kind = kind


class _Decl:
    def __init__(self, log, what):
        self._log, self._what = log, what

    def undeclare(self):
        self._log.append(self._what)


class FakePub(_Decl):
    def __init__(self, session, key):
        super().__init__(session.undeclared, key)
        self.session, self.key = session, key

    def put(self, data):
        self.session.puts.append((self.key, bytes(data)))
        for hook in self.session.on_put:
            hook(self.key, data)


class FakeSession:
    def __init__(self):
        self.puts: list[tuple[str, bytes]] = []
        self.subs: dict[str, object] = {}
        self.alive_cb = None
        self.on_put: list = []
        self.undeclared: list = []
        self.queryable = None

    def declare_publisher(self, key, **kw):
        return FakePub(self, key)

    def declare_subscriber(self, key, cb, **kw):
        self.subs[key] = cb
        return _Decl(self.undeclared, key)

    def declare_queryable(self, key, cb, **kw):
        self.queryable = cb
        return _Decl(self.undeclared, key)

    def liveliness(self):
        session = self

        class L:
            def declare_subscriber(self, key, cb, history=False):
                session.alive_cb = cb
                return _Decl(session.undeclared, key)

        return L()

    # test side
    def send(self, key, data):
        for pattern, cb in self.subs.items():
            if _matches(pattern, key):
                cb(FakeSample(key, data))

    def count(self, key):
        return sum(1 for k, _ in self.puts if k == key)

    def decoded(self, cls, key):
        return [protocol.decode(cls, d) for k, d in self.puts if k == key]


def _matches(pattern: str, key: str) -> bool:
    p, k = pattern.split("/"), key.split("/")
    return len(p) == len(k) and all(a in ("*", b) for a, b in zip(p, k, strict=True))


def make_node(sim=None, impairment=None, **opts):
    sim = sim or FakeSim()
    session = FakeSession()
    keys = Keys("unit")
    errs: list[str] = []
    o = NodeOptions(**{"rtf": 0.0, "progress": False, **opts})
    node = WorldNode(
        sim,
        session,
        keys,
        o,
        sim_error=FakeSimError,
        write_err=errs.append,
        impairment=impairment,
    )
    node.open()
    return node, sim, session, keys, errs


def test_free_run_publishes_each_stream_at_its_rate_and_ends_at_the_duration():
    node, sim, s, k, _ = make_node(duration_s=0.5)
    summary = node.run()
    assert summary.ended_by == "duration"
    assert sim.t == pytest.approx(0.5)
    # Rates of docs/design.md: clock 100 Hz, odom/truth 50 Hz, map 1 Hz, counting t = 0 and the end.
    assert s.count(k.clock()) == 51
    for n in ("a", "b"):
        assert s.count(k.odom(n)) == 26
        assert s.count(k.scan(n)) == 5
    assert s.count(k.truth()) == 26
    assert s.count(k.world_map()) == 1
    assert [e.kind for e in s.decoded(protocol.Event, k.events())] == ["collision_begin"]
    stamps = [c.stamp for c in s.decoded(protocol.Clock, k.clock())]
    assert stamps == sorted(stamps) and stamps[-1] == pytest.approx(0.5)
    assert summary.published["clock"] == 51


def test_inbound_trajectories_are_decoded_applied_latest_wins_and_bad_ones_counted():
    node, sim, s, k, errs = make_node(duration_s=0.05)
    s.send(k.traj("a"), protocol.encode(_traj(0.0)))
    s.send(k.traj("a"), protocol.encode(_traj(0.01)))  # supersedes the first before a step
    s.send(k.traj("b"), b"\x00garbage")
    s.send(k.traj("ghost"), protocol.encode(_traj(0.0)))
    s.send(k.traj("b"), protocol.encode(_traj(0.0, degree=7)))  # decodes, the sim rejects it
    bad = protocol.encode(_traj(0.0))[:-3]
    s.send(k.goal_ack("a"), bad)
    wps = (protocol.Waypoint(p=np.array([1.0, 2.0])),)
    ack = protocol.GoalAck(stamp=0.0, id=3, accepted=True, reason="", waypoints=wps)
    s.send(k.goal_ack("b"), protocol.encode(ack))
    s.send(k.goal_ack("b"), protocol.encode(ack))  # the agent's repeat: applied once
    s.send(k.goal("b"), protocol.encode(protocol.Goal(stamp=0.0, waypoints=wps)))  # not heard
    summary = node.run()
    assert [t.stamp for t in sim.trajs["a"]] == [0.01]
    assert sim.trajs["b"] == []
    assert len(sim.goals["b"]) == 1 and np.allclose(sim.goals["b"][0].waypoints[0].p, [1, 2])
    assert summary.drops == {
        "robot/a/goal_ack: bad message": 1,
        "robot/b/traj: bad message": 1,
        "robot/b/traj: rejected by the sim": 1,
        "robot/ghost/traj: unknown robot": 1,
    }
    assert summary.dropped == 4
    assert len(errs) == 4 and all("dropped message on robot/" in e for e in errs)
    assert "dropped 4" in summary.line()


def test_map_queryable_replies_with_the_map():
    node, sim, s, k, _ = make_node()
    replies = []

    class Q:
        def reply(self, key, data):
            replies.append((key, data))

    s.queryable(Q())
    assert replies[0][0] == k.world_map()
    assert protocol.decode(protocol.Map, replies[0][1]).scenario == "fake"


def test_stop_when_reached_ends_after_the_hold_time():
    node, sim, s, k, _ = make_node(
        FakeSim(reached_after_s=0.3), duration_s=10.0, stop_when_reached=True, reached_hold_s=1.0
    )
    summary = node.run()
    assert summary.ended_by == "reached"
    assert sim.t == pytest.approx(1.3)
    assert summary.reached == 2
    assert s.decoded(protocol.Truth, k.truth())[-1].stamp == pytest.approx(sim.t)


def test_stop_from_another_thread_ends_the_run():
    node, sim, s, k, _ = make_node(duration_s=1e9, rtf=1.0)
    threading.Timer(0.2, node.stop).start()
    summary = node.run()
    assert summary.ended_by == "stopped"
    assert 0.0 < sim.t < 100.0
    node.close()
    assert len(s.undeclared) >= 4 + 2 * 2


def _answering_agent(s, k, names, period_s=None):
    """Answer every odom of ``names`` (only those on a ``period_s`` boundary, like a real agent,
    when given) with a trajectory stamped at the odom's stamp."""

    def hook(key, data):
        for n in names:
            if key == k.odom(n):
                stamp = protocol.decode(protocol.Odom, data).stamp
                if period_s and abs(stamp / period_s - round(stamp / period_s)) > 1e-6:
                    continue
                s.send(k.traj(n), protocol.encode(_traj(stamp)))

    s.on_put.append(hook)


@pytest.mark.parametrize("lag", [0, 1])
def test_lockstep_applies_each_answer_lag_periods_after_its_boundary(lag):
    node, sim, s, k, _ = make_node(
        duration_s=0.4, lockstep=True, lockstep_timeout_s=5.0, plan_period_s=0.04, lockstep_lag=lag
    )
    for n in ("a", "b"):
        s.alive_cb(FakeSample(k.alive(n)))
    _answering_agent(s, k, ["a", "b"], period_s=0.04)
    summary = node.run()
    assert summary.lockstep_timeouts == 0
    applied = sim.applied_at["a"]
    boundaries = [st for st, _ in applied]
    assert len(set(boundaries)) >= 9  # every boundary 0 .. 0.36 answered
    for stamp, at in applied:
        # The first boundary (t = 0) is always waited for in place: there is no plan yet.
        expect = stamp if stamp < 1e-9 else stamp + lag * 0.04
        assert at == pytest.approx(expect, abs=1e-9), (stamp, at)


def test_lockstep_with_answering_agents_never_times_out():
    node, sim, s, k, _ = make_node(
        duration_s=0.4, lockstep=True, lockstep_timeout_s=5.0, lockstep_lag=0
    )
    for n in ("a", "b"):
        s.alive_cb(FakeSample(k.alive(n)))
    _answering_agent(s, k, ["a", "b"])
    summary = node.run()
    assert summary.lockstep_timeouts == 0
    assert sim.t == pytest.approx(0.4)
    # The trajectory answering a boundary is applied before the sim steps past it.
    assert any(abs(t.stamp - 0.2) < 1e-9 for t in sim.trajs["a"])


def test_lockstep_without_answers_times_out_at_every_boundary():
    node, sim, s, k, errs = make_node(
        duration_s=0.2, lockstep=True, lockstep_timeout_s=0.02, plan_period_s=0.04
    )
    s.alive_cb(FakeSample(k.alive("a")))
    _answering_agent(s, k, ["b"])  # b answers but is not live: irrelevant either way
    summary = node.run()
    # Boundaries 0, 0.04, ..., 0.16 are waited for; 0.2 is the end.
    assert summary.lockstep_timeouts == 5
    assert node.gate.timed_out_robots == {"a": 5}
    assert any("lockstep: no trajectory from a" in e for e in errs)


def test_lockstep_stops_waiting_for_an_agent_that_is_gone():
    node, sim, s, k, _ = make_node(duration_s=0.2, lockstep=True, lockstep_timeout_s=30.0)
    s.alive_cb(FakeSample(k.alive("a")))

    def hook(key, data):  # the agent dies as soon as it gets its first odom
        if key == k.odom("a"):
            s.alive_cb(FakeSample(k.alive("a"), kind=zenoh.SampleKind.DELETE))

    s.on_put.append(hook)
    summary = node.run()
    assert summary.lockstep_timeouts == 0 and sim.t == pytest.approx(0.2)
    # Its robot brakes at once rather than follow its last plan until that goes stale.
    assert {name for name, _ in sim.dropped_plans} == {"a"} and sim.dropped_plans[0][1] < 0.05


def test_start_hold_waits_for_every_agent_then_starts():
    node, sim, s, k, errs = make_node(duration_s=0.1, lockstep=True, wait_agents_s=10.0)

    def later():
        for n in ("a", "b"):
            s.alive_cb(FakeSample(k.alive(n)))

    threading.Timer(0.3, later).start()
    _answering_agent(s, k, ["a", "b"])
    summary = node.run()
    assert summary.lockstep_timeouts == 0
    held = [c.stamp for c in s.decoded(protocol.Clock, k.clock())]
    assert held.count(0.0) >= 3  # clock kept coming at t = 0 while holding
    assert any("holding" in e for e in errs) and any("all 2 agents up" in e for e in errs)


def test_start_hold_gives_up_after_wait_agents():
    node, sim, s, k, errs = make_node(duration_s=0.05, wait_agents_s=0.1)
    summary = node.run()
    assert summary.ended_by == "duration"
    assert any("--wait-agents 0.1 s passed; missing: a, b" in e for e in errs)


def test_run_summary_gives_the_real_time_factor_after_the_wait_for_agents_too():
    from drho_world.node import RunSummary

    base = dict(
        sim_s=30.0,
        wall_s=34.0,
        ended_by="reached",
        reached=2,
        robots=2,
        drops={},
        dropped=0,
        lockstep_timeouts=0,
        published={},
    )
    assert (
        "(rtf 0.88; 1.00 after 4.0 s waiting for agents)" in RunSummary(**base, hold_s=4.0).line()
    )
    assert "(rtf 0.88)" in RunSummary(**base).line()


def test_the_process_table_gives_the_real_time_factor_over_the_running_time():
    from drho_world.launcher import format_processes

    procs = {"world": {"role": "world", "cpu_s": 6.0, "cpu_s_per_sim_s": 0.2, "peak_rss_mb": 57.0}}
    head = format_processes(procs, 30.0, 36.0, 31.0).splitlines()[0]
    assert head == (
        "processes (sim 30.0 s in 36.0 s wall: 31.0 s running at 0.97 x real time, "
        "5.0 s starting and stopping):"
    )
    assert (
        format_processes(procs, 30.0, 36.0).splitlines()[0]
        == "processes (sim 30.0 s in 36.0 s wall):"
    )


def test_same_waypoints_tells_a_repeated_goal_from_a_new_one():
    from drho_world.node import same_waypoints

    a = (
        protocol.Waypoint(p=np.array([1.0, 2.0])),
        protocol.Waypoint(p=np.array([3.0, 0.0]), t=5.0),
    )
    same = (
        protocol.Waypoint(p=np.array([1.0, 2.0])),
        protocol.Waypoint(p=np.array([3.0, 0.0]), t=5.0),
    )
    assert same_waypoints(a, same)
    assert not same_waypoints(a, a[:1])
    assert not same_waypoints(a, (a[0], protocol.Waypoint(p=np.array([3.0, 0.0]), t=6.0)))
    assert not same_waypoints(
        a, (a[0], protocol.Waypoint(p=np.array([3.0, 0.0]), t=5.0, v=np.array([0.1, 0.0])))
    )


def test_impaired_trajectories_are_dropped_as_configured_and_reported():
    import json

    from protocol.impair import Impairment, parse_specs

    imp = Impairment(parse_specs(["robot/a/traj:loss=1", "robot/*/traj"]), seed=1)
    node, sim, s, k, _ = make_node(duration_s=1.2, impairment=imp)
    s.send(k.traj("a"), protocol.encode(_traj(0.0)))
    s.send(k.traj("b"), protocol.encode(_traj(0.0)))
    node.run()
    node.close()
    assert sim.trajs["a"] == [] and len(sim.trajs["b"]) == 1  # a's lost, b's passed through
    reports = s.decoded(protocol.ImpairReport, k.impair())
    assert len(reports) >= 2 and reports[0].specs == ("robot/a/traj:loss=1", "robot/*/traj")
    stats = json.loads(reports[-1].stats)["specs"]
    assert stats["robot/a/traj:loss=1"]["dropped"] == 1
    assert stats["robot/*/traj"]["received"] == 1
