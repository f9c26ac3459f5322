"""The bench's pure parts: planning runs, rows, aggregation, the table, JSON, exit statuses and
the CLI's argument errors, with a fake runner standing in for the launcher."""

from __future__ import annotations

import io
import json
import threading

import pytest

from drho_world import cli
from drho_world.bench.fleet import (
    BenchError,
    BenchInterrupted,
    Progress,
    aggregate,
    bench_json,
    exit_status,
    format_table,
    make_row,
    plan_runs,
    run_bench,
)
from drho_world.bench.suites import lower_bound_s
from drho_world.commands import bench as bench_cmd
from drho_world.recording.metrics import RunMetrics
from protocol.scenario import load_scenario

INSPECT_KEYS = set(RunMetrics().result())


def canned(
    success=True,
    makespan=None,
    clearance=0.1,
    rr=0,
    ro=0,
    stalled=(),
    fb_p95=2.0,
    rate=25.0,
    path_ratio=1.1,
    robots=2,
):
    """An inspect report as the launcher would return it (every key, figures chosen)."""
    rep = RunMetrics().result()
    rep.update(
        scenario="recorded-name",
        duration_s=20.0,
        robots=robots,
        reached=robots if success else robots - 1,
        success=success,
        collisions={"robot_robot": rr, "robot_obstacle": ro},
        min_clearance_m=clearance,
        makespan_s=makespan,
        path_length_ratio=path_ratio,
        stalled=list(stalled),
        wall_s=3.0,
    )
    rep["plan"] = dict(
        rep["plan"], rate_hz=rate, feedback_ms=dict(rep["plan"]["feedback_ms"], p95=fb_p95)
    )
    return rep


class FakeRunner:
    """Returns canned (status, report) per run name; records what it was asked to run."""

    def __init__(self, results: dict) -> None:
        self.results = results
        self.calls = []

    def __call__(self, spec):
        self.calls.append((spec.name, spec.seed))
        out = self.results[spec.name]
        if isinstance(out, Exception):
            raise out
        return out


def test_plan_runs_seeds_random_scenarios_and_runs_fixed_ones_once():
    runs = plan_runs(["random-swap-10", "empty-swap-2", "smoke"], seeds=3)
    names = [r.name for r in runs]
    # smoke = empty-swap-2 (already listed: once) + circle-4
    assert names == [
        "random-swap-10-s0",
        "random-swap-10-s1",
        "random-swap-10-s2",
        "empty-swap-2",
        "circle-4",
    ]
    assert [r.index for r in runs] == list(range(5))
    assert [r.seed for r in runs[:3]] == [0, 1, 2] and all(r.random for r in runs[:3])
    assert not runs[3].random and runs[3].seed == load_scenario("empty-swap-2").seed
    for r in runs:
        assert r.lower_bound_s == pytest.approx(lower_bound_s(load_scenario(r.name)), abs=1e-4)
        assert r.robots == len(load_scenario(r.name).robots)
    # The bounds follow the seed's layout.
    assert len({r.lower_bound_s for r in runs[:3]}) == 3
    for bad, msg in [
        ((["nope"], 1), "nope: scenario"),
        ((["circle-4"], 0), "--seeds"),
        (([], 1), "at least one"),
    ]:
        with pytest.raises(BenchError, match=msg):
            plan_runs(*bad)


def test_rows_carry_every_inspect_key_the_bound_and_the_ratio():
    spec = plan_runs(["circle-4"])[0]  # radius 4 m at 1 m/s: the bound is 8 s
    row = make_row(spec, 0, canned(makespan=10.0, stalled=["r1"]), record="x.mcap")
    assert INSPECT_KEYS <= set(row)
    assert row["scenario"] == "circle-4" and row["name"] == "circle-4" and row["seed"] == 0
    assert row["lower_bound_s"] == pytest.approx(8.0)
    assert row["makespan_ratio"] == pytest.approx(10.0 / 8.0)
    assert row["stalled"] == ["r1"] and row["record"] == "x.mcap" and row["status"] == 0
    crashed = make_row(spec, 3, None, error="boom")
    assert INSPECT_KEYS <= set(crashed)
    assert crashed["makespan_ratio"] is None and crashed["success"] is None
    assert crashed["error"] == "boom"


