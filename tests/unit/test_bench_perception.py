"""bench-perception: a tiny smoke run of one scene, and the CLI's JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drho_agent import cli
from drho_agent.bench.perception import SCENES, SENSORS, Drive, record, run_bench, score


def test_scenes_and_drive_are_sane():
    assert set(SCENES) == {"intersection", "field", "clutter"}
    for scene in SCENES.values():
        d = Drive(scene.path, 1.0)
        t = np.arange(0.0, d.duration_s, 0.01)
        xy, yaw = d.at(t)
        step = np.hypot(*np.diff(xy, axis=0).T)
        assert step.max() < 1.05 * 0.01  # no jumps, at most top speed
        assert np.abs(np.diff(yaw)).max() < 0.05  # heading continuous (< 5 rad/s)


def test_smoke_run_on_one_scene():
    rows = run_bench(["field"], ["lsq"], [0.01], max_scans=15)
    assert [(r.method, r.compensation) for r in rows] == [("lsq", True), ("lsq", False)]
    for r in rows:
        d = r.as_dict()
        assert set(d) == {
            "scene",
            "method",
            "noise_m",
            "compensation",
            "coverage",
            "excess",
            "false_obstacles",
            "missed_obstacles",
            "scan_ms",
            "map_size",
        }
        assert 0.0 <= d["coverage"] <= 1.0 and d["excess"] >= 0.0
        assert set(d["scan_ms"]) == {"p50", "p95"} and d["scan_ms"]["p50"] > 0
        assert d["map_size"] >= 1
    assert rows[0].extra["seen"] >= 1


def test_score_of_the_truth_itself_is_perfect():
    scene = SCENES["clutter"]
    from protocol.geometry import from_message

    truth = [from_message(o) for o in scene.obstacles]
    seen = np.ones(len(truth), dtype=bool)
    s = score(scene, seen, truth)
    assert s["coverage"] == pytest.approx(1.0)
    assert s["excess"] == pytest.approx(0.0, abs=1e-9)
    assert s["false_obstacles"] == 0 and s["missed_obstacles"] == 0
    empty = score(scene, seen, [])
    assert empty["coverage"] == 0.0 and empty["missed_obstacles"] == len(truth)


def test_record_marks_only_obstacles_hit():
    rec = record(SCENES["field"], SENSORS["disc"], 0.0, max_scans=3)
    assert len(rec.scans) == 3
    assert 0 < rec.seen.sum() < len(SCENES["field"].obstacles)


def test_cli_json(capsys):
    code = cli.main(
        [
            "bench-perception",
            "--scenario",
            "intersection",
            "--method",
            "lsq",
            "--noise",
            "0.01",
            "--max-scans",
            "8",
            "--json",
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["default_method"] in ("paper", "lsq")
    assert [r["scene"] for r in out["rows"]] == ["intersection", "intersection"]
    assert cli.main(["bench-perception", "--scenario", "nowhere"]) == 2
