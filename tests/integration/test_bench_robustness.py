"""``drho-world bench`` on three tiny robustness rows, run for real: empty-swap-2 with half of
``fleet/state`` lost at every agent, and empty-swap-2 with agent b killed by the launcher at sim
2 s. The impaired row succeeds; the kill row is no crash (only the killed agent died) and
succeeds because the survivor reached with no contact; the bench exits 0."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

ROOT = Path(__file__).resolve().parents[2]
# Wall s the whole bench may take (three 2-robot runs at rtf 1, ~15 s each with their start-up).
TIMEOUT_S = 220.0

# The two rows, as a suite of their own: the bench's own CLI, with the suite table extended.
SCRIPT = """
import sys
from drho_world import cli
from drho_world.bench import suites

suites.VARIANT_SUITES["tiny"] = (
    suites.impaired("empty-swap-2", "fleet/state:loss=0.5"),
    suites.faulted("empty-swap-2", ("kill", "b", 2.0)),
    suites.faulted("empty-swap-2", ("goals", "*", 1.0)),
)
sys.exit(cli.main(["bench", "tiny", "--quiet", "--json", sys.argv[1], "--out-dir", sys.argv[2]]))
"""


def test_bench_runs_an_impaired_row_and_a_kill_row(tmp_path):
    out = tmp_path / "bench.json"
    try:
        p = subprocess.run(
            [sys.executable, "-c", SCRIPT, str(out), str(tmp_path / "runs")],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=TIMEOUT_S,
        )
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"bench still running after {TIMEOUT_S} s\n{exc.stdout}\n{exc.stderr}")
    context = f"\nstdout:\n{p.stdout[-3000:]}\nstderr:\n{p.stderr[-3000:]}"
    assert p.returncode == 0, context
    doc = json.loads(out.read_text())
    lossy, kill, storm = doc["runs"]
    assert [r["label"] for r in doc["runs"]] == [
        "empty-swap-2 fleet/state loss=0.5",
        "empty-swap-2 kill b@2s",
        "empty-swap-2 goals *@1s",
    ], context
    assert [s["scenario"] for s in doc["summary"]] == [
        "empty-swap-2 fleet/state loss=0.5",
        "empty-swap-2 kill b@2s",
        "empty-swap-2 goals *@1s",
        "all",
    ]

    assert lossy["status"] == 0 and lossy["success"] is True, context
    assert lossy["ran_as_intended"] is True and lossy["variant"]["rtf"] == 1.0
    assert lossy["collisions"] == {"robot_robot": 0, "robot_obstacle": 0}
    # Every agent received fleet/state through the impairment (its ImpairReport is recorded).
    assert lossy["variant"]["impair"] == ["fleet/state:loss=0.5"]

    assert kill["status"] == 3, context  # the launcher's: an agent died
    assert kill["expected_deaths"] == ["b"] and kill["ran_as_intended"] is True, context
    assert [(d["role"], d["name"], d["how"]) for d in kill["died"]] == [
        ("agent", "b", "killed by SIGKILL")
    ]
    assert kill["died"][0]["sim_s"] >= 2.0
    assert kill["per_robot"]["a"]["reached"] is True, context
    assert kill["success"] is True and kill["inspect_success"] is False, context
    launch_txt = Path(kill["record"]).with_suffix(".launch.txt").read_text()
    assert "launch: fault: SIGKILL to agent b at sim 2." in launch_txt
    # The storm: each robot's goal replaced by its start, then by its own goal again, through
    # goal tools the launcher started; both answered, and both robots reach the last one.
    assert storm["status"] == 0 and storm["success"] is True, context
    storm_txt = Path(storm["record"]).with_suffix(".launch.txt").read_text()
    assert "launch: fault: goal storm on * at sim 1." in storm_txt
    assert "not accepted" not in storm_txt
    from protocol.runfile import RunFile

    ids = {}
    for m in RunFile(storm["record"]).messages({"robot/a/goal_ack", "robot/b/goal_ack"}):
        ack = m.decode()
        if ack.accepted:
            ids.setdefault(m.key.split("/")[1], set()).add(ack.id)
    assert {k: len(v - {0}) for k, v in ids.items()} == {"a": 2, "b": 2}, ids
    summary = {s["scenario"]: s for s in doc["summary"]}
    assert summary["all"]["crashed"] == 0 and summary["all"]["success"] == 3