def _bench_rows():
    specs = plan_runs(["random-swap-10", "circle-4"], seeds=2)
    lb0, lb1 = specs[0].lower_bound_s, specs[1].lower_bound_s
    runner = FakeRunner(
        {
            "random-swap-10-s0": (
                0,
                canned(makespan=1.5 * lb0, clearance=0.05, fb_p95=3.0, rate=24.0, path_ratio=1.2),
            ),
            "random-swap-10-s1": (
                1,
                canned(
                    success=False,
                    makespan=None,
                    clearance=-0.02,
                    rr=1,
                    ro=2,
                    stalled=["r3", "r7"],
                    fb_p95=9.0,
                    rate=20.0,
                    path_ratio=1.4,
                ),
            ),
            "circle-4": (0, canned(makespan=12.0, clearance=0.3)),
        }
    )
    rows = run_bench(specs, runner)
    return specs, runner, rows, (lb0, lb1)


def test_aggregate_and_table_from_a_fake_runner():
    specs, runner, rows, (lb0, _) = _bench_rows()
    assert runner.calls == [("random-swap-10-s0", 0), ("random-swap-10-s1", 1), ("circle-4", 0)]
    summ = aggregate(rows)
    assert [s["scenario"] for s in summ] == ["random-swap-10", "circle-4", "all"]
    swap, circle, total = summ
    assert (swap["runs"], swap["success"], swap["success_rate"]) == (2, 1, 0.5)
    assert swap["collisions"] == 3 and swap["min_clearance_m"] == pytest.approx(-0.02)
    assert swap["makespan_ratio"] == pytest.approx(1.5)  # only the run that has a makespan
    assert swap["path_length_ratio"] == pytest.approx(1.3)
    assert swap["plan_rate_hz"] == pytest.approx(22.0)
    assert swap["feedback_ms_p95"] == pytest.approx(9.0)  # the worst run's
    assert swap["stalled"] == 2
    assert circle["makespan_ratio"] == pytest.approx(12.0 / 8.0)
    assert (total["runs"], total["success"], total["collisions"]) == (3, 2, 3)
    assert total["min_clearance_m"] == pytest.approx(-0.02)
    table = format_table(summ)
    lines = table.splitlines()
    assert lines[0].split()[:3] == ["scenario", "runs", "success"]
    swap_line = next(ln for ln in lines if ln.startswith("random-swap-10"))
    assert "1/2 50%" in swap_line and "-0.020" in swap_line and "1.50" in swap_line
    assert swap_line.split()[-1] == "2"  # stalled robots
    assert lines[-1].startswith("all") and "2/3 67%" in lines[-1]
    assert exit_status(rows) == 0  # a failed run is a result, not an error


def test_json_has_every_run_with_the_issue_keys():
    _, _, rows, _ = _bench_rows()
    doc = json.loads(json.dumps(bench_json(rows)))
    assert len(doc["runs"]) == 3
    for run in doc["runs"]:
        assert {"scenario", "seed", "lower_bound_s", "makespan_ratio", "stalled"} <= set(run)
        assert INSPECT_KEYS <= set(run)
    assert [r["seed"] for r in doc["runs"]] == [0, 1, 0]
    assert doc["runs"][1]["stalled"] == ["r3", "r7"]
    assert doc["summary"][-1]["scenario"] == "all"


def test_a_crashing_run_is_recorded_and_the_bench_goes_on():
    specs = plan_runs(["empty-swap-2", "circle-4", "circle-3"])
    runner = FakeRunner(
        {
            "empty-swap-2": (3, None),
            "circle-4": RuntimeError("no zenoh"),
            "circle-3": (0, canned(makespan=9.0)),
        }
    )
    rows = run_bench(specs, runner)
    assert [r["status"] for r in rows] == [3, 3, 0]
    assert "RuntimeError: no zenoh" in rows[1]["error"]
    assert exit_status(rows) == 3
    assert "crashed" in format_table(aggregate(rows))


def test_stop_ends_the_bench_and_keeps_finished_runs():
    specs = plan_runs(["circle-3", "circle-4", "circle-5"])
    stop = threading.Event()

    def runner(spec):
        if spec.name == "circle-4":
            stop.set()  # a signal arrives during the second run
        return 0, canned(makespan=9.0)

    with pytest.raises(BenchInterrupted) as e:
        run_bench(specs, runner, stop=stop)
    assert [r["name"] for r in e.value.rows] == ["circle-3"]


