"""A process of the fleet dies mid-run: ``launch`` says so and goes on without it (design.md,
"Failure behaviour"). A SIGKILLed agent leaves its robot braked where it stops while the others
arrive; a SIGKILLed recorder leaves a file that reads to its last chunk. Either way the summary
lists the death and the exit status is 3, even when every surviving robot arrived."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drho_world.recording.mcap_io import RunFile
from drho_world.recording.report import inspect_file, read_metrics
from protocol import Clock, Keys, decode
from tests.helpers import wait_for

pytestmark = pytest.mark.integration

# Wall s a whole launch may take before the test kills it (a 2-robot run takes ~10 s unloaded).
RUN_TIMEOUT_S = 90.0
# Sim s into the run at which a process is killed: the robots are on their way, not yet there.
KILL_AT_SIM_S = 2.0
# Sim s cap of a run: the swap takes ~9 s; a survivor that must go round a braked robot, longer.
DURATION_S = 40.0


def _launch(procs, tmp_path, ns, port):
    return procs.start(
        "launch",
        "empty-swap-2",
        "--lockstep",
        "--rtf",
        "0",
        "--quiet",
        "--namespace",
        ns,
        "--port",
        str(port),
        "--duration",
        str(DURATION_S),
        "--record",
        str(tmp_path / "run.mcap"),
        name="launch",
    )


def _child_pid(parent_pid: int, *argv: str) -> int | None:
    """The pid of a child of ``parent_pid`` whose command line holds ``argv`` in a row."""
    n = len(argv)
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            cmd = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:  # gone meanwhile
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])  # the name in (...) may hold spaces
        if ppid == parent_pid and any(tuple(cmd[i : i + n]) == argv for i in range(len(cmd))):
            return int(d.name)
    return None


def _kill_mid_run(procs, proc, ns, port, zsession_factory, *argv: str, sig=signal.SIGKILL) -> int:
    """Once sim time passes ``KILL_AT_SIM_S``, send ``sig`` to the launcher's child started with
    ``argv``; returns its pid."""
    clock = {"t": 0.0}
    s = zsession_factory(connect_port=port)
    s.declare_subscriber(
        Keys(ns).clock(),
        lambda smp: clock.update(t=decode(Clock, smp.payload.to_bytes()).stamp),
    )

    def running_past_kill_time():
        if proc.poll() is not None:
            out, err = procs.output(proc)
            pytest.fail(f"launch exited {proc.returncode}\n{out[-2000:]}\n{err[-2000:]}")
        return clock["t"] > KILL_AT_SIM_S

    wait_for(running_past_kill_time, 60, what=f"sim time past {KILL_AT_SIM_S} s")
    pid = _child_pid(proc.pid, *argv)
    assert pid is not None, f"no child of the launcher runs {' '.join(argv)}"
    os.kill(pid, sig)
    return pid


def _finish(procs, proc) -> tuple[int, str, str]:
    try:
        rc = proc.wait(RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        procs.stop(proc, signal.SIGKILL)
        out, err = procs.output(proc)
        pytest.fail(f"launch still running after {RUN_TIMEOUT_S} s\n{out[-2000:]}\n{err[-2000:]}")
    out, err = procs.output(proc)
    return rc, out, err


def test_a_killed_agent_leaves_a_braked_robot_and_the_others_arrive(
    procs, tmp_path, ns, port, zsession_factory
):
    proc = _launch(procs, tmp_path, ns, port)
    _kill_mid_run(procs, proc, ns, port, zsession_factory, "run", "--robot", "b")
    rc, out, err = _finish(procs, proc)
    context = f"\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"

    assert "launch: agent b died (killed by SIGKILL)" in err, context
    assert "the run goes on" in err, context
    # The launcher ended the run on the survivor's arrival, not the world at the duration.
    assert "every robot whose agent lives (1 of 2) has held its final goal" in err, context
    assert "processes that died (1; exit status 3)" in out, context
    died = [ln.split() for ln in out.splitlines() if ln.startswith("  agent ")]
    assert died and died[0][:5] == ["agent", "b", "killed", "by", "SIGKILL"], context
    assert "robots whose agents lived: 1 / 1 at their goals" in out, context
    assert rc == 3, context

    path = str(tmp_path / "run.mcap")
    report = inspect_file(path)
    assert report["per_robot"]["a"]["reached"] is True, context
    assert report["per_robot"]["b"]["reached"] is False, context
    assert report["collisions"] == {"robot_robot": 0, "robot_obstacle": 0}, context
    assert report["duration_s"] < DURATION_S - 1.0, context
    # b's body braked and stands where it stopped.
    last = None
    for m in RunFile(path).messages({"world/truth"}):
        last = m.decode()
    b = list(last.names).index("b")
    assert np.linalg.norm(last.v[b]) < 0.02, (last.v[b], context)


def test_a_killed_recorder_leaves_a_readable_file_and_the_run_goes_on(
    procs, tmp_path, ns, port, zsession_factory
):
    proc = _launch(procs, tmp_path, ns, port)
    _kill_mid_run(procs, proc, ns, port, zsession_factory, "drho_world", "record")
    rc, out, err = _finish(procs, proc)
    context = f"\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"

    assert "launch: the recorder died (killed by SIGKILL)" in err, context
    assert "drho-world recover" in err and "the run goes on" in err, context
    # The run went on to the robots' arrival; the summary says what its figures cover.
    assert "the figures above cover the recording only up to sim" in out, context
    assert "the world reported 2 / 2 robots at their goals" in out, context
    died = [ln.split() for ln in out.splitlines() if ln.startswith("  recorder ")]
    assert died and died[0][:5] == ["recorder", "recorder", "killed", "by", "SIGKILL"], context
    assert rc == 3, context

    path = tmp_path / "run.mcap"
    report, truncated = read_metrics(str(path))
    assert truncated, "a killed recorder's file should end early"
    assert report["robots"] == 2 and report["duration_s"] > 0, report
    fixed = tmp_path / "fixed.mcap"
    done = subprocess.run(
        [sys.executable, "-m", "drho_world", "recover", str(path), str(fixed)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    again, still_truncated = read_metrics(str(fixed))
    assert still_truncated is None
    assert again["messages"] == report["messages"]


def test_a_killed_world_still_ends_the_run(procs, tmp_path, ns, port, zsession_factory):
    proc = _launch(procs, tmp_path, ns, port)
    _kill_mid_run(procs, proc, ns, port, zsession_factory, "drho_world", "run")
    rc, out, err = _finish(procs, proc)
    context = f"\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"

    assert "launch: the world died (killed by SIGKILL)" in err, context
    assert "nothing can go on without it" in err, context
    died = [ln.split() for ln in out.splitlines() if ln.startswith("  world ")]
    assert died and died[0][:5] == ["world", "world", "killed", "by", "SIGKILL"], context
    assert rc == 3, context
    # The recorder was stopped in order, so its file is complete.
    assert read_metrics(str(tmp_path / "run.mcap"))[1] is None


def test_a_frozen_agent_rejoins_and_every_robot_arrives(
    procs, tmp_path, ns, port, zsession_factory
):
    # SIGSTOP for 3 s of wall time: its liveliness lasts (the Zenoh lease is longer), lockstep
    # steps on without it after its timeout, and once continued it plans again.
    proc = _launch(procs, tmp_path, ns, port)
    pid = _kill_mid_run(
        procs, proc, ns, port, zsession_factory, "run", "--robot", "b", sig=signal.SIGSTOP
    )
    try:
        time.sleep(3.0)
    finally:
        os.kill(pid, signal.SIGCONT)
    rc, out, err = _finish(procs, proc)
    context = f"\nstdout:\n{out[-3000:]}\nstderr:\n{err[-3000:]}"
    report = inspect_file(str(tmp_path / "run.mcap"))
    assert report["reached"] == 2, context
    assert report["collisions"] == {"robot_robot": 0, "robot_obstacle": 0}, context
    assert "died" not in out, context
    assert rc == 0, context
