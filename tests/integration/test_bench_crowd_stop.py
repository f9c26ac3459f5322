"""bench-crowd's worker processes stop with it: SIGINT or SIGTERM, exit 130, the runs done so far
printed, no worker left behind."""

from __future__ import annotations

import json
import os
import signal
import time

import pytest

from tests.helpers import Procs, wait_for


def _group(pgid: int) -> list[int]:
    """The live processes of process group ``pgid`` (zombies excluded)."""
    out = []
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z" and int(fields[2]) == pgid:
            out.append(int(name))
    return out


def _workers(pgid: int) -> list[int]:
    """The run workers among them (not the parent, not multiprocessing's resource tracker)."""
    out = []
    for pid in _group(pgid):
        try:
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read()
        except OSError:
            continue
        if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
            out.append(pid)
    return out


@pytest.fixture
def procs(tmp_path):
    p = Procs(tmp_path)
    yield p
    p.kill_all()


def _mid_run(procs: Procs):
    """bench-crowd with two workers, both mid-run (circle-16 runs take ~30 CPU s each): the
    process and the workers' pids."""
    p = procs.start(
        "bench-crowd",
        "circle-16",
        "--jitter",
        "0.03",
        "--repeats",
        "4",
        "--jobs",
        "2",
        "--json",
        module="drho_agent",
    )
    workers = wait_for(
        lambda: len(_workers(p.pid)) == 2 and _workers(p.pid),
        timeout=30,
        what="two worker processes",
    )
    time.sleep(3.0)  # past the workers' imports and initialiser
    return p, workers


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_stopped_bench_crowd_takes_its_workers_with_it(procs, sig):
    p, _ = _mid_run(procs)
    os.kill(p.pid, sig)  # the parent alone: it must stop its workers itself
    assert p.wait(60) == 130  # bounded, generous: workers stop slowly on a loaded machine
    out, err = procs.output(p)
    doc = json.loads(out)
    assert doc["stopped"] and doc["runs"] == [] and doc["summary"]["runs"] == 0
    assert "stopped; 0 of 4 runs done" in err and "Traceback" not in err
    wait_for(lambda: not _group(p.pid), timeout=10, what="the workers to exit")


def test_workers_of_a_killed_bench_crowd_do_not_outlive_it(procs):
    p, _ = _mid_run(procs)
    os.kill(p.pid, signal.SIGKILL)  # no handler runs: the kernel's parent-death signal must
    p.wait(10)
    wait_for(lambda: not _group(p.pid), timeout=10, what="the orphaned workers to exit")


def test_a_worker_that_dies_is_reported_and_the_others_are_stopped(procs):
    p, workers = _mid_run(procs)
    os.kill(workers[0], signal.SIGKILL)  # as the out-of-memory killer would
    assert p.wait(20) == 1
    out, err = procs.output(p)
    doc = json.loads(out)
    assert "exit code -9" in doc["failure"] and not doc["stopped"] and doc["runs"] == []
    assert "a worker process died" in err
    wait_for(lambda: not _group(p.pid), timeout=10, what="the other worker to exit")