def test_progress_lines_when_not_a_terminal():
    stream = io.StringIO()
    t = [100.0]
    specs = plan_runs(["circle-3", "circle-4"])
    prog = Progress(len(specs), stream=stream, tty=False, clock=lambda: t[0])

    def runner(spec):
        t[0] += 65.0
        return (0 if spec.name == "circle-3" else 1), canned(makespan=9.0)

    run_bench(specs, runner, prog)
    lines = stream.getvalue().splitlines()
    assert lines[0].startswith("bench [0/2]") and "circle-3 (3 robots)" in lines[0]
    assert lines[1] == "bench [1/2] circle-3: ok  elapsed 0:01:05"
    assert lines[3] == "bench [2/2] circle-4: failed  elapsed 0:02:10"


def _args(argv):
    return cli.build_parser().parse_args(["bench", *argv])


def test_cli_with_a_fake_runner_prints_the_table_and_writes_json(tmp_path, capsys):
    out = tmp_path / "bench.json"
    runner = FakeRunner(
        {"circle-3": (0, canned(makespan=9.0)), "circle-4": (1, canned(success=False, rr=1))}
    )
    status = bench_cmd.run(
        _args(
            [
                "circle-3",
                "circle-4",
                "--json",
                str(out),
                "--quiet",
                "--out-dir",
                str(tmp_path / "runs"),
            ]
        ),
        runner=runner,
    )
    assert status == 0
    text = capsys.readouterr().out
    assert "circle-3" in text and "circle-4" in text and "1/2 50%" in text
    doc = json.loads(out.read_text())
    assert [r["name"] for r in doc["runs"]] == ["circle-3", "circle-4"]
    assert doc["runs"][1]["collisions"]["robot_robot"] == 1
    crash = FakeRunner({"circle-3": (3, None)})
    assert bench_cmd.run(_args(["circle-3", "--quiet"]), runner=crash) == 3


def test_cli_argument_errors_exit_2(tmp_path, capsys):
    for argv in (["bench", "--seeds", "0"], ["bench", "--seeds", "x"], ["bench", "--bogus"]):
        with pytest.raises(SystemExit) as e:
            cli.main(argv)
        assert e.value.code == 2
    never = FakeRunner({})
    assert bench_cmd.run(_args(["no-such-scenario"]), runner=never) == 2
    assert (
        bench_cmd.run(_args(["circle-3", "--json", str(tmp_path / "no" / "x.json")]), runner=never)
        == 2
    )
    assert (
        bench_cmd.run(
            _args(["circle-3", "--planner-config", str(tmp_path / "none.toml")]), runner=never
        )
        == 2
    )
    assert bench_cmd.run(_args(["circle-3", "--start-timeout", "0"]), runner=never) == 2
    assert never.calls == []
    err = capsys.readouterr().err
    assert "no-such-scenario" in err and "--json" in err
    # --list plans without running.
    assert bench_cmd.run(_args(["literature", "--list", "--seeds", "2"]), runner=never) == 0
    listed = capsys.readouterr().out.split("\n")
    assert any(ln.startswith("random-swap-10-s1") for ln in listed) and never.calls == []


def test_the_bench_json_names_its_machine_and_commit_and_reports_as_markdown(tmp_path):
    from drho_world.bench.report import END, ReportError, main, markdown, replace_table

    rows = [make_row(plan_runs(["circle-4"])[0], 0, canned(makespan=9.0))]
    doc = json.loads(json.dumps(bench_json(rows)))
    assert "cores" in doc["machine"]
    table = markdown(doc)
    assert f"Commit: {doc['commit'] or 'not recorded'}" in table
    assert "| circle-4 | 1 | 1/1 | 0 | 0.100 | 9.0 | 8.0 | 1.12 | 0 |" in table
    docs = tmp_path / "b.md"
    docs.write_text("# B\n<!-- bench-table: x -->\nold table\n")
    once = replace_table(docs.read_text(), table)
    assert "old table" in once and END in once
    twice = replace_table(once, table.replace("circle-4", "circle-5"))
    assert "circle-5" in twice and "| circle-4 |" not in twice and "old table" in twice
    with pytest.raises(ReportError, match="missing"):
        markdown({"runs": []})
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert main([str(bad)]) == 2
