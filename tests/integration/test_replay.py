"""``drho-agent replay`` on real recordings: a replay of the same code reproduces every plan a
robot published, in lockstep and free-running under impairment alike (the diag and prep traces
say how the agent's threads interleaved); another config differs; bad files are clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests.integration.test_fleet import finish

pytestmark = pytest.mark.integration


def record(procs, tmp_path, ns, scenario, *extra) -> str:
    out = str(tmp_path / "run.mcap")
    args = ["launch", scenario, "--quiet", "--namespace", ns, "--record", out, *extra]
    rc, sout, serr = finish(procs, procs.start(*args, name="launch"))
    assert rc in (0, 1), f"launch exit {rc}\n{sout[-2000:]}\n{serr[-2000:]}"
    return out


def replay(procs, mcap: str, robot: str, *extra) -> tuple[int, dict | None, str]:
    proc = procs.start("replay", mcap, "--robot", robot, "--json", *extra, module="drho_agent")
    rc, out, err = finish(procs, proc, timeout_s=180.0)
    return rc, (json.loads(out) if out.strip() else None), err


@pytest.fixture(scope="module")
def free_run(tmp_path_factory):
    """A free-running fleet with walls (scans mapped) and late, lost, duplicated and reordered
    neighbour states: the threads interleave as they please."""
    from tests.helpers import Procs

    tmp = tmp_path_factory.mktemp("replay")
    procs = Procs(tmp)
    try:
        yield (
            procs,
            record(
                procs,
                tmp,
                "replay-free",
                "intersection-4",
                "--no-lockstep",
                "--duration",
                "6",
                "--impair",
                "fleet/state:delay=0.1,jitter=0.05,loss=0.2,dup=0.1,reorder=0.2",
            ),
        )
    finally:
        procs.kill_all()


@pytest.mark.parametrize("robot", ["burger_e", "waffle_n"])
def test_replay_of_a_free_running_impaired_fleet_reproduces_every_plan(free_run, robot):
    procs, mcap = free_run
    rc, out, err = replay(procs, mcap, robot)
    assert rc == 0, err
    assert out["robot"] == robot and out["config_matches_recording"]
    assert out["cycles"] > 40 and out["compared"] == out["cycles"], out["cycles"]  # load-bound
    assert out["missing_states"] == 0 and out["missing_scans"] == 0
    assert out["scans_mapped"] > 10  # the walls are in the map
    assert out["max_position_diff_m"] <= 1e-6, [c for c in out["per_cycle"] if c["diff_m"] > 1e-6]


def test_another_planner_config_plans_otherwise_and_is_said_so(free_run, tmp_path):
    procs, mcap = free_run
    cfg = tmp_path / "slow.toml"
    cfg.write_text("v_max_mps = 0.1\n\n[neighbours]\nmargin_m = 0.3\n")
    rc, out, err = replay(procs, mcap, "burger_e", "--planner-config", str(cfg), "--to", "4")
    assert rc == 0, err  # a what-if is not a failure
    assert not out["config_matches_recording"]
    assert max(c["stamp"] for c in out["per_cycle"]) <= 4.0 + 1e-9
    assert out["max_position_diff_m"] > 1e-3


def test_replay_writes_its_plans_to_a_recording(free_run, tmp_path):
    from protocol.runfile import RunFile

    procs, mcap = free_run
    out_mcap = tmp_path / "replayed.mcap"
    rc, out, err = replay(
        procs, mcap, "burger_w", "--from", "2", "--to", "3", "--record", str(out_mcap)
    )
    assert rc == 0, err
    msgs = list(RunFile(out_mcap).messages())
    trajs = [m for m in msgs if m.key == "robot/burger_w/traj"]
    diags = [m.decode() for m in msgs if m.key == "robot/burger_w/diag"]
    assert len(trajs) == len(diags) == out["compared"] > 0
    assert {m.topic.split("/")[1] for m in msgs} == {"replay-free-replay"}
    assert all(2.0 - 1e-9 <= d.stamp <= 3.0 + 1e-9 for d in diags)


def test_bad_recordings_and_robots_are_clear_errors(free_run, tmp_path):
    procs, mcap = free_run
    rc, out, err = replay(procs, mcap, "nobody")
    assert rc == 2 and out is None and "no robot named 'nobody'" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    rc, out, err = replay(procs, str(junk), "burger_e")
    assert rc == 2 and "Traceback" not in err and str(junk) in err
    data = open(mcap, "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    rc, out, err = replay(procs, str(cut), "burger_e")
    assert "Traceback" not in err
    assert "replaying what is there" in err
    assert rc == 0 and out["cycles"] > 0
    # The cut may fall between a cycle's diag and a neighbour state it took: only the last few
    # cycles may lack an input.
    assert all(c["diff_m"] <= 1e-6 for c in out["per_cycle"][:-5])


def test_with_a_plan_period_of_latency_agents_measure_it_and_plan_that_far_ahead(
    procs, tmp_path, ns
):
    """``--lockstep-lag 1``: the world simulates the next period while the agents plan, so
    each plan takes effect one period (0.04 s) after its odometry. The agents read that off
    their odometry (when the world got each plan) and start their plans that much later."""
    from drho_world.recording.report import inspect_file
    from protocol.runfile import RunFile

    mcap = record(procs, tmp_path, ns, "circle-4", "--lockstep-lag", "1", "--rtf", "0")
    report = inspect_file(mcap)
    assert report["reached"] == report["robots"] == 4
    assert report["collisions"]["robot_robot"] == 0
    run = RunFile(mcap)
    diags = [m.decode() for m in run.messages(lambda k: k.endswith("/diag"))]
    trajs = {
        (m.key.split("/")[1], m.decode().stamp): m.decode()
        for m in run.messages(lambda k: k.endswith("/traj"))
    }
    late = np.array([d.lead_s for d in diags[len(diags) // 2 :]])  # the average has settled
    # One period, measured from the odometry: never more, and most of it (at --rtf 0 some plans
    # reach the world before the period ends).
    assert late.max() <= 0.04 + 1e-9 and np.median(late) > 0.02, np.percentile(late, [5, 50])
    assert np.mean(late > 0.015) > 0.9
    # Each plan starts its cycle's lead after its odometry.
    names = {m.key.split("/")[1] for m in run.messages(lambda k: k.endswith("/diag"))}
    checked = 0
    for name in names:
        for d in (m.decode() for m in run.messages({f"robot/{name}/diag"})):
            tr = trajs.get((name, d.stamp))
            if tr is not None and d.fallback in ("none", "yield"):
                assert tr.t0 - tr.stamp == pytest.approx(d.lead_s, abs=1e-9)
                checked += 1
    assert checked > 100
