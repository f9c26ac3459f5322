"""Smoke run of ``drho-agent bench-planner`` on a tiny grid."""

from __future__ import annotations

import json

import pytest

from drho_agent.bench.planner import format_table, make_problem, run_bench
from drho_agent.cli import main

KEYS = {
    "neighbours",
    "obstacles",
    "order",
    "safety",
    "variables",
    "constraints",
    "iterations",
    "feedback_ms",
    "preparation_ms",
    "solve_ms",
    "other_solver",
    "other_solve_ms",
    "prediction_ms",
    "contraction_ms",
    "build_ms",
}


def test_problem_generator_keeps_start_and_goal_free():
    pb = make_problem(4, 30, seed=1)
    assert len(pb.obstacles) == 30 and pb.nb_start.shape == (4, 2)
    for o in pb.obstacles:
        assert o.signed_distance(pb.start) > 0.5 and o.signed_distance(pb.goal) > 0.5


def test_run_bench_rows_have_the_issue_format():
    result = run_bench(cycles=3, grid=[(2, 5, 2, "samples"), (1, 0, 4, "hull")])
    assert len(result["rows"]) == 2
    for row in result["rows"]:
        assert KEYS <= set(row)
        for k in ("feedback_ms", "preparation_ms", "solve_ms", "other_solve_ms"):
            assert set(row[k]) == {"p50", "p95", "max"}
        assert row["feedback_ms"]["p50"] > 0 and row["variables"] > 0
        assert sum(row["fallbacks"].values()) == 3
    assert "feedback" in format_table(result)
    json.dumps(result)


def test_cli_json(capsys):
    rc = main(
        [
            "bench-planner",
            "--json",
            "--cycles",
            "2",
            "--neighbours",
            "0",
            "--obstacles",
            "0",
            "--order",
            "2",
            "--safety",
            "samples",
        ]
    )
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["neighbours"] for r in out["rows"]] == [0]


def test_cli_rejects_an_empty_selection(capsys):
    assert main(["bench-planner", "--neighbours", "3"]) == 2


@pytest.mark.parametrize("command", ["bench-planner", "bench-perception"])
def test_help_shows_real_defaults_and_never_none(command, capsys):
    from drho_agent.cli import build_parser

    with pytest.raises(SystemExit) as done:
        build_parser().parse_args([command, "--help"])
    assert done.value.code == 0
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "(default: None)" not in text and "(default: False)" not in text
    assert "(default: 0)" in text  # --seed: a real default is still shown
