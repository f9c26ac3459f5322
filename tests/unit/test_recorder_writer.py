"""The recorder's own MCAP writer and its drain loop, without Zenoh: bounded memory, every message
of a flood written, a killed writer's file readable, the summary of a clean close."""

from __future__ import annotations

import io
import shutil
from collections import Counter

import pytest
import zenoh
from mcap.reader import make_reader

from drho_world.commands.recover import recover
from drho_world.recording.mcap_io import RunFile, relative_key
from drho_world.recording.mcap_writer import ChunkedWriter
from drho_world.recording.recorder import Recorder, RunWriter
from protocol import Keys, schemas
from protocol.messages import MESSAGE_TYPES
from tests.unit.test_mcap_io import synthetic_run


@pytest.fixture
def keys():
    return Keys("unitw")


def _flood(keys, n_rounds=40):
    """The synthetic run's payloads repeated, with fresh log times: a long run in little code."""
    base = synthetic_run(keys, duration_s=1.0)
    out, t = [], 1_700_000_000_000_000_000
    for _ in range(n_rounds):
        for key, data, _ in base:
            t += 100_000
            out.append((key, data, t))
    return out


def test_writer_holds_at_most_one_chunk(tmp_path, keys):
    items = _flood(keys)
    chunk = 16 * 1024
    w = RunWriter(tmp_path / "flood.mcap", keys, chunk_size=chunk)
    # A chunk is cut once it reaches chunk_size: it can exceed it by one message record and the
    # schema and channel records registered just before it.
    biggest_schema = max(len(schemas.json_schema_bytes(t)) for t in MESSAGE_TYPES)
    largest = max(len(k) + len(d) for k, d, _ in items) + biggest_schema + 256
    peak = 0
    for key, data, t in items:
        w.write(key, data, t)
        peak = max(peak, w._w.buffered_bytes)
        assert w._w.buffered_bytes < chunk + largest
    w.close()
    total = sum(len(d) for _, d, _ in items)
    assert total > 20 * chunk and peak > chunk // 2
    # Per chunk the writer keeps one index entry and nothing per message.
    with (tmp_path / "flood.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(items)
    assert summary.statistics.chunk_count == len(summary.chunk_indexes) > 20
    assert all(not ci.message_index_offsets for ci in summary.chunk_indexes)


def test_flood_round_trips_every_message_in_order(tmp_path, keys):
    items = _flood(keys, n_rounds=10)
    w = RunWriter(tmp_path / "rt.mcap", keys, chunk_size=8 * 1024)
    for item in items:
        w.write(*item)
    w.close()
    run = RunFile(tmp_path / "rt.mcap")
    back = [(m.topic, m.data, m.log_time_ns) for m in run.messages()]
    assert back == items and run.complete and run.truncated is None
    want = Counter(relative_key(k) for k, _, _ in items)
    assert run.recorder_stats()["counts"] == dict(want)
    with (tmp_path / "rt.mcap").open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        s = summary.statistics
        assert s.message_start_time == items[0][2] and s.message_end_time == items[-1][2]
        assert sum(s.channel_message_counts.values()) == len(items)
        assert {c.topic for c in summary.channels.values()} == {k for k, _, _ in items}
        # The library's indexed reader agrees with the sequential one.
        assert [bytes(m.data) for _, _, m in reader.iter_messages(log_time_order=False)] == [
            d for _, d, _ in items
        ]


def test_a_killed_writer_leaves_every_flushed_chunk_readable(tmp_path, keys):
    items = _flood(keys, n_rounds=8)
    path = tmp_path / "live.mcap"
    w = RunWriter(path, keys, chunk_size=4096, flush_interval_s=600)
    half = len(items) // 2
    for item in items[:half]:
        w.write(*item)
    killed = tmp_path / "killed.mcap"
    shutil.copy(path, killed)  # what a SIGKILL leaves: the chunks cut so far, no summary
    run = RunFile(killed)
    back = [(m.topic, m.data) for m in run.messages()]
    assert not run.complete and run.truncated
    assert 0 < len(back) <= half and back == [(k, d) for k, d, _ in items[: len(back)]]
    assert half - len(back) < 4096 // 20  # at most the open chunk is lost
    assert run.recorder_stats() is None
    res = recover(killed, tmp_path / "fixed.mcap")
    assert res.messages == len(back) and res.orphans == 0
    w.close()


def test_empty_and_channel_only_files_are_valid(tmp_path, keys):
    w = RunWriter(tmp_path / "empty.mcap", keys)
    w.close()
    run = RunFile(tmp_path / "empty.mcap")
    assert list(run.messages()) == [] and run.complete
    assert run.recorder_stats()["counts"] == {}

    buf = io.BytesIO()
    cw = ChunkedWriter(buf)
    cw.start(library="t")
    cw.register_schema("Clock", "jsonschema", b"{}")
    cw.register_channel("drho/x/clock", "msgpack", 1)
    cw.finish()
    buf.seek(0)
    summary = make_reader(buf).get_summary()
    assert summary.statistics.message_count == 0 and len(summary.channels) == 1


class _Sample:
    def __init__(self, key, data):
        self.kind = zenoh.SampleKind.PUT
        self.key_expr = key
        self.payload = self

        def to_bytes():
            return data

        self.to_bytes = to_bytes


class _Handler:
    """Zenoh's FIFO channel as the recorder sees it: try_recv, ZError once closed and empty."""

    def __init__(self):
        self.items: list = []
        self.closed = False

    def try_recv(self):
        if self.items:
            return self.items.pop(0)
        if self.closed:
            raise zenoh.ZError("channel is empty and closed")
        return None


class _Handle:
    def __init__(self, on_undeclare=None):
        self.on_undeclare = on_undeclare
        self.handler = None

    def undeclare(self):
        if self.on_undeclare:
            self.on_undeclare()


class _Session:
    def __init__(self):
        self.handler = _Handler()

    def declare_subscriber(self, key_expr, channel):
        sub = _Handle(lambda: setattr(self.handler, "closed", True))
        sub.handler = self.handler
        return sub

    def liveliness(self):
        return self

    def declare_token(self, key):
        return _Handle()


def test_recorder_writes_every_message_of_a_flood_queued_before_close(tmp_path, keys):
    session = _Session()
    items = _flood(keys, n_rounds=20)
    # A backlog far smaller than the flood: the rest waits in Zenoh's channel, nothing is dropped.
    rec = Recorder(session, keys, str(tmp_path / "fake.mcap"), queue_size=50)
    rec.start()
    session.handler.items.extend(_Sample(k, d) for k, d, _ in items)
    rec.close()  # undeclares, then writes everything still queued
    assert rec.error is None and rec.overflow == 0
    want = dict(Counter(relative_key(k) for k, _, _ in items))
    assert rec.counts == want
    assert rec.malformed == {"robot/a/traj": sum(1 for k, d, _ in items if d.startswith(b"\x93"))}
    run = RunFile(tmp_path / "fake.mcap")
    assert [(m.topic, m.data) for m in run.messages()] == [(k, d) for k, d, _ in items]
    assert run.recorder_stats()["counts"] == want


def test_checks_agree_on_stamps_and_differ_only_on_field_defects(tmp_path, keys):
    import msgpack
    import numpy as np

    from protocol import encode
    from protocol.messages import Odom

    items = _flood(keys, n_rounds=2)
    odom = Odom(stamp=1.5, p=np.zeros(2), v=np.zeros(2), a=np.zeros(2), yaw=0.0, yaw_rate=0.0)
    raw = msgpack.unpackb(encode(odom))
    raw["p"] = np.array([np.nan, 0.0]).tobytes()  # a defect only a field check sees
    nan_odom = msgpack.packb(raw, use_bin_type=True)
    no_ver = msgpack.packb({"stamp": 2.0}, use_bin_type=True)
    extra = [
        (keys.odom("a"), nan_odom, items[-1][2] + 1),
        (keys.odom("a"), no_ver, items[-1][2] + 2),
    ]
    runs = {}
    for check in ("full", "envelope"):
        w = RunWriter(tmp_path / f"{check}.mcap", keys, check=check)
        for item in items + extra:
            w.write(*item)
        w.close()
        runs[check] = (w.malformed, [m.publish_time_ns for m in RunFile(w.path).messages()])
    n_garbage = sum(1 for _, d, _ in items if d.startswith(b"\x93"))
    assert runs["full"][0] == {"robot/a/traj": n_garbage, "robot/a/odom": 2}
    assert runs["envelope"][0] == {"robot/a/traj": n_garbage, "robot/a/odom": 1}
    full_t, env_t = runs["full"][1], runs["envelope"][1]
    assert full_t[:-2] == env_t[:-2] and env_t[-2] == 1_500_000_000
    with pytest.raises(Exception, match="check"):
        RunWriter(tmp_path / "x.mcap", keys, check="none")
