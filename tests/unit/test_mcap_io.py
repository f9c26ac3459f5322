"""RunWriter -> MCAP -> RunFile round trips, truncated files, and recover."""

from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from drho_world.commands.recover import recover
from drho_world.recording.mcap_io import NotMcapError, RunFile, check_mcap
from drho_world.recording.recorder import RunWriter
from protocol import Keys, encode
from protocol.messages import (
    Clock,
    Diag,
    Event,
    Map,
    Obstacle,
    Odom,
    Regions,
    RobotInfo,
    Trajectory,
    Truth,
)

GARBAGE = b"\x93\x01\x02not msgpack map"
T0_NS = 1_700_000_000_000_000_000


def synthetic_run(keys: Keys, duration_s: float = 4.0, dt_s: float = 0.02):
    """(full key, payload bytes, log_time_ns) of a two-robot run: map, truth, odom, clock, traj,
    diag and regions, events, one garbage traj and one key outside the contract."""
    names = ("a", "b")
    starts = np.array([[0.0, 0.0], [4.0, 0.0]])
    goals = np.array([[4.0, 0.5], [0.0, -0.5]])
    out = []
    wall = T0_NS

    def put(key, msg_or_bytes, t_s):
        nonlocal wall
        wall += 1_000_000
        data = msg_or_bytes if isinstance(msg_or_bytes, bytes) else encode(msg_or_bytes)
        out.append((key, data, wall))

    m = Map(
        stamp=0.0,
        scenario="synthetic-swap",
        obstacles=(
            Obstacle(kind="circle", c=np.array([2.0, 2.0]), r=0.5),
            Obstacle(kind="box", c=np.array([2.0, -2.0]), half=np.array([1.0, 0.3]), yaw=0.2),
        ),
        robots=tuple(
            RobotInfo(name=n, model="disc", radius=0.2, goal_tol=0.1, v_max=1.0, start=starts[i])
            for i, n in enumerate(names)
        ),
    )
    put(keys.world_map(), m, 0.0)
    n_steps = int(round(duration_s / dt_s))
    for k in range(n_steps + 1):
        t = k * dt_s
        s = min(1.0, t / (0.8 * duration_s))
        p = (1 - s) * starts + s * goals
        p[:, 1] += 0.4 * np.sin(np.pi * s) * np.array([1, -1])
        v = (goals - starts) / (0.8 * duration_s) * (s < 1.0)
        put(
            keys.truth(),
            Truth(
                stamp=t,
                names=names,
                p=p,
                v=v,
                yaw=np.zeros(2),
                goal=goals,
                reached=(np.linalg.norm(p - goals, axis=1) < 0.1).astype(np.uint8),
            ),
            t,
        )
        put(keys.clock(), Clock(stamp=t), t)
        if k % 2 == 0:
            for i, n in enumerate(names):
                put(
                    keys.odom(n),
                    Odom(stamp=t, p=p[i], v=v[i], a=np.zeros(2), yaw=0.0, yaw_rate=0.0),
                    t,
                )
                ctrl = p[i] + np.outer(np.arange(6) * 0.25, v[i] + 1e-3)
                put(keys.traj(n), Trajectory(stamp=t, t0=t, dt_knot=1.0, degree=3, ctrl=ctrl), t)
                put(keys.diag(n), _diag(t), t)
                put(keys.regions(n), _regions(t, p[i], p[1 - i]), t)
    put(keys.traj("a"), GARBAGE, 1.0)
    put(keys.prefix + "/custom/thing", b"\x01\x02\x03", 1.0)
    put(keys.events(), Event(stamp=2.0, kind="goal_reached", a="a"), 2.0)
    return out


def _diag(t):
    return Diag(
        stamp=t,
        feedback_ms=1.5,
        preparation_ms=2.0,
        solve_ms=0.7,
        latency_ms=2.5,
        qp_status=1,
        iterations=7,
        fallback="none",
        tracks=1,
        obstacles=1,
        dropped=0,
    )


def _regions(t, me, other, k_regions=4):
    """A 3 m range box, one obstacle row and one neighbour row facing ``other``."""
    rows, src = [], []
    for _ in range(k_regions):
        for ax, sgn in ((0, 1), (0, -1), (1, 1), (1, -1)):
            a = np.zeros(2)
            a[ax] = sgn
            rows.append([*a, sgn * me[ax] + 3.0])
            src.append(2)
        rows.append([0.0, 1.0, me[1] + 1.0])
        src.append(0)
        u = (other - me) / max(np.linalg.norm(other - me), 1e-9)
        rows.append([*u, float(u @ (me + other) / 2)])
        src.append(1)
    return Regions(
        stamp=t,
        region_t=t + 0.1 * np.arange(k_regions),
        region_counts=np.full(k_regions, 6, np.int32),
        region_ab=np.asarray(rows, np.float32),
        region_src=np.asarray(src, np.uint8),
    )


