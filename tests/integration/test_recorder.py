"""The recorder as a real process (`python -m drho_world record`) fed by a test Zenoh session."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from collections import Counter

import pytest
from mcap.reader import make_reader

from drho_world.recording.mcap_io import RunFile, relative_key
from protocol import Keys
from tests.helpers import wait_for
from tests.unit.test_mcap_io import GARBAGE, synthetic_run

pytestmark = pytest.mark.integration


def _ready(session, keys: Keys) -> bool:
    replies = session.liveliness().get(keys.ready("recorder"), timeout=1.0)
    return any(r.ok is not None for r in replies)


def _on_disk(path) -> int:
    if not path.exists() or path.stat().st_size < 8:
        return 0
    return sum(1 for _ in RunFile(path).messages())


def _publish(session, items) -> None:
    import zenoh

    for key, data, _ in items:
        session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)


def _drho(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "drho_world", *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=cwd,
    )


def _start_recorder(procs, out, ns, port, *extra):
    return procs.start(
        "record",
        "--out",
        str(out),
        "--namespace",
        ns,
        "--connect",
        f"tcp/127.0.0.1:{port}",
        *extra,
        name="recorder",
    )


def test_sigterm_leaves_a_complete_file_with_every_channel(
    procs, port, ns, zsession_factory, tmp_path
):
    session = zsession_factory(listen_port=port)
    keys = Keys(ns)
    out = tmp_path / "run.mcap"
    proc = _start_recorder(procs, out, ns, port, "--flush-interval", "0.2")
    wait_for(lambda: _ready(session, keys), what="the recorder's ready token")
    items = synthetic_run(keys, duration_s=1.0)
    other = Keys(ns + "x")  # another namespace: must not be recorded
    _publish(session, [(other.truth(), items[1][1], 0)])
    _publish(session, items)
    wait_for(lambda: _on_disk(out) >= len(items), what="every message on disk")

    assert procs.stop(proc, signal.SIGTERM) == 0
    stdout, _ = procs.output(proc)
    assert f"{len(items)} messages" in stdout

    want = Counter(relative_key(k) for k, _, _ in items)
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == len(items)
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {k for k, _, _ in items}
        for topic, ch in topics.items():
            if relative_key(topic) == "custom/thing":
                assert ch.schema_id == 0
            else:
                assert summary.schemas[ch.schema_id].encoding == "jsonschema"
        got = Counter(relative_key(c.topic) for _, c, _ in reader.iter_messages())
    assert got == want
    # Payloads are stored exactly as sent, garbage included.
    recorded = {(m.topic, m.data) for m in RunFile(out).messages()}
    assert (keys.traj("a"), GARBAGE) in recorded
    stats = RunFile(out).recorder_stats()
    assert stats["counts"] == dict(want) and stats["malformed"] == {"robot/a/traj": 1}

    res = _drho("inspect", str(out), "--json", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    report = json.loads(res.stdout)
    assert report["messages"] == dict(sorted(want.items()))
    assert report["malformed_dropped"] == 1
    assert report["scenario"] == "synthetic-swap" and report["robots"] == 2
    assert report["plan"]["cycles"] == want["robot/a/diag"] + want["robot/b/diag"]
    table = _drho("inspect", str(out), cwd=tmp_path)
    assert table.returncode == 0 and "min clearance" in table.stdout


def test_sigkilled_recording_reads_back_after_recover(procs, port, ns, zsession_factory, tmp_path):
    session = zsession_factory(listen_port=port)
    keys = Keys(ns)
    out = tmp_path / "killed.mcap"
    chunk = 4096
    # A long flush interval: only full chunks reach the disk before the kill.
    proc = _start_recorder(
        procs, out, ns, port, "--chunk-size", str(chunk), "--flush-interval", "600"
    )
    wait_for(lambda: _ready(session, keys), what="the recorder's ready token")
    items = synthetic_run(keys, duration_s=2.0)
    _publish(session, items)
    wait_for(
        lambda: out.exists() and out.stat().st_size > 3 * chunk and _on_disk(out) > 0,
        what="several chunks on disk",
    )
    procs.stop(proc, signal.SIGKILL)

    partial = RunFile(out)
    readable = [(m.topic, m.data) for m in partial.messages()]
    assert not partial.complete and partial.truncated
    assert 0 < len(readable) <= len(items)
    with out.open("rb") as f, pytest.raises(Exception):  # noqa: B017 - no summary to read
        make_reader(f).get_summary().statistics  # noqa: B018

    fixed = tmp_path / "fixed.mcap"
    res = _drho("recover", str(out), str(fixed), cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    assert f"recovered {len(readable)} messages" in res.stdout
    with fixed.open("rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(readable)
        back = [(c.topic, bytes(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)]
    assert back == readable
    # More than one chunk's worth came back.
    assert sum(len(d) for _, d in readable) > chunk

    report = _drho("inspect", str(fixed), "--json", cwd=tmp_path)
    assert report.returncode == 0, report.stderr
    assert sum(json.loads(report.stdout)["messages"].values()) == len(readable)
    # The killed file itself is inspectable (with a warning), a non-MCAP is refused.
    direct = _drho("inspect", str(out), "--json", cwd=tmp_path)
    assert direct.returncode == 0 and "recover" in direct.stderr
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"definitely not an mcap file")
    bad = _drho("recover", str(junk), str(tmp_path / "x.mcap"), cwd=tmp_path)
    assert bad.returncode == 2 and "not an MCAP" in bad.stderr
    bad = _drho("inspect", str(junk), cwd=tmp_path)
    assert bad.returncode == 2 and "not an MCAP" in bad.stderr


def test_recorder_api_in_process(zsession_factory, port, ns, tmp_path):
    from drho_world.recording.recorder import Recorder

    pub = zsession_factory(listen_port=port)
    sub = zsession_factory(connect_port=port)
    keys = Keys(ns)
    rec = Recorder(sub, keys, str(tmp_path / "api.mcap"), flush_interval_s=0.1)
    rec.start()
    wait_for(lambda: _ready(pub, keys), what="the recorder's ready token")
    items = synthetic_run(keys, duration_s=0.3)
    _publish(pub, items)
    wait_for(lambda: sum(rec.counts.values()) >= len(items), what="every message counted")
    rec.close()
    rec.close()  # idempotent
    assert rec.counts == dict(Counter(relative_key(k) for k, _, _ in items))
    assert rec.malformed == {"robot/a/traj": 1} and rec.overflow == 0 and rec.error is None
    assert RunFile(tmp_path / "api.mcap").recorder_stats()["counts"] == rec.counts
    wait_for(lambda: not _ready(pub, keys), what="the ready token to go away")
