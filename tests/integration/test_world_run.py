"""A real ``python -m drho_world run`` process, with a test Zenoh session playing the agents.

The world listens on ``tcp/127.0.0.1:<port>``; the test session connects to it. Each test uses
its own namespace and port and kills what it started.
"""

from __future__ import annotations

import math
import queue
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

import protocol
from protocol import Keys
from tests.helpers import gate_toml, wait_for

pytestmark = pytest.mark.integration


# -- helpers ------------------------------------------------------------------------------------


def write_scenario(
    tmp_path: Path, robots: str, obstacles: str = "", duration_s: float = 30.0, name: str = "t"
) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(f'name = "{name}"\nduration_s = {duration_s}\n{obstacles}\n{robots}\n')
    return path


def disc(name: str, x: float, y: float, goal: tuple[float, float] | None = None) -> str:
    s = f'[[robots]]\nname = "{name}"\nmodel = "disc"\nstart = [{x}, {y}]\n'
    if goal is not None:
        s += f"goal = [{goal[0]}, {goal[1]}]\n"
    return s


def box(cx: float, cy: float, w: float, h: float) -> str:
    return f'[[obstacles]]\nkind = "box"\ncenter = [{cx}, {cy}]\nsize = [{w}, {h}]\n'


def start_world(procs, scenario, port: int, ns: str, *extra: str, name: str = "world"):
    return procs.start(
        "run",
        str(scenario),
        "--namespace",
        ns,
        "--listen",
        f"tcp/127.0.0.1:{port}",
        *extra,
        name=name,
    )


