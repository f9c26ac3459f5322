"""The cost bench's pure parts: runs, rows from launcher reports, message keys, scaling, targets,
the table, the JSON and its report; the command with a fake runner."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import pytest

from drho_world.bench.cost import (
    FAMILY,
    CostProgress,
    StartTrack,
    bench_json,
    collapse_messages,
    cost_row,
    cost_rows,
    count_from_start,
    crashed,
    exit_status,
    format_table,
    plan_cost_runs,
    role_figures,
    scaling,
    targets_met,
)
from drho_world.bench.fleet import BenchError, make_row
from drho_world.bench.report import ReportError, kind_of, markdown, markers, replace_table
from tests.unit.test_bench import canned

ROOT = Path(__file__).resolve().parents[2]


def launcher_report(robots=4, sim_s=20.0, agent=0.3, world=0.2, recorder=0.1, rtf=0.5):
    """A report as the cost runner returns it: inspect's keys, the launcher's ``processes``
    (with the runner's ``startup_cpu_s``), ``rtf``, ``wall_s``; agents cost ``agent`` (a number
    or one per robot) CPU s per sim s."""
    rep = canned(success=False, robots=robots)
    agents = agent if isinstance(agent, (list, tuple)) else [agent] * robots

    def proc(role, cpu, rss, startup):
        return {
            "role": role,
            "cpu_s": round(cpu * sim_s, 2),
            "cpu_s_per_sim_s": cpu,
            "peak_rss_mb": rss,
            "first_rss_mb": rss / 2,
            "startup_cpu_s": startup,
        }

    rep["processes"] = {
        "world": proc("world", world, 60.0, 0.5),
        "recorder": proc("recorder", recorder, 200.0, 0.4),
        **{f"r{i}": proc("agent", a, 130.0 + i, 0.9 + 0.1 * i) for i, a in enumerate(agents)},
    }
    rep.update(duration_s=sim_s, rtf=rtf, wall_s=60.0, running_wall_s=sim_s / rtf)
    rep["messages"] = {
        "clock": int(100 * sim_s),
        "fleet/state": int(25 * robots * sim_s),
        "world/truth": int(50 * sim_s),
        **{f"robot/r{i}/odom": int(50 * sim_s) for i in range(robots)},
        **{f"robot/r{i}/traj": int(25 * sim_s) for i in range(robots)},
        "robot/r0/goal_ack": 20,
    }
    return rep


def rows_for(agents_by_n: dict, scenarios=("default",), extra=0.25, **kw) -> tuple[list, list]:
    """Cost rows for family sizes ``agents_by_n`` (N -> agent cost) and ``scenarios`` (agents
    costing ``extra``)."""
    specs = plan_cost_runs(sorted(agents_by_n), scenarios, 20.0)
    runs = []
    for spec in specs:
        agent = agents_by_n[spec.robots] if spec.index < len(agents_by_n) else extra
        runs.append(make_row(spec, 1, launcher_report(spec.robots, agent=agent, **kw), "x.mcap"))
    return cost_rows(runs, specs, len(agents_by_n)), specs


def test_runs_are_the_family_ascending_then_the_scenarios_capped():
    specs = plan_cost_runs([16, 4, 8, 4], ["default", "empty-swap-2"], 20.0)
    assert [s.name for s in specs] == [
        f"{FAMILY}-4-s0",
        f"{FAMILY}-8-s0",
        f"{FAMILY}-16-s0",
        "default",
        "empty-swap-2",
    ]
    assert [s.robots for s in specs[:3]] == [4, 8, 16] and [s.index for s in specs] == [
        0,
        1,
        2,
        3,
        4,
    ]
    assert all(s.duration_s == 20.0 for s in specs)
    assert plan_cost_runs([4], [], 1e6)[0].duration_s < 1e6  # the scenario's own, if shorter
    for robots, scenarios, dur, said in [
        ([1], [], 20.0, "--robots"),
        ([], [], 20.0, "--robots"),
        ([4], [], 0.0, "--duration"),
        ([4], [], float("nan"), "--duration"),
        ([4], ["no-such-scenario"], 20.0, "no-such-scenario"),
    ]:
        with pytest.raises(BenchError, match=said):
            plan_cost_runs(robots, scenarios, dur)


def test_robot_keys_collapse_per_kind_into_a_per_robot_mean_and_a_total():
    counts = {
        "clock": 2000,
        "fleet/state": 2000,
        "robot/a/odom": 1000,
        "robot/b/odom": 1100,
        "robot/a/goal_ack": 20,
        "world/map": 30,
    }
    per, total = collapse_messages(counts, 20.0, robots=2)
    assert list(per) == sorted(per) == list(total)
    assert per["robot/*/odom"] == 52.5 and total["robot/*/odom"] == 105.0
    assert per["robot/*/goal_ack"] == 0.5 and total["robot/*/goal_ack"] == 1.0  # over the fleet
    assert per["clock"] == total["clock"] == 100.0 and per["world/map"] == 1.5
    assert not any("/a/" in k or "/b/" in k for k in per)
    # Without the fleet's size, the names seen.
    per, _ = collapse_messages({"robot/a/odom": 10, "robot/b/traj": 30}, 10.0)
    assert per == {"robot/*/odom": 0.5, "robot/*/traj": 1.5}
    assert collapse_messages(counts, None) == ({}, {})
    assert collapse_messages(counts, 0.0) == ({}, {})


def test_messages_count_from_the_first_tick_of_sim_time(tmp_path):
    import numpy as np

    from drho_world.recording.recorder import RunWriter
    from protocol import Clock, Keys, Odom, encode

    keys = Keys("unit")
    w = RunWriter(tmp_path / "r.mcap", keys)
    wall = 1_700_000_000_000_000_000

    def put(key, msg) -> None:
        nonlocal wall
        wall += 1_000_000
        w.write(key, encode(msg), wall)

    z = np.zeros(2)
    for t in (0.0, 0.0, 0.0, 0.01, 0.02):  # the world waits at 0, then runs
        put(keys.clock(), Clock(stamp=t))
        put(keys.odom("a"), Odom(stamp=t, p=z, v=z, a=z, yaw=0.0, yaw_rate=0.0))
    w.write(keys.odom("a"), b"garbage", wall + 1)
    w.close()
    counts, before = count_from_start(tmp_path / "r.mcap")
    assert before == 6 and counts == {"clock": 2, "robot/a/odom": 3}
    # The runner's counts replace inspect's whole-recording ones in the row.
    spec = plan_cost_runs([2], [], 20.0)[0]
    rep = launcher_report(2)
    rep.update(messages_from_start={"clock": 2000, "robot/r0/odom": 800}, messages_before_start=9)
    row = cost_row(make_row(spec, 1, rep), True, 2)
    assert row["messages_per_s"] == {"clock": 100.0, "robot/*/odom": 20.0}
    assert row["messages_before_start"] == 9


def test_role_figures_mean_max_and_rss():
    procs = [
        {"role": "agent", "cpu_s_per_sim_s": 0.2, "peak_rss_mb": 120.0, "startup_cpu_s": 1.0},
        {"role": "agent", "cpu_s_per_sim_s": 0.4, "peak_rss_mb": 130.0, "startup_cpu_s": 0.8},
        {"role": "agent", "cpu_s_per_sim_s": None, "peak_rss_mb": 110.0},
    ]
    f = role_figures(procs)
    assert f == {
        "processes": 3,
        "cpu_per_sim_s_mean": 0.3,
        "cpu_per_sim_s_max": 0.4,
        "rss_mb_max": 130.0,
        "startup_cpu_s_mean": 0.9,
    }
    assert role_figures([]) == {
        "processes": 0,
        "cpu_per_sim_s_mean": None,
        "cpu_per_sim_s_max": None,
        "rss_mb_max": None,
        "startup_cpu_s_mean": None,
    }


def test_a_row_from_a_launcher_report():
    spec = plan_cost_runs([4], [], 20.0)[0]
    run = make_row(spec, 1, launcher_report(4, agent=[0.2, 0.3, 0.4, 0.5]), "r.mcap")
    row = cost_row(run, True, spec.robots)
    assert row["scenario"] == f"{FAMILY}-4" and row["name"] == f"{FAMILY}-4-s0"
    assert row["family"] and row["robots"] == 4 and row["status"] == 1 and not crashed(row)
    assert row["sim_s"] == 20.0 and row["rtf"] == 0.5 and row["record"] == "r.mcap"
    a, w, rec = (row["roles"][k] for k in ("agent", "world", "recorder"))
    assert a["processes"] == 4 and a["cpu_per_sim_s_mean"] == 0.35 and a["cpu_per_sim_s_max"] == 0.5
    assert a["rss_mb_max"] == 133.0 and a["startup_cpu_s_mean"] == 1.05
    assert w == {
        "processes": 1,
        "cpu_per_sim_s_mean": 0.2,
        "cpu_per_sim_s_max": 0.2,
        "rss_mb_max": 60.0,
        "startup_cpu_s_mean": 0.5,
    }
    assert rec["cpu_per_sim_s_mean"] == 0.1 and rec["rss_mb_max"] == 200.0
    assert row["cpu_per_sim_s_total"] == pytest.approx(0.2 + 0.1 + 1.4)
    assert row["messages_per_s"]["robot/*/odom"] == 50.0
    assert row["messages_per_s_total"]["robot/*/odom"] == 200.0
    assert row["messages_per_s"]["fleet/state"] == 100.0
    # A run that crashed before the launcher reported: a row with no figures.
    empty = cost_row(make_row(spec, 3, None, error="RuntimeError: boom"), True, 4)
    assert crashed(empty) and empty["robots"] == 4 and empty["error"] == "RuntimeError: boom"
    assert empty["roles"]["agent"]["cpu_per_sim_s_mean"] is None
    assert empty["cpu_per_sim_s_total"] is None and empty["messages_per_s"] == {}


def test_scaling_is_each_fleet_s_agent_mean_over_the_smallest_s():
    rows, _ = rows_for({4: 0.2, 8: 0.22, 16: 0.3})
    sc = scaling(rows)
    assert [s["robots"] for s in sc] == [4, 8, 16]  # the family only, not default's 7
    assert [s["ratio"] for s in sc] == [1.0, 1.1, 1.5]
    assert sc[1]["agent_cpu_per_sim_s_mean"] == 0.22 and sc[0]["scenario"] == f"{FAMILY}-4"
    rows[0]["status"] = 3  # a crashed smallest fleet is no base
    assert [s["robots"] for s in scaling(rows)] == [8, 16]
    assert scaling(rows)[1]["ratio"] == pytest.approx(0.3 / 0.22, abs=1e-3)


def test_targets():
    rows, _ = rows_for(
        {4: 0.07, 8: 0.075, 16: 0.08}, extra=0.06, world=0.09, recorder=0.04, rtf=0.97
    )
    for r in rows:
        r["roles"]["recorder"]["rss_mb_max"] = 70.0
    t = targets_met(rows)
    assert t == {
        "agent<=0.08": True,
        "world<=0.1 at 16": True,
        "recorder<=0.05": True,
        "recorder<=80MB": True,
        "rtf>=0.95 up to 16": True,
        "agent flat within 20%": True,
    }
    rows[2]["roles"]["world"]["cpu_per_sim_s_mean"] = 0.12  # the 16-robot run's world
    rows[3]["rtf"] = 0.5  # default, 7 robots
    rows[1]["roles"]["agent"]["cpu_per_sim_s_mean"] = 0.09
    t = targets_met(rows)
    assert not t["world<=0.1 at 16"] and not t["rtf>=0.95 up to 16"] and not t["agent<=0.08"]
    assert t["agent flat within 20%"] is False  # 0.09 / 0.07 = 1.29
    assert t["recorder<=0.05"] and t["recorder<=80MB"]
    rows[0]["roles"]["recorder"]["rss_mb_max"] = 81.0
    assert targets_met(rows)["recorder<=80MB"] is False
    rows, _ = rows_for({4: 0.1, 32: 0.115}, scenarios=(), rtf=0.2)
    rows[0]["rtf"] = 0.96  # 32 robots need not keep real time
    t = targets_met(rows)
    assert t["world<=0.1 at 16"] is None and t["rtf>=0.95 up to 16"] is True
    assert t["agent flat within 20%"] is True
    rows, _ = rows_for({4: 0.1}, scenarios=())
    assert targets_met(rows)["agent flat within 20%"] is None  # one fleet size: nothing to judge
    assert exit_status(rows) == 0
    rows[0]["status"] = 3
    assert exit_status(rows) == 3 and targets_met(rows)["agent<=0.08"] is None


def _doc(rows) -> dict:
    return json.loads(json.dumps(bench_json(rows, 20.0)))


def test_the_json_shape():
    rows, _ = rows_for({4: 0.2, 8: 0.25})
    doc = _doc(rows)
    assert doc["bench"] == "cost" and "cores" in doc["machine"] and "commit" in doc
    assert doc["family"] == FAMILY and doc["rtf_target"] == 1.0 and doc["duration_s"] == 20.0
    assert {"rows", "scaling", "targets"} <= set(doc)
    for r in doc["rows"]:
        assert {"scenario", "robots", "rtf", "roles", "messages_per_s"} <= set(r)
        assert set(r["roles"]) == {"agent", "world", "recorder"}
        for role in r["roles"].values():
            assert {"cpu_per_sim_s_mean", "cpu_per_sim_s_max", "rss_mb_max"} <= set(role)
        assert all(isinstance(v, float) for v in r["messages_per_s"].values())
    assert [r["scenario"] for r in doc["rows"]] == [f"{FAMILY}-4", f"{FAMILY}-8", "default"]
    assert [r["family"] for r in doc["rows"]] == [True, True, False]


def test_the_table_has_a_line_per_run_the_messages_and_the_scaling():
    rows, _ = rows_for({4: 0.2, 8: 0.25})
    text = format_table(_doc(rows))
    lines = text.splitlines()
    assert "at most 20 sim s per run" in lines[0]
    head = next(ln for ln in lines if ln.startswith("scenario"))
    for col in ("robots", "rtf", "agent mean", "agent max", "world", "recorder", "agent MB"):
        assert col in head
    assert any(ln.startswith(f"{FAMILY}-4 ") and " 0.200 " in ln for ln in lines)
    assert any(ln.startswith("default ") for ln in lines)
    odom = next(ln for ln in lines if ln.startswith("robot/*/odom"))
    assert "50.0 (200)" in odom and "50.0 (400)" in odom
    i = lines.index(next(ln for ln in lines if ln.startswith("agent cost vs fleet size")))
    assert lines[i + 1].split() == ["robots", "agent", "mean", "ratio", "to", "4"]
    assert lines[i + 2].split() == ["4", "0.200", "1.00"]
    assert lines[i + 3].split() == ["8", "0.250", "1.25"]
    assert "agent flat within 20% NO" in text and "machine: " in text and "commit: " in text


def test_the_report_renders_the_cost_json():
    rows, _ = rows_for({4: 0.2, 8: 0.25})
    doc = _doc(rows)
    assert kind_of(doc) == "cost"
    assert kind_of({k: v for k, v in doc.items() if k != "bench"}) == "cost"
    table = markdown(doc)
    assert table.startswith(f"Machine: {doc['machine']}. Commit: {doc['commit'] or 'not recorded'}")
    assert "| scenario | robots | sim s | rtf | agent CPU per sim s, mean | agent max |" in table
    assert f"| {FAMILY}-4 | 4 | 20.0 | 0.50 | 0.200 | 0.200 |" in table
    assert "| `robot/*/odom` | 50.0 (200) | 50.0 (400) |" in table
    assert "| 8 | 0.250 | 1.25 |" in table and "ratio to 4 robots" in table
    assert "Targets: agent<=0.08 NO" in table and "and default" in table
    bad = json.loads(json.dumps(doc))
    del bad["rows"][0]["roles"]
    with pytest.raises(ReportError, match="bench-cost JSON"):
        markdown(bad)


def test_the_cost_block_in_docs():
    text = "# B\n<!-- bench-table:cost generated -->\nold\n<!-- end bench-table:cost -->\ntail\n"
    out = replace_table(text, "NEW", kind="cost")
    assert "NEW" in out and "old" not in out and out.endswith("tail\n")
    real = (ROOT / "docs" / "benchmarks.md").read_text().splitlines()
    is_start, end_line = markers("cost")
    assert sum(map(is_start, real)) == 1 and real.count(end_line) == 1


def test_progress_says_ran_or_crashed():
    specs = plan_cost_runs([4], [], 20.0)
    out = io.StringIO()
    p = CostProgress(1, stream=out, tty=False)
    p.begin(specs[0])
    p.end(make_row(specs[0], 1, launcher_report(4, rtf=0.8)))
    p.close()
    assert f"{FAMILY}-4-s0: ran, 20.0 sim s at 0.80 x real time" in out.getvalue()
    p = CostProgress(1, stream=io.StringIO(), tty=False)
    p.begin(specs[0])
    p.end(make_row(specs[0], 3, None))
    assert "crashed" in p.stream.getvalue()


def test_start_track_keeps_its_first_sample():
    t = StartTrack()
    t.update(os.getpid())
    first = t.first_cpu_s
    assert first is not None and first > 0
    sum(i * i for i in range(300_000))
    t.update(os.getpid())
    assert t.first_cpu_s == first and t.cpu_s >= first


class FakeRunner:
    def __init__(self, status=1) -> None:
        self.status = status
        self.calls = []
        self.last_record = None

    def __call__(self, spec):
        self.calls.append(spec.name)
        return self.status, launcher_report(spec.robots)


def _args(*argv):
    from drho_world.cli import build_parser

    return build_parser().parse_args(["bench-cost", *argv])


def test_the_command_runs_prints_and_writes_json(tmp_path, capsys):
    from drho_world.commands.bench_cost import run

    out = tmp_path / "cost.json"
    runner = FakeRunner()
    argv = ("--robots", "8", "4", "--json", str(out), "--out-dir", str(tmp_path / "d"), "--quiet")
    assert run(_args(*argv), runner=runner) == 0
    assert runner.calls == [f"{FAMILY}-4-s0", f"{FAMILY}-8-s0", "default"]
    text = capsys.readouterr().out
    assert "agent cost vs fleet size" in text
    doc = json.loads(out.read_text())
    assert doc["bench"] == "cost" and len(doc["rows"]) == 3 and markdown(doc)
    kept = tmp_path / "kept"
    argv = ("--robots", "4", "--scenarios", "--quiet", "--out-dir", str(kept))
    assert run(_args(*argv), runner=FakeRunner(3)) == 3
    assert f"recordings and logs in {kept}/" in capsys.readouterr().err


def test_the_command_refuses_bad_flags(tmp_path, capsys):
    from drho_world.cli import main
    from drho_world.commands.bench_cost import run

    for argv in (["--robots", "1"], ["--robots", "x"], ["--duration", "0"], ["--robots"]):
        with pytest.raises(SystemExit) as e:
            main(["bench-cost", *argv])
        assert e.value.code == 2
    assert run(_args("--scenarios", "no-such-scenario"), runner=FakeRunner()) == 2
    assert run(_args("--json", str(tmp_path / "no" / "x.json")), runner=FakeRunner()) == 2
    assert "bench-cost:" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["bench-cost", "--help"])
    assert e.value.code == 0
    helptext = capsys.readouterr().out
    for flag in ("--robots", "--scenarios", "--duration", "--json", "--out-dir", "--quiet"):
        assert flag in helptext
