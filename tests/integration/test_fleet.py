"""The fleet end to end (issue 5 §3): real world, recorder and agent processes in lockstep,
each run judged from its recorded MCAP through inspect."""

from __future__ import annotations

import json
import time

import msgpack
import numpy as np
import pytest

from drho_world.recording.mcap_io import RunFile
from drho_world.recording.report import inspect_file
from protocol import Clock, Goal, Keys, Waypoint, decode, encode
from tests.helpers import assert_png_drawn, gate_toml, wait_for

pytestmark = pytest.mark.integration


def launch(procs, tmp_path, ns, scenario, *extra, port=None, name="launch"):
    args = [
        "launch",
        scenario,
        "--lockstep",
        "--rtf",
        "0",
        "--quiet",
        "--namespace",
        ns,
        "--record",
        str(tmp_path / "run.mcap"),
        *extra,
    ]
    if port is not None:
        args += ["--port", str(port)]
    return procs.start(*args, name=name)


def finish(procs, proc, timeout_s=240.0):
    try:
        rc = proc.wait(timeout_s)
    except Exception:
        procs.stop(proc)
        raise
    out, err = procs.output(proc)
    return rc, out, err


def assert_clean_success(report, out, err):
    context = f"\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"
    assert report["robots"] > 0, context
    assert report["reached"] == report["robots"], context
    assert report["collisions"]["robot_robot"] == 0, context
    assert report["collisions"]["robot_obstacle"] == 0, context
    assert report["min_clearance_m"] is not None and report["min_clearance_m"] > 0, context
    assert report["plan"]["cycles"] > 0, context


@pytest.mark.parametrize(
    "scenario",
    [
        "empty-swap-2",  # two robots swapping head-on in the open
        "circle-4",  # four discs in a circle swap
        "intersection-4",  # four turtlebots through the paper's intersection
    ],
)
def test_scenario_reaches_without_collision(procs, tmp_path, ns, scenario):
    proc = launch(procs, tmp_path, ns, scenario)
    rc, out, err = finish(procs, proc)
    report = inspect_file(str(tmp_path / "run.mcap"))
    assert_clean_success(report, out, err)
    assert rc == 0, f"launch exit {rc}\n{out[-2000:]}\n{err[-2000:]}"
    assert "success" in out  # the summary was printed
    assert_figures_drawn(procs, tmp_path / "run.mcap", report)
    assert_replay_reproduces(procs, tmp_path / "run.mcap", sorted(report["per_robot"])[0])


def assert_replay_reproduces(procs, mcap, robot):
    """``drho-agent replay`` of one robot of a lockstep run plans what it published."""
    proc = procs.start("replay", str(mcap), "--robot", robot, "--json", module="drho_agent")
    rc, out, err = finish(procs, proc, timeout_s=180.0)
    assert rc == 0, f"replay exit {rc}\n{out[-2000:]}\n{err[-2000:]}"
    got = json.loads(out)
    assert got["compared"] == got["cycles"] > 0 and got["max_position_diff_m"] <= 1e-6


def assert_figures_drawn(procs, mcap, report):
    """Issue 6 §4 on a real run: ``drho-world plot --kind all`` writes every figure kind from the
    fleet's recording, and what it drew from is that run (its robots, its whole time span, one
    plan cycle's regions with neighbour rows)."""
    pytest.importorskip("matplotlib")
    from drho_world.recording import plot

    out = mcap.parent / "fig.png"
    proc = procs.start("plot", str(mcap), "-o", str(out), "--kind", "all", name="plot")
    rc, pout, perr = finish(procs, proc, timeout_s=120.0)
    assert rc == 0, f"plot exit {rc}\n{pout[-2000:]}\n{perr[-2000:]}"
    for kind in plot.KINDS:
        assert_png_drawn(mcap.parent / f"fig-{kind}.png")
    data = plot.load_run(mcap, regions=True)
    assert sorted(data.names) == sorted(report["per_robot"])
    assert data.t[-1] - data.t[0] > 0.9 * report["makespan_s"]
    assert np.any(np.asarray(data.regions.region_src) == 1)  # neighbour rows: the fleet's own