def line_traj(p0, p1, t0_s: float, speed_mps: float = 0.5, degree: int = 2):
    """A uniform B-spline from rest at ``p0`` to rest at ``p1``, cruising near ``speed_mps``."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    dist = float(np.linalg.norm(p1 - p0))
    k = max(2, math.ceil(dist / 0.25))  # interior spacing 1/k of the way
    s = np.r_[np.zeros(degree - 1), np.linspace(0.0, 1.0, k + 1), np.ones(degree - 1)]
    ctrl = p0 + np.outer(s, p1 - p0)
    dt_knot = max(dist / k / speed_mps, 0.1)  # a zero-length "line" holds position
    return protocol.Trajectory(stamp=t0_s, t0=t0_s, dt_knot=dt_knot, degree=degree, ctrl=ctrl)


class Stream:
    """Decoded messages of one key, kept in arrival order (thread-safe enough for tests)."""

    def __init__(self, session, key: str, cls) -> None:
        self.items: list = []
        self.bad = 0
        self._cls = cls
        self._sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        try:
            self.items.append(protocol.decode(self._cls, sample.payload.to_bytes()))
        except protocol.ProtocolError:
            self.bad += 1

    @property
    def last(self):
        return self.items[-1] if self.items else None


class Agent:
    """Plays one robot's agent: answers each odom with ``plan(odom)`` (a Trajectory or None),
    from a worker thread so the Zenoh callback never blocks; optionally declares liveliness."""

    def __init__(self, session, keys: Keys, name: str, plan=None, alive: bool = False) -> None:
        import zenoh

        self.keys, self.name, self.plan = keys, name, plan
        self.odoms: list[protocol.Odom] = []
        self.sent = 0
        self._q: queue.Queue = queue.Queue()
        self._pub = session.declare_publisher(
            keys.traj(name), congestion_control=zenoh.CongestionControl.BLOCK
        )
        self._sub = session.declare_subscriber(keys.odom(name), self._on_odom)
        self._token = session.liveliness().declare_token(keys.alive(name)) if alive else None
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()

    def _on_odom(self, sample) -> None:
        self._q.put(protocol.decode(protocol.Odom, sample.payload.to_bytes()))

    def _work(self) -> None:
        while True:
            odom = self._q.get()
            if odom is None:
                return
            self.odoms.append(odom)
            plan = self.plan
            traj = plan(odom) if plan is not None else None
            if traj is not None:
                traj.stamp = odom.stamp  # the plan starts from this state
                self._pub.put(protocol.encode(traj))
                self.sent += 1

    def gone(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None

    def stop(self) -> None:
        self._q.put(None)
        self._thread.join(5)


def summary_line(procs, proc) -> str:
    out, err = procs.output(proc)
    lines = [ln for ln in out.splitlines() if ln.startswith("drho-world run:")]
    assert lines, f"no summary line; stdout={out!r} stderr={err[-2000:]!r}"
    return lines[-1]


# -- tests --------------------------------------------------------------------------------------


def test_straight_line_trajectory_is_followed(procs, port, ns, zsession_factory, tmp_path):
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0, goal=(2.0, 0.0)))
    world = start_world(procs, scen, port, ns, "--rtf", "2", "--duration", "20", "--quiet")
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    truth = Stream(s, keys.truth(), protocol.Truth)
    fixed: dict[str, protocol.Trajectory] = {}

    def plan(odom):
        if "t" not in fixed:  # one plan from the first state heard, re-sent with fresh stamps
            fixed["t"] = line_traj(odom.p, (2.0, 0.0), odom.stamp)
        tr = fixed["t"]
        return protocol.Trajectory(
            stamp=odom.stamp, t0=tr.t0, dt_knot=tr.dt_knot, degree=tr.degree, ctrl=tr.ctrl
        )

    agent = Agent(s, keys, "a", plan)
    wait_for(lambda: fixed, what="the first odom")
    t_end = fixed["t"].t_end
    wait_for(
        lambda: agent.odoms and agent.odoms[-1].stamp > t_end + 2.0,
        timeout=25,
        what="odom past the end of the trajectory",
    )
    last = agent.odoms[-1]
    assert np.linalg.norm(last.p - [2.0, 0.0]) < 0.05
    assert np.linalg.norm(last.v) < 0.05
    # Halfway through, the body is where the trajectory says (tracking error, m).
    mid = min(agent.odoms, key=lambda o: abs(o.stamp - 0.5 * (fixed["t"].t0 + t_end)))
    assert np.linalg.norm(mid.p - protocol.evaluate(fixed["t"], mid.stamp)) < 0.1
    # Truth agrees with odom and flags the robot as at its goal.
    wait_for(lambda: truth.last is not None and truth.last.stamp > t_end + 2.0, what="truth")
    assert truth.last.names == ("a",) and int(truth.last.reached[0]) == 1
    agent.stop()
    assert procs.stop(world) == 0


def test_wall_is_seen_at_its_range(procs, port, ns, zsession_factory, tmp_path):
    # A 0.4 m thick, 4 m tall box whose near face is at x = 1.8; the robot sits at the origin.
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0), box(2.0, 0.0, 0.4, 4.0))
    world = start_world(procs, scen, port, ns, "--rtf", "1", "--quiet")
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    scans = Stream(s, keys.scan("a"), protocol.Scan)
    odom = Stream(s, keys.odom("a"), protocol.Odom)
    wait_for(lambda: len(scans.items) >= 2 and odom.last, what="two scans")
    scan, o = scans.items[-1], odom.last
    assert np.linalg.norm(o.v) < 1e-3  # at rest, so every ray is from the same pose
    n = len(scan.ranges)
    ang = o.yaw + scan.angle_min + scan.angle_inc * np.arange(n)
    c, sn = np.cos(ang), np.sin(ang)
    # Ray x(t) = p + r*(c, s) meets the face x = 1.8 at r = (1.8 - px)/c, if |y| <= 2 there.
    with np.errstate(divide="ignore"):
        r_face = np.where(c > 1e-9, (1.8 - o.p[0]) / c, np.inf)
    y_hit = o.p[1] + r_face * sn
    hits = np.isfinite(r_face) & (np.abs(y_hit) < 1.9) & (r_face < scan.range_max - 0.1)
    assert hits.sum() > 20
    assert np.max(np.abs(scan.ranges[hits] - r_face[hits])) < 0.01
    # Looking away from the box there is nothing within range: no return.
    away = c < -0.5
    assert np.all(np.isinf(scan.ranges[away]))
    # The map is served as a queryable, with the box in it.
    replies = list(s.get(keys.world_map(), timeout=5.0))
    maps = [protocol.decode(protocol.Map, r.ok.payload.to_bytes()) for r in replies if r.ok]
    assert maps and [ob.kind for ob in maps[0].obstacles] == ["box"]
    assert np.allclose(maps[0].obstacles[0].c, [2.0, 0.0])
    assert procs.stop(world) == 0


def test_forced_collision_produces_begin_and_end_events(
    procs, port, ns, zsession_factory, tmp_path
):
    # The box's face is at x = 1.3; a 0.2 m disc told to go to x = 3 must hit it.
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0), box(1.5, 0.0, 0.4, 3.0))
    world = start_world(procs, scen, port, ns, "--rtf", "2", "--quiet")
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    events = Stream(s, keys.events(), protocol.Event)
    state = {"traj": None, "phase": "in"}

    def plan(odom):
        begun = any(e.kind == "collision_begin" for e in events.items)
        if state["traj"] is None or (begun and state["phase"] == "in"):
            target = (3.0, 0.0) if not begun else (0.0, 0.0)
            state["phase"] = "in" if not begun else "out"
            state["traj"] = line_traj(odom.p, target, odom.stamp, speed_mps=0.6)
        tr = state["traj"]
        return protocol.Trajectory(
            stamp=odom.stamp, t0=tr.t0, dt_knot=tr.dt_knot, degree=tr.degree, ctrl=tr.ctrl
        )

    agent = Agent(s, keys, "a", plan)
    wait_for(
        lambda: any(e.kind == "collision_end" for e in events.items),
        timeout=25,
        what="collision_end",
    )
    begin = next(e for e in events.items if e.kind == "collision_begin")
    end = next(e for e in events.items if e.kind == "collision_end")
    assert begin.a == "a" and begin.b == "obstacle:0"
    assert end.a == "a" and end.b == "obstacle:0" and end.stamp > begin.stamp
    assert end.depth is not None and end.depth > 0.0
    # Contact happened where the geometry says: the disc's rim at the box face.
    at_contact = min(agent.odoms, key=lambda o: abs(o.stamp - begin.stamp))
    assert abs(at_contact.p[0] - (1.3 - 0.2)) < 0.1
    agent.stop()
    assert procs.stop(world) == 0


def test_garbage_on_traj_is_counted_and_dropped(procs, port, ns, zsession_factory, tmp_path):
    import zenoh

    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0))
    world = start_world(procs, scen, port, ns, "--rtf", "1")
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    clock = Stream(s, keys.clock(), protocol.Clock)
    wait_for(lambda: clock.last, what="clock")
    cc = zenoh.CongestionControl.BLOCK
    pub = s.declare_publisher(keys.traj("a"), congestion_control=cc)
    for i in range(20):
        pub.put(b"\xc1garbage" + bytes([i]))
    nan = line_traj((0, 0), (1, 0), 0.0)
    nan.ctrl[2, 0] = np.nan
    pub.put(protocol.encode(nan))  # well-formed msgpack, but a NaN control point
    s.declare_publisher(keys.traj("ghost"), congestion_control=cc).put(
        protocol.encode(line_traj((0, 0), (1, 0), 0.0))
    )
    t_after = clock.last.stamp
    wait_for(lambda: clock.last.stamp > t_after + 1.0, what="clock still advancing")
    assert procs.stop(world) == 0
    line = summary_line(procs, world)
    out, err = procs.output(world)
    assert "robot/a/traj: bad message x20" in line
    assert "robot/ghost/traj: unknown robot x1" in line
    assert "robot/a/traj: bad ctrl x1" in line
    assert "dropped 22" in line
    assert "dropped message on robot/a/traj" in err
    assert "Traceback" not in err


def test_lockstep_waits_for_answering_agents(procs, port, ns, zsession_factory, tmp_path):
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0, goal=(1.0, 0.0)) + disc("b", 0.0, 2.0))
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    fixed = {}

    def plan_for(name, target):
        def plan(odom):
            if name not in fixed:
                fixed[name] = line_traj(odom.p, target, odom.stamp)
            tr = fixed[name]
            return protocol.Trajectory(
                stamp=odom.stamp, t0=tr.t0, dt_knot=tr.dt_knot, degree=tr.degree, ctrl=tr.ctrl
            )

        return plan

    agents = [
        Agent(s, keys, "a", plan_for("a", (1.0, 0.0)), alive=True),
        Agent(s, keys, "b", plan_for("b", (0.0, 2.0)), alive=True),
    ]
    world = start_world(
        procs,
        scen,
        port,
        ns,
        "--lockstep",
        "--rtf",
        "0",
        "--duration",
        "6",
        "--lockstep-timeout",
        "10",
        "--wait-agents",
        "20",
        "--quiet",
    )
    assert world.wait(28) == 0  # ends by itself at the duration
    wait_for(lambda: agents[0].odoms and agents[0].odoms[-1].stamp > 5.97, what="last odom")
    line = summary_line(procs, world)
    assert "ended by duration" in line and "lockstep timeouts 0" in line
    # Every plan-period boundary's odom was answered before the world stepped on.
    stamps = {
        round(o.stamp / 0.04)
        for o in agents[0].odoms
        if abs(o.stamp / 0.04 - round(o.stamp / 0.04)) < 1e-3
    }
    assert stamps >= set(range(0, 150))
    a_end = agents[0].odoms[-1]
    assert a_end.stamp == pytest.approx(6.0, abs=0.03)
    assert np.linalg.norm(a_end.p - [1.0, 0.0]) < 0.05
    for a in agents:
        a.stop()


def test_lockstep_without_answers_moves_at_the_timeout_pace(
    procs, port, ns, zsession_factory, tmp_path
):
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0))
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    clock = Stream(s, keys.clock(), protocol.Clock)
    agent = Agent(s, keys, "a", plan=None, alive=True)  # live but silent
    world = start_world(
        procs,
        scen,
        port,
        ns,
        "--lockstep",
        "--rtf",
        "0",
        "--duration",
        "5",
        "--lockstep-timeout",
        "0.3",
        "--wait-agents",
        "20",
        "--quiet",
    )
    wait_for(lambda: clock.last and clock.last.stamp >= 0.08, what="two timeouts' worth")
    agent.gone()  # the agent's token goes: the world stops waiting and runs to the end
    assert world.wait(25) == 0
    line = summary_line(procs, world)
    k = int(line.split("lockstep timeouts ")[1].split(",")[0])
    # Each timeout let exactly one plan period (0.04 s) pass; then the rest ran unhindered.
    assert k >= 2
    assert "ended by duration" in line
    _, err = procs.output(world)
    assert "lockstep: no trajectory from a" in err and "agent a gone" in err
    agent.stop()


def test_lockstep_timeouts_bound_sim_time(procs, port, ns, zsession_factory, tmp_path):
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0))
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    clock = Stream(s, keys.clock(), protocol.Clock)
    agent = Agent(s, keys, "a", plan=None, alive=True)
    world = start_world(
        procs,
        scen,
        port,
        ns,
        "--lockstep",
        "--rtf",
        "0",
        "--lockstep-timeout",
        "0.2",
        "--wait-agents",
        "20",
        "--quiet",
    )
    wait_for(lambda: clock.last and clock.last.stamp >= 0.16, what="four timeouts' worth")
    assert procs.stop(world, signal.SIGINT) == 0
    line = summary_line(procs, world)
    k = int(line.split("lockstep timeouts ")[1].split(",")[0])
    sim_s = float(line.split("sim ")[1].split(" s,")[0])
    # Sim time never got more than one plan period past the last boundary it timed out at.
    assert (k - 1) * 0.04 - 1e-6 <= sim_s <= k * 0.04 + 1e-6
    agent.stop()


def test_sigterm_exits_cleanly_and_record_holds_every_channel(
    procs, port, ns, zsession_factory, tmp_path
):
    pytest.importorskip("drho_world.recording.recorder")
    from mcap.reader import make_reader

    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0) + disc("b", 0.0, 1.5))
    rec = tmp_path / "run.mcap"
    world = start_world(procs, scen, port, ns, "--rtf", "1", "--record", str(rec), "--quiet")
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    clock = Stream(s, keys.clock(), protocol.Clock)
    wait_for(lambda: clock.last and clock.last.stamp > 1.2, what="1.2 s of sim")
    assert procs.stop(world) == 0
    line = summary_line(procs, world)
    assert "ended by stopped" in line and f"to {rec}" in line
    with rec.open("rb") as f:
        reader = make_reader(f)
        topics = {c.topic for c in reader.get_summary().channels.values()}
    want = [
        "clock",
        "world/truth",
        "world/map",
        "robot/a/odom",
        "robot/b/odom",
        "robot/a/scan",
        "robot/b/scan",
    ]
    assert {f"{keys.prefix}/{rel}" for rel in want} <= topics


def test_goal_command_changes_the_goal_the_world_judges(
    procs, port, ns, zsession_factory, tmp_path
):
    scen = write_scenario(tmp_path, disc("a", 0.0, 0.0, goal=(1.0, 0.0)))
    world = start_world(procs, scen, port, ns, "--rtf", "1", "--quiet")
    s = zsession_factory(connect_port=port)
    keys = Keys(ns)
    truth = Stream(s, keys.truth(), protocol.Truth)
    goals = Stream(s, keys.goal("a"), protocol.Goal)
    # This session plays robot a's agent: it acknowledges each goal, and the world follows
    # the acknowledged goal, not the one sent.
    ack_pub = s.declare_publisher(keys.goal_ack("a"))

    def ack(sample):
        g = protocol.decode(protocol.Goal, sample.payload.to_bytes())
        ack_pub.put(
            protocol.encode(
                protocol.GoalAck(
                    stamp=g.stamp, id=g.id, accepted=True, reason="", waypoints=g.waypoints
                )
            )
        )

    s.declare_subscriber(keys.goal("a"), ack)
    wait_for(lambda: truth.last, what="truth")
    assert np.allclose(truth.last.goal[0], [1.0, 0.0])
    g = procs.start(
        "goal",
        "a",
        "1.5",
        "-0.5",
        "--v",
        "0.1",
        "0",
        "--namespace",
        ns,
        "--connect",
        f"tcp/127.0.0.1:{port}",
        name="goal",
    )
    assert g.wait(20) == 0, procs.output(g)
    wait_for(lambda: goals.items, what="the goal message")
    wp = goals.items[0].waypoints
    assert len(wp) == 1 and np.allclose(wp[0].p, [1.5, -0.5]) and np.allclose(wp[0].v, [0.1, 0])
    wait_for(lambda: np.allclose(truth.last.goal[0], [1.5, -0.5]), what="truth with the new goal")
    assert procs.stop(world) == 0


def test_bad_scenario_exits_2_with_one_line(procs, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[[robots]]\nname = "a"\nmodel = "tank"\nstart = [0, 0]\n')
    p = procs.start("run", str(bad), "--listen", "tcp/127.0.0.1:0", name="bad")
    assert p.wait(20) == 2
    out, err = procs.output(p)
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "robots[0].model" in lines[0] and "bad.toml" in lines[0]


def test_scenarios_lists_the_built_ins(procs):
    p = procs.start("scenarios", name="scen")
    assert p.wait(20) == 0
    out, _ = procs.output(p)
    names = [ln.split()[0] for ln in out.splitlines() if ln.strip()]
    assert {"default", "empty-swap-2", "circle-N"} <= set(names)


def test_scenarios_check_names_a_sealed_goal_and_its_blockers_and_exits_1(procs, tmp_path):
    gate = tmp_path / "gate.toml"  # two fireflies parked across a 3 m corridor, a neo beyond
    gate.write_text(gate_toml())
    p = procs.start("scenarios", "--check", str(gate), "circle-8", name="check")
    assert p.wait(60) == 1
    out, err = procs.output(p)
    assert "Traceback" not in err
    lines = out.splitlines()
    assert any(
        ln.startswith(f"{gate}: late's goal is sealed") and "left, right" in ln for ln in lines
    ), out
    assert "circle-8: every goal reachable" in lines
    p = procs.start("scenarios", "--check", "circle-8", name="check-ok")
    assert p.wait(60) == 0


def test_goal_command_without_a_subscriber_exits_1(procs, ns, port):
    g = procs.start(
        "goal",
        "a",
        "1",
        "2",
        "--namespace",
        ns,
        "--wait",
        "0.5",
        "--connect",
        f"tcp/127.0.0.1:{port}",
        name="goal",
    )  # nothing listens there
    assert g.wait(20) == 1
    _, err = procs.output(g)
    assert "no answer from its agent" in err and "Traceback" not in err
