"""Make the recorded planner inputs that ``tests/unit/test_replay_fixture.py`` replays.

    python -m tests.replay_fixture            # records a lockstep run, writes tests/data/
    python -m tests.replay_fixture --upgrade  # adds fields new to the protocol, as defaults

The fixture pins behaviour: a change meant to keep the planner's plans (an optimisation, a
refactor) must replay it exactly. A change meant to alter them regenerates it, and says so in
its commit. Each file holds one robot's inputs (odometry, scans, goals, goal acks, prep traces,
diags; not its ``regions``, which are outputs), its published plans, every ``fleet/state`` and
the world's map, zstd-compressed.

``--upgrade`` keeps the recorded plans and fills, in every message, the fields the protocol has
gained since with their defaults: for a field that does not change what the planner does (a new
output in Diag, a new input it ignores when absent), the fixture then still pins the old plans.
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
    from protocol.runfile import RunFile

    base = f"robot/{robot}/"
    leaves = ("odom", "scan", "diag", "prep", "traj", "goal", "goal_ack")
    want = {base + leaf for leaf in leaves} | {"fleet/state", "world/map"}
    rows = []
    seen_map = False
    for m in RunFile(run_path).messages(want):
        data = m.data
        if m.key == "world/map":
            if seen_map:
                continue
            seen_map = True
        rows.append((m.topic, m.log_time_ns, m.publish_time_ns, data))
    _write(out, rows)
    return len(rows)


def _write(out: Path, messages) -> None:
    """``(topic, log_time_ns, publish_time_ns, payload)`` rows to a zstd MCAP at ``out``."""
    from mcap.writer import CompressionType, Writer

    with out.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="drho tests.replay_fixture")
        schema = w.register_schema(name="drho", encoding="", data=b"")
        channels: dict[str, int] = {}
        for topic, log_ns, pub_ns, data in messages:
            if topic not in channels:
                channels[topic] = w.register_channel(
                    topic=topic, message_encoding="msgpack", schema_id=schema
                )
            w.add_message(
                channel_id=channels[topic], log_time=log_ns, publish_time=pub_ns, data=data
            )
        w.finish()


def upgrade(path: Path) -> int:
    """Fill the fields missing from ``path``'s messages with their defaults (packed as the codec
    packs them); returns how many messages changed."""
    import dataclasses

    import msgpack

    from protocol import MESSAGE_TYPES
    from protocol.runfile import RunFile

    rows, changed = [], 0
    for m in RunFile(path).messages():
        data = m.data
        cls = MESSAGE_TYPES.get(m.type_name or "")
        if cls is not None:
            body = msgpack.unpackb(data)
            fields = {f.name: f for f in dataclasses.fields(cls) if f.name in cls.FIELDS}
            missing = [name for name in fields if name not in body]
            for name in missing:
                f = fields[name]
                default = (
                    f.default_factory()
                    if f.default_factory is not dataclasses.MISSING
                    else f.default
                )
                body[name] = cls.FIELDS[name].pack(default)
            if missing:
                data = msgpack.packb(body)
                changed += 1
        rows.append((m.topic, m.log_time_ns, m.publish_time_ns, data))
    tmp = path.with_suffix(".tmp")
    _write(tmp, rows)
    tmp.replace(path)
    return changed


def main() -> int:
    if sys.argv[1:] == ["--upgrade"]:
        for robot in ROBOTS:
            print(f"{fixture_path(robot)}: {upgrade(fixture_path(robot))} messages upgraded")
        return 0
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
