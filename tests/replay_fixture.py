"""Make the recorded planner inputs that ``tests/unit/test_replay_fixture.py`` replays.

    python -m tests.replay_fixture            # records a lockstep run, writes tests/data/

The fixture pins behaviour: a change meant to keep the planner's plans (an optimisation, a
refactor) must replay it exactly. A change meant to alter them regenerates it, and says so in
its commit. Each file holds one robot's inputs (odometry, scans, goals, goal acks, prep traces,
diags without their regions), its published plans, every ``fleet/state`` and the world's map,
zstd-compressed.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"
SCENARIO = "default"
DURATION_S = 8.0
ROBOTS = ("burger1", "firefly1")


def fixture_path(robot: str) -> Path:
    return DATA / f"replay-{SCENARIO}-{robot}.mcap"


def strip(run_path: Path, robot: str, out: Path) -> int:
    """Copy what a replay of ``robot`` reads from ``run_path`` to ``out``; returns messages."""
    from mcap.writer import CompressionType, Writer

    from protocol import Diag, decode, encode
    from protocol.runfile import RunFile

    base = f"robot/{robot}/"
    leaves = ("odom", "scan", "diag", "prep", "traj", "goal", "goal_ack")
    want = {base + leaf for leaf in leaves} | {"fleet/state", "world/map"}
    n = 0
    seen_map = False
    with out.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="drho tests.replay_fixture")
        schema = w.register_schema(name="drho", encoding="", data=b"")
        channels: dict[str, int] = {}
        for m in RunFile(run_path).messages(want):
            data = m.data
            if m.key == "world/map":
                if seen_map:
                    continue
                seen_map = True
            elif m.key == base + "diag":
                d = decode(Diag, data)
                data = encode(
                    Diag(**{k: getattr(d, k) for k in Diag.FIELDS if not k.startswith("region_")})
                )
            if m.topic not in channels:
                channels[m.topic] = w.register_channel(
                    topic=m.topic, message_encoding="msgpack", schema_id=schema
                )
            w.add_message(
                channel_id=channels[m.topic],
                log_time=m.log_time_ns,
                publish_time=m.publish_time_ns,
                data=data,
            )
            n += 1
        w.finish()
    return n


def main() -> int:
    DATA.mkdir(exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run.mcap"
        cmd = [sys.executable, "-m", "drho_world", "launch", SCENARIO, "--lockstep", "--quiet"]
        cmd += ["--duration", str(DURATION_S), "--namespace", "fixture", "--record", str(run)]
        subprocess.run(cmd, check=False, cwd=tmp)
        for robot in ROBOTS:
            out = fixture_path(robot)
            n = strip(run, robot, out)
            print(f"{out}: {n} messages, {out.stat().st_size // 1024} KiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
