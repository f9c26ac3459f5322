"""A fleet seen in Foxglove: the live view over a real WebSocket client, the export decoded with
its own schemas against `drho-world inspect`, and a broken recording refused cleanly."""

from __future__ import annotations

import asyncio
import json
import math
import struct
import subprocess
import sys
import time
from base64 import b64decode

import numpy as np
import pytest
from mcap.reader import make_reader

from drho_world.recording.mcap_io import RunFile
from protocol import Clock, Debug, Keys, decode
from tests.helpers import Procs, free_port, wait_for
from tests.unit.test_foxglove_scene import decode_with_schema

pytestmark = pytest.mark.integration

SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30's server speaks
OP_MESSAGE, OP_TIME = 0x01, 0x02
SCENARIO = "empty-swap-2"
DEBUG_TOPICS = ("/fleet/local_map", "/fleet/predictions")
SCENE_TOPICS = {
    "/world/obstacles": "foxglove.SceneUpdate",
    "/fleet/robots": "foxglove.SceneUpdate",
    "/fleet/plans": "foxglove.SceneUpdate",
    "/fleet/goals": "foxglove.SceneUpdate",
    "/fleet/regions": "foxglove.SceneUpdate",
    "/fleet/local_map": "foxglove.SceneUpdate",
    "/fleet/predictions": "foxglove.SceneUpdate",
    "/tf": "foxglove.FrameTransforms",
    "/robot/a/scan": "foxglove.LaserScan",
    "/robot/b/scan": "foxglove.LaserScan",
    "/robot/a/motion": "drho.RobotMotion",
    "/robot/a/planner": "drho.PlannerCycle",
}


