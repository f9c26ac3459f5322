"""``drho-world bench-cost`` as a real process: two tiny fleets at real time, their JSON."""

from __future__ import annotations

import json

import pytest

from drho_world.bench.report import markdown

pytestmark = pytest.mark.integration


def test_bench_cost_runs_tiny_fleets_and_writes_its_json(procs, tmp_path):
    out = tmp_path / "cost.json"
    proc = procs.start(
        "bench-cost",
        "--robots",
        "2",
        "--scenarios",
        "empty-swap-2",
        "--duration",
        "3",
        "--json",
        str(out),
        "--out-dir",
        str(tmp_path / "runs"),
        name="bench-cost",
    )
    try:
        rc = proc.wait(120)
    finally:
        procs.stop(proc)
    stdout, stderr = procs.output(proc)
    context = f"\nstdout:\n{stdout[-3000:]}\nstderr:\n{stderr[-3000:]}"
    assert rc == 0, context
    doc = json.loads(out.read_text())
    assert doc["bench"] == "cost" and doc["machine"] and "commit" in doc, context
    assert [(r["scenario"], r["robots"]) for r in doc["rows"]] == [
        ("random-tour-2", 2),
        ("empty-swap-2", 2),
    ], context
    for r in doc["rows"]:
        assert 0 < r["sim_s"] <= 3.0 + 1e-6 and 0 < r["rtf"] <= 1.1, context
        assert r["roles"]["agent"]["processes"] == 2, context
        for name, role in r["roles"].items():
            for key in ("cpu_per_sim_s_mean", "cpu_per_sim_s_max", "rss_mb_max"):
                assert role[key] is not None and role[key] > 0, (name, key, context)
        rates = r["messages_per_s"]
        assert rates["robot/*/odom"] > 0 and rates["clock"] > 0, context
        assert not any(k.startswith("robot/r0/") for k in rates), context
        assert r["messages_before_start"] >= 0, context
        assert (tmp_path / "runs").is_dir()
    assert [s["robots"] for s in doc["scaling"]] == [2] and doc["scaling"][0]["ratio"] == 1.0
    assert "agent cost vs fleet size" in stdout and "ran" in stderr, context
    assert markdown(doc)