def test_firefly_through_the_field_along_three_waypoints(procs, tmp_path, ns):
    """One firefly (hull mode), unstructured field, three waypoints: it used to hover before the
    gap between two obstacles (point regions; now one corridor per segment) and to circle its
    second waypoint (now passed when gone by within three tolerances)."""
    proc = launch(procs, tmp_path, ns, "unstructured-firefly")
    rc, out, err = finish(procs, proc)
    report = inspect_file(str(tmp_path / "run.mcap"))
    assert_clean_success(report, out, err)
    assert rc == 0, f"launch exit {rc}\n{out[-2000:]}\n{err[-2000:]}"


def test_launch_warns_of_a_goal_that_parked_robots_seal_off_and_still_runs(procs, tmp_path, ns):
    # Two discs parked across a 1.6 m corridor leave no way through for the third.
    scenario = tmp_path / "gate.toml"
    scenario.write_text(
        gate_toml(
            wall_y_m=0.85,
            length_m=6.0,
            parked="disc",
            late="disc",
            start_y_m=0.4,
            gate_x_m=3.0,
            left_y_m=0.35,
            right_goal=(3.0, -0.35),
            late_goal=(5.0, 0.0),
            duration_s=1.0,
        )
    )
    rc, out, err = finish(procs, launch(procs, tmp_path, ns, str(scenario)))
    assert rc in (0, 1), f"launch exit {rc}\n{out[-2000:]}\n{err[-2000:]}"  # 1: not reached
    warnings = [ln for ln in err.splitlines() if ln.startswith("launch: warning:")]
    assert len(warnings) == 1 and "late's goal is sealed off" in warnings[0], err[-2000:]
    assert "left, right" in warnings[0]
    assert (tmp_path / "run.mcap").exists()


def _connect(zsession_factory, port):
    return zsession_factory(connect_port=port)


def start_swap_with_session(procs, tmp_path, ns, port, zsession_factory, after_s):
    """empty-swap-2 at real time (lockstep capped at rtf 1), so a test session connected to the
    world can act while the robots are on their way; returns (launch process, session, clock)."""
    keys = Keys(ns)
    proc = launch(procs, tmp_path, ns, "empty-swap-2", "--rtf", "1", port=port)

    def launch_running():
        if proc.poll() is not None:
            out, err = procs.output(proc)
            pytest.fail(f"launch exited {proc.returncode}\n{out[-2000:]}\n{err[-2000:]}")
        return True

    s = _connect(zsession_factory, port)
    clock = {"t": 0.0}
    s.declare_subscriber(
        keys.clock(), lambda smp: clock.update(t=decode(Clock, smp.payload.to_bytes()).stamp)
    )
    wait_for(lambda: launch_running() and clock["t"] > after_s, 90, what="the run to start")
    return proc, s, clock


def test_goal_changed_mid_run(procs, tmp_path, ns, port, zsession_factory):
    keys = Keys(ns)
    proc, s, clock = start_swap_with_session(procs, tmp_path, ns, port, zsession_factory, 1.5)
    new_goal = np.array([0.0, 2.5])
    pub = s.declare_publisher(keys.goal("a"))
    for _ in range(3):  # a put is best effort: repeat it (the agent just replaces the goal)
        pub.put(encode(Goal(stamp=clock["t"], waypoints=(Waypoint(p=new_goal),))))
        time.sleep(0.1)
    rc, out, err = finish(procs, proc)
    report = inspect_file(str(tmp_path / "run.mcap"))
    assert_clean_success(report, out, err)
    last = None
    for m in RunFile(str(tmp_path / "run.mcap")).messages({"world/truth"}):
        last = m.decode()
    i = list(last.names).index("a")
    np.testing.assert_allclose(last.goal[i], new_goal)
    assert np.linalg.norm(last.p[i] - new_goal) < 0.25
    assert rc == 0


def test_agent_survives_garbage_and_counts_it(procs, tmp_path, ns, port, zsession_factory):
    keys = Keys(ns)
    proc, s, _ = start_swap_with_session(procs, tmp_path, ns, port, zsession_factory, 0.5)
    state_pub = s.declare_publisher(keys.fleet_state())
    odom_pub = s.declare_publisher(keys.odom("a"))
    bad_state = msgpack.packb({"ver": 1, "stamp": 1.0, "p": b"\x00" * 3}, use_bin_type=True)
    for i in range(40):
        state_pub.put(b"\xc1garbage" if i % 2 else bad_state)
        odom_pub.put(b"\xff\x00not odom")
        time.sleep(0.02)
    rc, out, err = finish(procs, proc)
    report = inspect_file(str(tmp_path / "run.mcap"))
    assert_clean_success(report, out, err)
    dropped = {}
    for m in RunFile(str(tmp_path / "run.mcap")).messages({"robot/a/diag", "robot/b/diag"}):
        d = m.decode()
        dropped[m.key] = d.dropped
    # a heard garbage on fleet/state and on its own odometry; b only on fleet/state
    assert dropped["robot/a/diag"] >= 80
    assert dropped["robot/b/diag"] >= 40
    assert rc == 0