def write_run(path, keys, items, **kw):
    w = RunWriter(path, keys, **kw)
    for key, data, t in items:
        w.write(key, data, t)
    w.close()
    return w


@pytest.fixture
def keys():
    return Keys("unit")


def test_round_trip_keeps_raw_payloads_keys_and_times(tmp_path, keys):
    items = synthetic_run(keys, duration_s=1.0)
    path = tmp_path / "run.mcap"
    w = write_run(path, keys, items)
    run = RunFile(path)
    got = list(run.messages())
    assert run.complete and run.truncated is None
    assert [(m.topic, m.data, m.log_time_ns) for m in got] == items
    by_key = {m.key for m in got}
    assert {"world/map", "world/truth", "robot/a/traj", "custom/thing"} <= by_key
    for m in got:
        if m.data == GARBAGE or m.key == "custom/thing":
            assert m.publish_time_ns == m.log_time_ns
        else:
            assert m.publish_time_ns == round(m.decode().stamp * 1e9)
    assert {m.type_name for m in got if m.key == "custom/thing"} == {None}
    assert w.malformed == {"robot/a/traj": 1}
    stats = run.recorder_stats()
    assert stats["counts"] == w.counts
    assert sum(stats["counts"].values()) == len(items)
    assert stats["malformed"] == {"robot/a/traj": 1}
    meta = run.metadata()["drho"]
    assert meta["namespace"] == "unit"


def test_schemas_and_channels_in_the_summary(tmp_path, keys):
    path = tmp_path / "run.mcap"
    write_run(path, keys, synthetic_run(keys, duration_s=0.2))
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic: c for c in summary.channels.values()}
    assert all(c.message_encoding == "msgpack" for c in topics.values())
    assert topics[keys.prefix + "/custom/thing"].schema_id == 0
    truth_schema = summary.schemas[topics[keys.truth()].schema_id]
    assert truth_schema.name == "Truth" and truth_schema.encoding == "jsonschema"
    assert "goal" in json.loads(truth_schema.data)["properties"]
    # One schema per type, shared by every robot's channel of that type.
    odom_ids = {topics[keys.odom(n)].schema_id for n in "ab"}
    assert len(odom_ids) == 1
    assert len(summary.schemas) == len({c.schema_id for c in topics.values()} - {0})


def test_truncated_file_yields_a_prefix_at_every_cut(tmp_path, keys):
    items = synthetic_run(keys, duration_s=2.0)
    path = tmp_path / "run.mcap"
    write_run(path, keys, items, chunk_size=2048)
    blob = path.read_bytes()
    cut_path = tmp_path / "cut.mcap"
    lengths = []
    for frac in np.linspace(0.05, 0.98, 23):
        cut_path.write_bytes(blob[: int(len(blob) * frac)])
        run = RunFile(cut_path)
        got = [(m.topic, m.data, m.log_time_ns) for m in run.messages()]
        assert got == items[: len(got)]
        assert run.truncated is not None and not run.complete
        lengths.append(len(got))
    assert lengths == sorted(lengths)  # more file, never fewer messages
    assert lengths[-1] > lengths[0] > 0


def test_data_is_on_disk_while_the_writer_is_open(tmp_path, keys):
    items = synthetic_run(keys, duration_s=0.4)
    path = tmp_path / "live.mcap"
    w = RunWriter(path, keys, chunk_size=1 << 30, flush_interval_s=0.0)
    for key, data, t in items:
        w.write(key, data, t)
    w.tick()  # the interval has passed: the partial chunk goes to the OS
    run = RunFile(path)
    assert len(list(run.messages())) == len(items)
    assert not run.complete
    w.close()


def test_not_an_mcap(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello, this is not a recording")
    with pytest.raises(NotMcapError, match="not an MCAP"):
        check_mcap(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotMcapError, match="empty"):
        RunFile(empty)
    with pytest.raises(NotMcapError, match="cannot open"):
        RunFile(tmp_path / "missing.mcap")


def test_recover_rewrites_a_truncated_file(tmp_path, keys):
    items = synthetic_run(keys, duration_s=2.0)
    path = tmp_path / "run.mcap"
    write_run(path, keys, items, chunk_size=4096)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.6)])
    with cut.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - any failure
        make_reader(f).get_summary().statistics.message_count  # noqa: B018
    readable = [(m.topic, m.data) for m in RunFile(cut).messages()]
    out = tmp_path / "fixed.mcap"
    res = recover(cut, out)
    assert res.messages == len(readable) > 0
    assert res.truncated
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(readable)
        back = [(c.topic, bytes(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert back == readable
    fixed = RunFile(out)
    assert len(list(fixed.messages())) == len(readable) and fixed.complete
    assert fixed.metadata()["drho"]["namespace"] == "unit"
    with pytest.raises(NotMcapError):
        recover(tmp_path / "nope.mcap", tmp_path / "x.mcap")
