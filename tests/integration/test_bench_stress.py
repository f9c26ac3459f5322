"""``drho-world bench stress`` on one small seed, run for real: random-mixed-1 forced to 8
robots, capped at 10 sim s (too short for the slowest to arrive, so the not-arrived report is
exercised too). The run is no crash, its row carries the per-seed figures, every robot that did
not arrive is named with its last mode and a position read from world/truth, and the summary
adds up."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
# Wall s the bench may take: one 8-robot fleet for 10 sim s in lockstep, start-up included
# (~30 s on an idle 2-core machine; lockstep slows down, rather than changes, under load).
TIMEOUT_S = 240.0
DURATION_S = 10.0


def test_bench_stress_runs_one_small_seed_end_to_end(tmp_path):
    out = tmp_path / "stress.json"
    argv = [
        sys.executable,
        "-m",
        "drho_world",
        "bench",
        "stress",
        "--seeds",
        "1",
        "--first-seed",
        "1",
        "--robots",
        "8",
        "--duration",
        str(DURATION_S),
        "--quiet",
        "--json",
        str(out),
        "--out-dir",
        str(tmp_path / "runs"),
    ]
    try:
        p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"bench still running after {TIMEOUT_S} s\n{exc.stdout}\n{exc.stderr}")
    context = f"\nstdout:\n{p.stdout[-3000:]}\nstderr:\n{p.stderr[-3000:]}"
    assert p.returncode == 0, context
    doc = json.loads(out.read_text())
    assert doc["bench"] == "stress" and doc["machine"] and "commit" in doc
    (row,) = doc["rows"]
    assert row["name"] == "random-mixed-1-n8" and row["seed"] == 1 and row["robots"] == 8
    assert row["ran_as_intended"] is True, context
    assert len(row["models"]) == 5 and sum(row["models"].values()) == 8
    assert row["contacts"] is not None and row["min_clearance_m"] is not None
    assert row["duration_s"] <= DURATION_S + 0.5
    assert row["reached"] + len(row["not_arrived"]) == 8
    for s in row["not_arrived"]:
        assert s["mode"], (s, context)
        assert s["position_m"] is not None and s["distance_to_goal_m"] > 0, (s, context)
    summary = doc["summary"]
    assert summary["seeds"] == 1 and summary["robots"] == 8
    assert summary["arrived"] == row["reached"] and summary["crashed"] == 0
    assert "robots arrived" in p.stdout and "seed" in p.stdout.splitlines()[0], context