def _goal(procs, ns, port, name, x, y, tag):
    return procs.start(
        "goal",
        name,
        str(x),
        str(y),
        "--namespace",
        ns,
        "--connect",
        f"tcp/127.0.0.1:{port}",
        "--wait",
        "20",
        name=f"goal-{name}-{tag}",
    )


def test_goal_storm_every_robot_reaches_its_last_goal(procs, tmp_path, ns, port, zsession_factory):
    # Every robot's goal replaced twice mid-run by separate goal processes, each waiting for
    # its agent's acknowledgement; the world judges arrival against what the agents plan to.
    proc, s, clock = start_swap_with_session(procs, tmp_path, ns, port, zsession_factory, 1.0)
    first = {"a": (0.0, 2.0), "b": (0.0, -2.0)}
    last = {"a": (-1.5, 1.5), "b": (1.5, -1.5)}
    for tag, goals in (("first", first), ("last", last)):
        tools = [_goal(procs, ns, port, n, x, y, tag) for n, (x, y) in goals.items()]
        for t in tools:
            assert t.wait(60) == 0, procs.output(t)
            out, _ = procs.output(t)
            assert "accepted by" in out
    rc, out, err = finish(procs, proc)
    report = inspect_file(str(tmp_path / "run.mcap"))
    assert_clean_success(report, out, err)
    final = None
    for m in RunFile(str(tmp_path / "run.mcap")).messages({"world/truth"}):
        final = m.decode()
    for name, goal in last.items():
        i = list(final.names).index(name)
        np.testing.assert_allclose(final.goal[i], goal)
        assert np.linalg.norm(final.p[i] - np.array(goal)) < 0.25
    acks = {}
    for m in RunFile(str(tmp_path / "run.mcap")).messages({"robot/a/goal_ack", "robot/b/goal_ack"}):
        ack = m.decode()
        acks.setdefault(m.key.split("/")[1], set()).add(ack.id)
    assert all(len(ids - {0}) == 2 for ids in acks.values()), acks  # both goals acknowledged
    assert rc == 0


def test_a_goal_out_of_range_is_refused_and_the_robot_keeps_its_own(
    procs, tmp_path, ns, port, zsession_factory
):
    proc, s, clock = start_swap_with_session(procs, tmp_path, ns, port, zsession_factory, 1.0)
    t = _goal(procs, ns, port, "a", 5000, 0, "far")
    assert t.wait(60) == 1
    _, err = procs.output(t)
    assert "refused by a: waypoint 0 is" in err and "m away" in err, err
    usage = _goal(procs, ns, port, "a", 1e6, 0, "absurd")
    assert usage.wait(30) == 2  # outside what the protocol carries: refused before sending
    rc, out, err = finish(procs, proc)
    assert_clean_success(inspect_file(str(tmp_path / "run.mcap")), out, err)
    assert rc == 0


def test_a_fleet_under_300ms_delay_and_20pct_loss_of_fleet_state_arrives_without_contact(
    procs, tmp_path, ns
):
    spec = "fleet/state:delay=0.3,loss=0.2"
    # Capped at real time, so the wall-clock delay is about as long in sim time.
    proc = launch(procs, tmp_path, ns, "circle-4", "--rtf", "1", "--impair", spec)
    rc, out, err = finish(procs, proc)
    mcap = str(tmp_path / "run.mcap")
    assert_clean_success(inspect_file(mcap), out, err)
    assert rc == 0
    last = {}
    for m in RunFile(mcap).messages():
        if m.key.endswith("/impair"):
            last[m.key] = m.decode()
    assert len(last) == 4  # one report stream per agent
    for rep in last.values():
        assert rep.specs == (spec,)
        counts = json.loads(rep.stats)["specs"][spec]
        assert counts["received"] > 100
        assert 0.1 < counts["dropped"] / counts["received"] < 0.3