async def _listen(port: int, seconds: float, deadline_s: float = 60.0) -> dict:
    """Connect (retrying until the server is up), subscribe to every channel once the scene's
    are advertised, and collect for ``seconds``: channels, decoded messages, server times."""
    import websockets

    t_end = time.monotonic() + deadline_s
    while True:
        try:
            ws = await websockets.connect(
                f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None
            )
            break
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.2)
    channels: dict[int, dict] = {}
    subs: dict[int, int] = {}
    got: dict[str, list] = {}
    times: list[int] = []
    async with ws:
        info = json.loads(await ws.recv())
        assert info["op"] == "serverInfo" and "time" in info["capabilities"]
        listen_until = None
        while True:
            now = time.monotonic()
            if listen_until is not None and now > listen_until:
                break
            if now > t_end:
                pytest.fail(f"the view never advertised {set(SCENE_TOPICS)}; got {channels}")
            try:
                frame = await asyncio.wait_for(ws.recv(), 1.0)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    new = []
                    for ch in msg["channels"]:
                        channels[ch["id"]] = ch
                        sid = len(subs) + 1
                        subs[sid] = ch["id"]
                        new.append({"id": sid, "channelId": ch["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                topics = {c["topic"] for c in channels.values()}
                if listen_until is None and set(SCENE_TOPICS) <= topics:
                    listen_until = time.monotonic() + seconds
                continue
            if frame[0] == OP_TIME:
                times.append(struct.unpack_from("<Q", frame, 1)[0])
            elif frame[0] == OP_MESSAGE:
                sid, log_ns = struct.unpack_from("<IQ", frame, 1)
                ch = channels[subs[sid]]
                got.setdefault(ch["topic"], []).append((log_ns, bytes(frame[13:])))
    return {"channels": {c["topic"]: c for c in channels.values()}, "got": got, "times": times}


def _decode(ch: dict, data: bytes) -> dict:
    schema = b64decode(ch["schema"]) if ch["schemaEncoding"] == "protobuf" else ch["schema"]
    return decode_with_schema(ch["schemaName"], ch["schemaEncoding"], schema, data)


def _truth_by_stamp(path) -> dict[int, object]:
    out = {}
    for m in RunFile(path).messages(keys={"world/truth"}):
        t = m.decode()
        out[round(t.stamp * 1e9)] = t
    return out


def _robot_positions(update: dict) -> dict[str, tuple]:
    out = {}
    for e in update.get("entities", []):
        meta = {kv["key"]: kv["value"] for kv in e.get("metadata", [])}
        if meta.get("kind") != "robot":
            continue
        body = (e.get("cubes") or e.get("cylinders") or e.get("spheres"))[0]
        pos = body["pose"]["position"]
        out[meta["robot"]] = (pos.get("x", 0.0), pos.get("y", 0.0))
    return out


@pytest.fixture(scope="module")
def fleet(tmp_path_factory):
    """One small lockstep fleet with the live view, a WebSocket client listening to it for a
    few seconds, then the finished recording."""
    tmp = tmp_path_factory.mktemp("foxglove")
    procs = Procs(tmp)
    view_port = free_port()
    record = tmp / "run.mcap"
    ns = "t" + str(view_port)
    launch = procs.start(
        "launch",
        SCENARIO,
        "--record",
        str(record),
        "--namespace",
        ns,
        "--foxglove",
        str(view_port),
        "--quiet",
        name="launch",
    )
    try:
        live = asyncio.run(_listen(view_port, seconds=3.0))
        rc = launch.wait(120)
        out, err = procs.output(launch)
    finally:
        procs.kill_all()
    assert rc == 0, out + err
    return {"live": live, "record": record, "stdout": out, "stderr": err, "tmp": tmp}


def test_live_channels_carry_foxglove_schemas(fleet):
    channels = fleet["live"]["channels"]
    for topic, schema in SCENE_TOPICS.items():
        ch = channels[topic]
        assert ch["schemaName"] == schema, topic
        if schema.startswith("foxglove."):
            assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf"
            assert len(b64decode(ch["schema"])) > 100  # a FileDescriptorSet, not a stub
        else:
            assert ch["encoding"] == "json" and json.loads(ch["schema"])["title"] == schema


def test_live_robots_are_where_the_world_truth_has_them(fleet):
    live = fleet["live"]
    truth = _truth_by_stamp(fleet["record"])
    robots = live["got"]["/fleet/robots"]
    assert len(robots) >= 10
    compared = 0
    for log_ns, data in robots:
        pos = _robot_positions(_decode(live["channels"]["/fleet/robots"], data))
        t = truth[log_ns]  # stamped with the truth sample it was made from
        assert set(pos) == set(t.names) == {"a", "b"}
        for j, name in enumerate(t.names):
            assert pos[name] == pytest.approx(tuple(t.p[j]), abs=1e-9)
        compared += 1
    assert compared == len(robots)
    # The scan of each robot is in its own frame, which /tf places where truth has it.
    ch = live["channels"]["/tf"]
    log_ns, data = live["got"]["/tf"][-1]
    tf = {x["child_frame_id"]: x for x in _decode(ch, data)["transforms"]}
    t = truth[log_ns]
    for j, name in enumerate(t.names):
        tr = tf[f"robot/{name}"]["translation"]
        assert (tr.get("x", 0.0), tr.get("y", 0.0)) == pytest.approx(tuple(t.p[j]), abs=1e-9)
    scan = _decode(live["channels"]["/robot/a/scan"], live["got"]["/robot/a/scan"][-1][1])
    assert scan["frame_id"] == "robot/a" and len(scan["ranges"]) == 360


def _entities(live: dict, topic: str, eid: str) -> list[dict]:
    out = []
    for _, data in live["got"].get(topic, []):
        out += [
            e for e in _decode(live["channels"][topic], data).get("entities", []) if e["id"] == eid
        ]
    return out


def test_live_scene_has_the_picked_robots_local_map_and_predictions(fleet):
    """The client subscribes to every channel, the local map and predictions ones too: the view
    declares robot a's debug token (a is the map's first robot, picked by default), a's agent
    sends Debug, and the scene draws a's predictions of b (a line and a disc of b's radius)."""
    live = fleet["live"]
    maps = _entities(live, "/fleet/local_map", "local_map/a")
    preds = [e for e in _entities(live, "/fleet/predictions", "predictions/a") if e.get("lines")]
    assert maps and preds, sorted(live["got"])
    assert not _entities(live, "/fleet/predictions", "predictions/b")
    last = preds[-1]
    assert len(last["lines"]) == len(last["cylinders"]) == 1  # one neighbour: b
    assert last["cylinders"][0]["size"]["x"] == pytest.approx(2 * 0.2, abs=0.1)
    # Debug went out for a alone, and at most 5 Hz of sim time.
    stamps = [m.decode().stamp for m in RunFile(fleet["record"]).messages(keys={"robot/a/debug"})]
    assert stamps and not list(RunFile(fleet["record"]).messages(keys={"robot/b/debug"}))
    assert min(np.diff(stamps), default=1.0) >= 0.2 - 1e-6


def test_an_agent_sends_debug_only_while_its_token_is_declared(procs, tmp_path, ns, port):
    """A lockstep empty-swap-2 at half real time and a session of the test's own: no Debug
    while nobody declares robot a's debug token; Debug at most 5 Hz of sim time while it is
    declared, with b's predicted centres over the horizon; none once it is undeclared."""
    from tests.helpers import zenoh_test_session

    keys = Keys(ns)
    proc = procs.start(
        "launch", SCENARIO, "--lockstep", "--rtf", "0.5", "--quiet", "--namespace", ns,
        "--record", str(tmp_path / "run.mcap"), "--port", str(port), name="launch",
    )  # fmt: skip
    s = zenoh_test_session(connect_port=port)
    try:
        clock = {"t": 0.0}
        got: list = []
        s.declare_subscriber(
            keys.clock(), lambda m: clock.update(t=decode(Clock, m.payload.to_bytes()).stamp)
        )
        s.declare_subscriber(
            f"{keys.prefix}/robot/*/debug",
            lambda m: got.append((str(m.key_expr), decode(Debug, m.payload.to_bytes()))),
        )
        wait_for(lambda: proc.poll() is None and clock["t"] > 0.5, 120, what="the run to start")
        time.sleep(1.0)
        assert got == []  # nobody watching: no Debug
        token = s.liveliness().declare_token(keys.debug_token("a", "test"))
        wait_for(lambda: len(got) >= 4, 30, what="Debug while the token is declared")
        token.undeclare()
        time.sleep(0.5)  # what was on its way
        n = len(got)
        t_off = clock["t"]
        time.sleep(1.5)
        assert len(got) == n and clock["t"] > t_off + 0.3  # the run went on without Debug
    finally:
        s.close()
        procs.stop(proc)
    assert {k for k, _ in got} == {keys.debug("a")}
    stamps = np.array([d.stamp for _, d in got])
    assert np.all(np.diff(stamps) >= 0.2 - 1e-6)
    for _, d in got:
        pred = d.predictions()
        assert pred.shape[0] == 1 and pred.shape[1] >= 2  # b over the horizon
        assert d.pred_t[0] >= d.stamp - 1e-9 and d.pred_r[0] == pytest.approx(0.2, abs=0.1)


def test_live_server_time_is_sim_time(fleet):
    times = fleet["live"]["times"]
    assert len(times) >= 10
    assert all(b >= a for a, b in zip(times, times[1:], strict=False))
    duration_ns = max(_truth_by_stamp(fleet["record"]))
    assert 0 < times[-1] <= duration_ns  # sim time, not wall time (which is ~1.7e18 ns)


def test_launch_lists_the_view_in_its_cpu_table(fleet):
    table = fleet["stdout"][fleet["stdout"].index("processes (sim") :]
    assert any(line.split()[:2] == ["view", "view"] for line in table.splitlines())


def _drho(*args, cwd) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "drho_world", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=cwd,
    )


def test_export_decodes_with_its_schemas_and_matches_inspect(fleet):
    tmp, record = fleet["tmp"], fleet["record"]
    out = tmp / "fox.mcap"
    res = _drho("export", str(record), str(out), "--robot", "b", cwd=tmp)
    assert res.returncode == 0, res.stderr
    report = json.loads(_drho("inspect", str(record), "--json", cwd=tmp).stdout)
    truth = _truth_by_stamp(record)

    robots_seen: set[str] = set()
    clearance = math.inf
    goals_logged = set()
    positions_checked = 0
    regions_drawn = 0
    with out.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
        for topic, schema in SCENE_TOPICS.items():
            if topic not in DEBUG_TOPICS:  # a's Debug is in the file, but b is drawn
                assert topics[topic] == schema
        assert topics["/events"] == "foxglove.Log"
        for schema, ch, m in reader.iter_messages():
            msg = decode_with_schema(schema.name, schema.encoding, schema.data, m.data)
            if ch.topic == "/fleet/robots":
                pos = _robot_positions(msg)
                robots_seen |= set(pos)
                t = truth[m.log_time]
                for j, name in enumerate(t.names):
                    assert pos[name] == pytest.approx(tuple(t.p[j]), abs=1e-9)
                positions_checked += 1
            elif ch.topic.endswith("/motion"):
                for k in ("clearance_robot_m", "clearance_obstacle_m"):
                    if msg[k] is not None:
                        clearance = min(clearance, msg[k])
            elif ch.topic == "/events" and msg["message"].startswith("goal reached: "):
                goals_logged.add(msg["message"].split(": ", 1)[1])
            elif ch.topic == "/fleet/regions":
                for e in msg.get("entities", []):
                    assert e["id"] == "regions/b"
                    regions_drawn += bool(e.get("lines"))
    assert len(robots_seen) == report["robots"] == 2
    assert positions_checked == len(truth)  # every truth sample, no throttling
    assert clearance == pytest.approx(report["min_clearance_m"], abs=1e-6)
    assert len(goals_logged) == report["reached"]
    assert regions_drawn > 0  # from robot/b/regions


def test_a_truncated_or_foreign_recording_is_refused_in_one_line(fleet):
    tmp, record = fleet["tmp"], fleet["record"]
    data = record.read_bytes()
    cut = tmp / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    res = _drho("export", str(cut), str(tmp / "cut-fox.mcap"), cwd=tmp)
    assert res.returncode == 1
    assert "Traceback" not in res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert "incomplete" in line and "drho-world recover" in line
    junk = tmp / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    res = _drho("export", str(junk), str(tmp / "junk-fox.mcap"), cwd=tmp)
    assert res.returncode == 2 and "Traceback" not in res.stderr
    (line,) = res.stderr.strip().splitlines()
    assert "not an MCAP file" in line
    assert not (tmp / "junk-fox.mcap").exists()
    np.testing.assert_equal(record.read_bytes()[:8], data[:8])  # the input is left alone


def test_launch_refuses_a_foxglove_port_in_use(tmp_path):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        res = _drho(
            "launch",
            SCENARIO,
            "--record",
            str(tmp_path / "r.mcap"),
            "--foxglove",
            str(taken),
            cwd=tmp_path,
        )
    assert res.returncode == 2
    assert f"--foxglove: port {taken} is already in use" in res.stdout + res.stderr
    assert not (tmp_path / "r.mcap").exists()  # nothing was started
