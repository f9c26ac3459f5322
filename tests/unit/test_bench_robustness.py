"""The bench's robustness rows: the suite (names, launch options), rows grouped by label, faults
(parsing, validation, injection by the launcher), CPU pinning, and the success rule of a row
whose agent is killed by design."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from drho_world.bench.fleet import (
    BenchError,
    LauncherRunner,
    aggregate,
    exit_status,
    format_table,
    make_row,
    plan_runs,
    run_bench,
)
from drho_world.bench.suites import ROBUSTNESS, SUITES, Variant, expand, impaired
from drho_world.launcher import Child, Fault, Launcher, LaunchOptions
from tests.helpers import wait_for
from tests.unit.test_bench import FakeRunner, canned

LABELS = [v.label for v in ROBUSTNESS]


def test_the_robustness_suite_has_every_row_of_the_issue():
    assert len(LABELS) == len(set(LABELS)) == 4 * 7 + 3 + 4
    for sc in ("circle-16", "default", "random-swap-10", "cross-8"):
        for cond in ("delay=0", "delay=0.1", "delay=0.3", "delay=0.5", "loss=0.2", "loss=0.5"):
            assert f"{sc} fleet/state {cond}" in LABELS
        assert f"{sc} fleet/state delay=0.1,jitter=0.1,reorder=0.2" in LABELS
    assert LABELS[-7:] == [
        "default kill disc1@5s",
        "default freeze disc1@5s+3s",
        "default goals *@2s",
        "default real-time 2 cores",
        "circle-16 real-time 2 cores",
        "default real-time 1 core",
        "circle-16 real-time 1 core",
    ]
    assert "robustness" not in SUITES and "robustness" not in SUITES["all"]


def test_the_rows_launch_options():
    rows = {v.label: v for v in ROBUSTNESS}
    d3 = rows["circle-16 fleet/state delay=0.3"]
    assert (d3.impair, d3.lockstep, d3.rtf, d3.cpus, d3.fault) == (
        ("fleet/state:delay=0.3",),
        True,
        1.0,
        None,
        None,
    )
    kill, freeze = rows["default kill disc1@5s"], rows["default freeze disc1@5s+3s"]
    assert kill.fault == Fault("kill", "disc1", 5.0) and kill.expected_deaths == ("disc1",)
    assert freeze.fault == Fault("freeze", "disc1", 5.0, 3.0) and freeze.expected_deaths == ()
    assert (kill.lockstep, kill.rtf, kill.impair) == (True, 1.0, ())
    one = rows["circle-16 real-time 1 core"]
    two = rows["default real-time 2 cores"]
    assert (one.lockstep, one.rtf, one.cpus) == (False, 1.0, (0,))
    assert (two.lockstep, two.rtf, two.cpus) == (False, 1.0, (0, 1))


def test_plan_runs_of_the_suite_carries_labels_and_options():
    specs = plan_runs(["robustness"])
    assert [s.row_label for s in specs] == LABELS
    swap = [s for s in specs if s.scenario == "random-swap-10"]
    assert {(s.name, s.seed) for s in swap} == {("random-swap-10-s0", 0)}
    kill = next(s for s in specs if s.fault is not None and s.fault.kind == "kill")
    assert kill.expected_deaths == ("disc1",) and kill.robots == 7
    # With more seeds a random row runs once per seed, all under its one label.
    swap2 = [s for s in plan_runs(["robustness"], seeds=2) if s.scenario == "random-swap-10"]
    assert len(swap2) == 14 and len({s.label for s in swap2}) == 7


def test_plain_suites_are_unchanged():
    specs = plan_runs(["smoke"])
    assert [(s.name, s.label, s.row_label) for s in specs] == [
        ("empty-swap-2", None, "empty-swap-2"),
        ("circle-4", None, "circle-4"),
    ]
    for s in specs:
        assert (s.lockstep, s.rtf, s.impair, s.cpus, s.fault) == (True, 0.0, (), None, None)
    assert expand(["smoke", "circle-4"]) == ["empty-swap-2", "circle-4"]


def test_rows_are_grouped_by_label_in_the_table():
    a = impaired("empty-swap-2", "fleet/state:loss=0.5")
    b = impaired("empty-swap-2", "fleet/state:delay=0.3")
    specs = _plan([a, b, "empty-swap-2"])
    runner = FakeRunner({"empty-swap-2": (0, canned(makespan=9.0))})
    rows = run_bench(specs, runner)
    assert [r["label"] for r in rows] == [a.label, b.label, "empty-swap-2"]
    assert rows[0]["variant"]["impair"] == ["fleet/state:loss=0.5"]
    assert rows[0]["variant"]["rtf"] == 1.0 and rows[2]["variant"]["rtf"] == 0.0
    summ = aggregate(rows)
    assert [s["scenario"] for s in summ] == [
        "empty-swap-2 fleet/state loss=0.5",
        "empty-swap-2 fleet/state delay=0.3",
        "empty-swap-2",
        "all",
    ]
    table = format_table(summ)
    assert "empty-swap-2 fleet/state loss=0.5" in table
    assert "Hz min" in table and "lat p95 ms" in table


def _plan(items, seeds=1):
    """plan_runs over rows given directly (a suite of them, as ``robustness`` is)."""
    from drho_world.bench import suites

    saved = dict(suites.VARIANT_SUITES)
    suites.VARIANT_SUITES["_test"] = tuple(i for i in items if isinstance(i, Variant))
    try:
        plain = [i for i in items if isinstance(i, str)]
        return plan_runs(["_test", *plain], seeds)
    finally:
        suites.VARIANT_SUITES.clear()
        suites.VARIANT_SUITES.update(saved)


def test_the_summary_has_plan_rate_and_latency_statistics():
    rep = canned(rate=20.0)
    rep["per_robot"] = {"a": {"rate_hz": 22.0}, "b": {"rate_hz": 11.5}}
    rep["latency_ms"] = {"p50": 3.0, "p95": 7.5}
    spec = plan_runs(["empty-swap-2"])[0]
    (s,) = aggregate([make_row(spec, 0, rep)])
    assert (s["plan_rate_hz"], s["plan_rate_hz_min"], s["latency_ms_p95"]) == (20.0, 11.5, 7.5)


# -- faults ----------------------------------------------------------------------------------


def rows_die(fault) -> bool:
    """Whether a row with ``fault`` expects an agent to die."""
    return bool(Variant("default", "x", fault=fault).expected_deaths)


def test_faults_from_tuples_and_text():
    assert Fault.of(("kill", "disc1", 5)) == Fault("kill", "disc1", 5.0)
    assert Fault.of(("kill", "disc1", 5, None)) == Fault("kill", "disc1", 5.0)
    f = Fault.of(("freeze", "b", 2.5, 3))
    assert (f.kind, f.robot, f.at_sim_s, f.freeze_s) == ("freeze", "b", 2.5, 3.0)
    assert f.describe() == "freeze b@2.5s+3s" and Fault.of(f.describe()) == f
    assert Fault.of("kill disc1@5s") == Fault("kill", "disc1", 5.0)
    assert Fault.of(f) is f
    storm = Fault.of("goals *@2s")
    assert (storm.kind, storm.robot, storm.at_sim_s) == ("goals", "*", 2.0)
    assert storm.describe() == "goals *@2s" and not rows_die(storm)


@pytest.mark.parametrize(
    "bad",
    [
        ("crash", "b", 1.0),
        ("kill", "", 1.0),
        ("kill", "b", -1.0),
        ("kill", "b", float("nan")),
        ("kill", "b", True),
        ("kill", "b", 1.0, 2.0),  # a kill has no duration
        ("goals", "b", 1.0, 2.0),  # nor a goal storm
        ("kill", "*", 1.0),  # every robot: only for goals
        ("freeze", "b", 1.0),  # a freeze needs one
        ("freeze", "b", 1.0, 0.0),
        ("kill", "b"),
        "kill b",
        "kill b@5",
        "freeze b@5s+3",
        42,
    ],
)
def test_bad_faults_are_refused(bad):
    with pytest.raises(ValueError, match="fault"):
        Fault.of(bad)


def test_plan_runs_refuses_rows_their_launch_would_refuse():
    with pytest.raises(BenchError, match="no robot 'zz'"):
        _plan([Variant("empty-swap-2", "x", fault=("kill", "zz", 1.0))])
    with pytest.raises(BenchError, match="loss"):
        _plan([Variant("empty-swap-2", "x", impair=("fleet/state:loss=2",))])
    with pytest.raises(BenchError, match="each key once"):
        _plan([Variant("empty-swap-2", "x", impair=("fleet/state", "fleet/state:loss=0.1"))])
    with pytest.raises(BenchError, match="cpus"):
        _plan([Variant("empty-swap-2", "x", cpus=())])


# -- kill rows: ran as intended, success of the survivors -------------------------------------


def _kill_report(died=(("agent", "b"),), rr=0, a_reached=True):
    rep = canned(success=False, rr=rr)
    rep["per_robot"] = {
        "a": {"reached": a_reached, "time_to_goal_s": 9.5 if a_reached else None},
        "b": {"reached": False, "time_to_goal_s": None},
    }
    rep["died"] = [{"role": role, "name": name} for role, name in died]
    return rep


def _kill_spec():
    (spec,) = _plan([Variant("empty-swap-2", "empty-swap-2 kill b@2s", fault=("kill", "b", 2))])
    return spec


def test_a_kill_row_with_only_the_killed_agent_dead_ran_as_intended():
    spec = _kill_spec()
    row = make_row(spec, 3, _kill_report())
    assert row["expected_deaths"] == ["b"] and row["variant"]["fault"] == "kill b@2s"
    assert row["ran_as_intended"] is True and row["success"] is True
    assert row["inspect_success"] is False  # inspect counts the killed robot too
    assert row["makespan_s"] == 9.5  # the survivor's
    assert row["makespan_ratio"] == pytest.approx(9.5 / spec.lower_bound_s, abs=1e-4)
    assert exit_status([row]) == 0
    (s,) = aggregate([row])
    assert (s["success"], s["crashed"]) == (1, 0)


def test_a_kill_row_fails_on_a_contact_or_a_survivor_short_of_its_goal():
    spec = _kill_spec()
    for rep in (_kill_report(rr=1), _kill_report(a_reached=False)):
        row = make_row(spec, 3, rep)
        assert row["ran_as_intended"] is True and row["success"] is False
        assert exit_status([row]) == 0


def test_a_kill_row_crashed_when_another_process_died_or_none_did():
    spec = _kill_spec()
    for status, rep in (
        (3, _kill_report(died=(("agent", "b"), ("agent", "a")))),
        (3, _kill_report(died=(("agent", "b"), ("world", "world")))),
        (3, None),
        (0, canned()),  # the fault never happened
    ):
        row = make_row(spec, status, rep)
        assert row["ran_as_intended"] is False and row["success"] is False
        assert exit_status([row]) == 3


def test_a_death_in_a_plain_row_is_still_a_crash():
    spec = plan_runs(["empty-swap-2"])[0]
    row = make_row(spec, 3, _kill_report())
    assert row["ran_as_intended"] is False and row["expected_deaths"] == []
    assert exit_status([row]) == 3


def test_the_runner_hands_the_row_to_the_launcher(tmp_path, monkeypatch):
    seen = []

    class FakeLauncher:
        def __init__(self, opts, out=None):
            seen.append(opts)

        def run(self):
            return 0

    monkeypatch.setattr("drho_world.launcher.Launcher", FakeLauncher)
    v = Variant(
        "empty-swap-2",
        "x",
        impair=("fleet/state:delay=0.1", "robot/*/odom:loss=0.1"),
        lockstep=False,
        rtf=1.0,
        cpus=(0,),
        fault=("freeze", "a", 1, 2),
    )
    (spec,) = _plan([v])
    LauncherRunner(tmp_path)(spec)
    (o,) = seen
    assert o.extra_agent_args == [
        "--impair",
        "fleet/state:delay=0.1",
        "--impair",
        "robot/*/odom:loss=0.1",
    ]
    assert (o.lockstep, o.rtf, o.cpus, o.faults) == (False, 1.0, (0,), [Fault("freeze", "a", 1, 2)])
    (plain,) = plan_runs(["empty-swap-2"])
    LauncherRunner(tmp_path)(plain)
    assert (seen[1].lockstep, seen[1].rtf, seen[1].extra_agent_args) == (True, 0.0, [])
    assert (seen[1].cpus, seen[1].faults) == (None, [])


# -- the launcher: faults injected, children pinned -----------------------------------------


def _state(pid: int) -> str:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def _sleeper(launcher: Launcher, name: str, tmp_path: Path) -> Child:
    proc = subprocess.Popen(["sleep", "30"])
    c = Child("agent", name, proc, tmp_path / f"{name}.err")
    launcher.children.append(c)
    return c


def test_the_launcher_kills_and_freezes_agents_on_schedule(tmp_path):
    opts = LaunchOptions(
        record=str(tmp_path / "r.mcap"),
        faults=[("kill", "a", 2.0), Fault("freeze", "b", 1.0, 0.3)],
    )
    out = tmp_path / "out.txt"
    with out.open("w") as f:
        launcher = Launcher(opts, out=f)
        a, b = _sleeper(launcher, "a", tmp_path), _sleeper(launcher, "b", tmp_path)
        try:
            mon = SimpleNamespace(sim_t=0.5)
            launcher._inject_faults(mon)
            assert a.proc.poll() is None and _state(b.proc.pid) != "T"
            mon.sim_t = 1.2
            launcher._inject_faults(mon)
            # SIGSTOP takes effect asynchronously: on a loaded machine /proc may lag a moment.
            wait_for(lambda: _state(b.proc.pid) == "T", 5.0, what="the frozen agent stopped")
            assert a.proc.poll() is None
            mon.sim_t = 2.1
            launcher._inject_faults(mon)
            assert a.proc.wait(5) == -signal.SIGKILL
            time.sleep(0.35)
            launcher._inject_faults(mon)
            wait_for(lambda: _state(b.proc.pid) in ("S", "R"), 5.0, what="the agent continued")
            assert launcher._faults == [] and launcher._frozen == []
        finally:
            for c in (a, b):
                c.proc.kill()
                c.proc.wait()
    lines = out.read_text().splitlines()
    assert lines == [
        "launch: fault: SIGSTOP to agent b at sim 1.2 s for 0.3 s of wall time",
        "launch: fault: SIGKILL to agent a at sim 2.1 s",
        "launch: fault: SIGCONT to agent b at sim 2.1 s",
    ]


def test_the_launcher_pins_its_children_to_the_cpus(tmp_path):
    launcher = Launcher(LaunchOptions(record=str(tmp_path / "r.mcap"), cpus=(0,)), out=sys.stderr)
    c = launcher._spawn("agent", "p", ["-c", "import os; print(sorted(os.sched_getaffinity(0)))"])
    assert c.proc.wait(10) == 0
    assert (launcher.log_dir / "p.out").read_text().strip() == "[0]"
