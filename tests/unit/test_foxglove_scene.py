"""drho messages -> Foxglove messages (drho_world.foxglove.scene), decoded with their schemas."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.json_format import MessageToDict

from drho_world.foxglove import series
from drho_world.foxglove.scene import (
    TOPIC_EVENTS,
    TOPIC_GOALS,
    TOPIC_LOCAL_MAP,
    TOPIC_OBSTACLES,
    TOPIC_PLANS,
    TOPIC_PREDICTIONS,
    TOPIC_REGIONS,
    TOPIC_ROBOTS,
    TOPIC_TF,
    SceneBuilder,
    motion_topic,
    planner_topic,
    scan_topic,
)
from protocol.messages import (
    Debug,
    Diag,
    Event,
    GoalAck,
    Map,
    Obstacle,
    Regions,
    RobotInfo,
    Scan,
    Trajectory,
    Truth,
    Waypoint,
)
from protocol.models import MODELS
from protocol.trajectory import evaluate

_CLASSES: dict[tuple[str, bytes], type] = {}


def protobuf_class(name: str, schema: bytes):
    """The message class of a protobuf schema as Foxglove advertises it (a FileDescriptorSet)."""
    key = (name, bytes(schema))
    if key not in _CLASSES:
        fds = descriptor_pb2.FileDescriptorSet.FromString(bytes(schema))
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        _CLASSES[key] = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    return _CLASSES[key]


def decode_with_schema(name: str, encoding: str, schema: bytes, data: bytes) -> dict:
    """A Foxglove message as a dict, decoded only from its channel's schema."""
    if encoding == "protobuf":
        msg = protobuf_class(name, schema).FromString(bytes(data))
        return MessageToDict(msg, preserving_proto_field_name=True)
    assert encoding == "jsonschema", encoding
    return json.loads(bytes(data))


def decoded(out) -> dict:
    """An ``Out`` record as its subscribers would decode it."""
    if isinstance(out.msg, dict):
        return json.loads(json.dumps(out.msg))
    s = type(out.msg).get_schema()
    return decode_with_schema(s.name, s.encoding, s.data, out.msg.encode())


def by_topic(outs) -> dict[str, list[dict]]:
    got: dict[str, list[dict]] = {}
    for o in outs:
        got.setdefault(o.topic, []).append(decoded(o))
    return got


NAMES = ("b1", "f1", "d1")
MODEL_OF = {"b1": "burger", "f1": "firefly", "d1": "disc"}


def a_map(stamp=0.0) -> Map:
    return Map(
        stamp=stamp,
        scenario="unit",
        obstacles=(
            Obstacle(kind="circle", c=np.array([2.0, 2.0]), r=0.5),
            Obstacle(kind="box", c=np.array([-2.0, 0.0]), half=np.array([1.0, 0.3]), yaw=0.3),
            Obstacle(kind="polygon", pts=np.array([[0.0, 3.0], [1.0, 3.0], [0.5, 4.0]])),
            Obstacle(kind="circle", c=np.array([9.0, 9.0])),  # incomplete: no radius
        ),
        robots=tuple(
            RobotInfo(
                name=n,
                model=MODEL_OF[n],
                radius=MODELS[MODEL_OF[n]].radius_m,
                goal_tol=0.1,
                v_max=1.0,
                start=np.zeros(2),
            )
            for n in NAMES
        ),
    )


def a_truth(t: float, p=None) -> Truth:
    p = np.array([[0.0, 0.0], [1.5, 0.0], [0.0, -1.5]]) if p is None else p
    return Truth(
        stamp=t,
        names=NAMES,
        p=p,
        v=np.array([[0.3, 0.4], [0.0, 0.0], [1.0, 0.0]]),
        yaw=np.array([math.pi / 2, 0.0, 0.0]),
        goal=np.array([[3.0, 3.0], [-3.0, 0.0], [0.0, 3.0]]),
        reached=np.array([0, 0, 1], np.uint8),
    )


def a_diag(t: float, fallback: str = "none") -> Diag:
    return Diag(
        stamp=t,
        feedback_ms=1.5,
        preparation_ms=2.0,
        solve_ms=0.7,
        latency_ms=2.5,
        qp_status=1,
        iterations=7,
        fallback=fallback,
        tracks=1,
        obstacles=1,
        dropped=0,
    )


def some_regions(t: float, k: int = 3) -> Regions:
    rows = []
    for _ in range(k):  # the unit square around (0, 0) scaled by 1 m
        rows += [[1, 0, 1.0], [-1, 0, 1.0], [0, 1, 1.0], [0, -1, 1.0]]
    return Regions(
        stamp=t,
        region_t=t + 0.1 * np.arange(k),
        region_counts=np.full(k, 4, np.int32),
        region_ab=np.asarray(rows, np.float32),
        region_src=np.full(4 * k, 2, np.uint8),
    )


def a_debug(t: float, k: int = 5) -> Debug:
    """Two map shapes and two neighbours predicted at ``k`` times, moving along +x."""
    times = t + 0.1 * np.arange(k)
    starts = np.array([[1.5, 0.0], [0.0, -1.5]])
    pred = starts[:, None, :] + np.stack([times - t, np.zeros(k)], axis=1)[None, :, :]
    return Debug(
        stamp=t,
        cycle=7,
        obstacles=(
            Obstacle(kind="circle", c=np.array([2.0, 2.0]), r=0.4),
            Obstacle(kind="box", c=np.array([-2.0, 1.0]), half=np.array([0.5, 0.2]), yaw=0.3),
        ),
        pred_t=times,
        pred_p=pred.reshape(-1, 2),
        pred_r=np.array([0.2, 0.3]),
    )


@pytest.fixture
def builder():
    b = SceneBuilder(scene_period_s=0.05)
    b.add("world/map", a_map())
    return b


def _entity(update: dict, eid: str) -> dict:
    return next(e for e in update.get("entities", []) if e["id"] == eid)


def test_map_gives_obstacles_by_shape_and_counts_incomplete_ones():
    b = SceneBuilder()
    outs = b.add("world/map", a_map())
    (update,) = by_topic(outs)[TOPIC_OBSTACLES]
    assert update["deletions"][0]["type"] == "ALL"  # a new map replaces the old one
    ents = {e["id"]: e for e in update["entities"]}
    assert set(ents) == {"obstacle/0", "obstacle/1", "obstacle/2"}
    assert all(e["frame_id"] == "world" for e in ents.values())
    cyl = ents["obstacle/0"]["cylinders"][0]
    assert cyl["size"]["x"] == pytest.approx(1.0) and cyl["pose"]["position"]["x"] == 2.0
    cube = ents["obstacle/1"]["cubes"][0]
    assert cube["size"]["x"] == pytest.approx(2.0) and cube["size"]["y"] == pytest.approx(0.6)
    assert cube["pose"]["orientation"]["z"] == pytest.approx(math.sin(0.15))
    assert len(ents["obstacle/2"]["triangles"][0]["points"]) == 3  # one triangle of the fan
    assert b.rejected["map: incomplete obstacle"] == 1
    assert b.region_robot == "b1"  # the map's first robot by default


def test_truth_puts_each_robot_where_truth_has_it(builder):
    got = by_topic(builder.add("world/truth", a_truth(0.0)))
    (robots,) = got[TOPIC_ROBOTS]
    truth = a_truth(0.0)
    for j, name in enumerate(NAMES):
        e = _entity(robots, f"robot/{name}")
        body = (e.get("cubes") or e.get("cylinders") or e.get("spheres"))[0]
        pos = body["pose"]["position"]
        assert (pos.get("x", 0.0), pos.get("y", 0.0)) == pytest.approx(tuple(truth.p[j]))
        assert {"key": "robot", "value": name} in e["metadata"]
        assert e["texts"][0]["text"] == name
    # Footprints by model: burger a box of its size, firefly a cylinder, disc a sphere.
    burger = _entity(robots, "robot/b1")["cubes"][0]["size"]
    assert (burger["x"], burger["y"]) == pytest.approx(MODELS["burger"].size[:2])
    assert _entity(robots, "robot/f1")["cylinders"][0]["size"]["x"] == pytest.approx(0.6)
    assert _entity(robots, "robot/d1")["spheres"][0]["size"]["x"] == pytest.approx(0.4)
    (tf,) = got[TOPIC_TF]
    frames = {x["child_frame_id"]: x for x in tf["transforms"]}
    assert set(frames) == {f"robot/{n}" for n in NAMES}
    assert frames["robot/b1"]["parent_frame_id"] == "world"
    assert frames["robot/b1"]["rotation"]["z"] == pytest.approx(math.sqrt(0.5))
    assert frames["robot/f1"]["translation"]["x"] == pytest.approx(1.5)


def test_motion_series_speed_and_clearances(builder):
    got = by_topic(builder.add("world/truth", a_truth(0.0)))
    (m,) = got[motion_topic("b1")]
    assert m["speed_mps"] == pytest.approx(0.5)
    r = {n: MODELS[MODEL_OF[n]].radius_m for n in NAMES}
    assert m["clearance_robot_m"] == pytest.approx(1.5 - r["b1"] - r["f1"])
    # Nearest obstacle of b1 at the origin: the box's near face, rotated by 0.3 rad.
    assert m["clearance_obstacle_m"] < 1.0
    assert got[motion_topic("d1")][0]["reached"] is True


def test_clearances_without_obstacles_or_neighbours_are_null():
    b = SceneBuilder()
    b.add(
        "world/map",
        Map(stamp=0.0, scenario="u", obstacles=(), robots=(a_map().robots[0],)),
    )
    t = Truth(
        stamp=0.0,
        names=("b1",),
        p=np.zeros((1, 2)),
        v=np.zeros((1, 2)),
        yaw=np.zeros(1),
        goal=np.ones((1, 2)),
        reached=np.zeros(1, np.uint8),
    )
    (m,) = by_topic(b.add("world/truth", t))[motion_topic("b1")]
    assert m["clearance_robot_m"] is None and m["clearance_obstacle_m"] is None


def test_clearances_match_a_direct_computation():
    p = np.array([[0.0, 0.0], [3.0, 4.0]])
    ob = Obstacle(kind="circle", c=np.array([0.0, 2.0]), r=0.5)
    to_robot, to_ob = series.clearances(p, np.array([0.2, 0.3]), series.obstacle_shapes([ob]))
    assert to_robot == pytest.approx([4.5, 4.5])
    assert to_ob == pytest.approx([2.0 - 0.5 - 0.2, math.hypot(3, 2) - 0.5 - 0.3])


def test_scene_updates_are_throttled_to_the_scene_period(builder):
    ticks = [t for t in np.arange(0.0, 0.2, 0.02) if builder.add("world/truth", a_truth(t))]
    assert ticks == pytest.approx([0.0, 0.06, 0.12, 0.18])
    every = SceneBuilder(scene_period_s=0.0)
    assert all(every.add("world/truth", a_truth(t)) for t in np.arange(0.0, 0.2, 0.02))


def test_a_plan_is_drawn_on_the_next_tick_along_the_spline(builder):
    ctrl = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 1.0], [3.0, 1.0], [4.0, 2.0]])
    traj = Trajectory(stamp=0.0, t0=0.0, dt_knot=0.5, degree=3, ctrl=ctrl)
    assert builder.add("robot/b1/traj", traj) == []
    (plans,) = by_topic(builder.add("world/truth", a_truth(0.0)))[TOPIC_PLANS]
    pts = _entity(plans, "plan/b1")["lines"][0]["points"]
    xy = np.array([[q.get("x", 0.0), q.get("y", 0.0)] for q in pts])
    assert xy[0] == pytest.approx(evaluate(traj, 0.0))
    assert xy[-1] == pytest.approx(evaluate(traj, traj.t_end))
    # No new plan: no plan update at the next tick.
    assert TOPIC_PLANS not in by_topic(builder.add("world/truth", a_truth(0.1)))


def test_scan_in_the_robot_frame_without_returns_as_nan(builder):
    ranges = np.array([1.0, np.inf, 2.0, 3.0], np.float32)
    s = Scan(
        stamp=1.25,
        dt=0.001,
        angle_min=-math.pi,
        angle_inc=math.pi / 2,
        range_min=0.1,
        range_max=5.0,
        ranges=ranges,
    )
    (out,) = builder.add("robot/d1/scan", s)
    assert out.topic == scan_topic("d1") and out.log_time_ns == 1_250_000_000
    d = decoded(out)
    assert d["frame_id"] == "robot/d1"
    assert d["start_angle"] == pytest.approx(-math.pi)
    assert d["end_angle"] == pytest.approx(math.pi / 2)
    assert d["ranges"][0] == 1.0 and d["ranges"][1] == "NaN" and len(d["ranges"]) == 4
    assert d["timestamp"] == "1970-01-01T00:00:01.250Z"


def test_diag_gives_planner_series_and_counts_fallbacks(builder):
    builder.add("robot/f1/diag", a_diag(0.0, "brake"))
    builder.add("robot/f1/diag", a_diag(0.04, "yield"))
    (out,) = builder.add("robot/f1/diag", a_diag(0.08, "previous"))
    assert out.topic == planner_topic("f1")
    d = decoded(out)
    assert d["fallbacks"] == 2 and d["fallback"] == "previous"  # yield is no fallback
    assert d["latency_ms"] == 2.5 and d["solve_ms"] == 0.7
    assert out.schema["title"] == "drho.PlannerCycle"


def test_regions_only_for_the_picked_robot_and_switchable(builder):
    builder.add("robot/f1/regions", some_regions(0.0))
    builder.add("robot/b1/diag", a_diag(0.0))  # the diag carries no regions
    assert TOPIC_REGIONS not in by_topic(builder.add("world/truth", a_truth(0.0)))
    builder.add("robot/b1/regions", some_regions(0.04))
    (regions,) = by_topic(builder.add("world/truth", a_truth(0.06)))[TOPIC_REGIONS]
    lines = _entity(regions, "regions/b1")["lines"]
    assert len(lines) == 3
    xy = np.array([[q.get("x", 0.0), q.get("y", 0.0)] for q in lines[0]["points"]])
    assert np.abs(xy).max() == pytest.approx(1.0)  # the square |x|, |y| <= 1
    builder.set_region_robot("f1")
    (cleared,) = by_topic(builder.add("world/truth", a_truth(0.12)))[TOPIC_REGIONS]
    assert cleared["deletions"][0]["type"] == "ALL" and not cleared.get("entities")
    builder.add("robot/f1/regions", some_regions(0.16))
    (regions,) = by_topic(builder.add("world/truth", a_truth(0.18)))[TOPIC_REGIONS]
    assert _entity(regions, "regions/f1")


def test_region_arrays_that_disagree_are_rejected(builder):
    d = some_regions(0.0)
    d.region_counts = np.array([4, 4], np.int32)  # 8 rows claimed, 12 given
    builder.add("robot/b1/regions", d)
    (regions,) = by_topic(builder.add("world/truth", a_truth(0.0)))[TOPIC_REGIONS]
    assert not regions.get("entities")
    assert builder.rejected["regions: region arrays disagree"] == 1


def _xy(points) -> np.ndarray:
    return np.array([[q.get("x", 0.0), q.get("y", 0.0)] for q in points])


def test_local_map_and_predictions_of_the_picked_robot(builder):
    builder.add("robot/f1/debug", a_debug(0.0))  # not the picked robot (b1): ignored
    outs = by_topic(builder.add("world/truth", a_truth(0.0)))
    assert TOPIC_LOCAL_MAP not in outs and TOPIC_PREDICTIONS not in outs
    builder.add("robot/b1/debug", a_debug(0.04))
    outs = by_topic(builder.add("world/truth", a_truth(0.06)))
    (maps,) = outs[TOPIC_LOCAL_MAP]
    shapes = _entity(maps, "local_map/b1")["lines"]
    assert len(shapes) == 2 and all(ln["type"] == "LINE_LOOP" for ln in shapes)
    assert np.mean(_xy(shapes[0]["points"]), axis=0) == pytest.approx([2.0, 2.0])
    assert np.abs(_xy(shapes[0]["points"]) - [2.0, 2.0]).max() == pytest.approx(0.4)
    corners = _xy(shapes[1]["points"])
    assert len(corners) == 4 and np.mean(corners, axis=0) == pytest.approx([-2.0, 1.0])
    (preds,) = outs[TOPIC_PREDICTIONS]
    e = _entity(preds, "predictions/b1")
    meta = {kv["key"]: kv["value"] for kv in e["metadata"]}
    assert meta == {"kind": "predictions", "robot": "b1"}
    assert len(e["lines"]) == 2 and len(e["cylinders"]) == 2
    line = _xy(e["lines"][0]["points"])
    assert line[0] == pytest.approx([1.5, 0.0]) and line[-1] == pytest.approx([1.9, 0.0])
    disc = e["cylinders"][1]
    pos = disc["pose"]["position"]
    assert (pos.get("x", 0.0), pos.get("y", 0.0)) == pytest.approx((0.0, -1.5))
    assert disc["size"]["x"] == pytest.approx(0.6)  # the neighbour's diameter
    # Nothing new: nothing sent; another robot picked: both cleared.
    outs = by_topic(builder.add("world/truth", a_truth(0.12)))
    assert TOPIC_LOCAL_MAP not in outs
    builder.set_region_robot("f1")
    outs = by_topic(builder.add("world/truth", a_truth(0.18)))
    for topic in (TOPIC_LOCAL_MAP, TOPIC_PREDICTIONS):
        (cleared,) = outs[topic]
        assert cleared["deletions"][0]["type"] == "ALL" and not cleared.get("entities")


def test_predictions_that_do_not_fill_n_by_k_are_rejected(builder):
    d = a_debug(0.0)
    d.pred_p = d.pred_p[:-1]  # 9 rows for 2 neighbours x 5 times
    d.obstacles = (*d.obstacles, Obstacle(kind="circle", c=np.zeros(2)))  # no radius
    builder.add("robot/b1/debug", d)
    outs = by_topic(builder.add("world/truth", a_truth(0.0)))
    (maps,) = outs[TOPIC_LOCAL_MAP]
    assert len(_entity(maps, "local_map/b1")["lines"]) == 2  # the incomplete one left out
    (preds,) = outs[TOPIC_PREDICTIONS]
    assert not preds.get("entities")
    assert builder.rejected["debug: prediction arrays disagree"] == 1
    assert builder.rejected["debug: incomplete obstacle"] == 1


def test_goals_from_the_accepted_waypoints_else_truth(builder):
    ack = GoalAck(
        stamp=0.0,
        id=3,
        accepted=True,
        reason="",
        waypoints=(Waypoint(p=np.array([1.0, 1.0])), Waypoint(p=np.array([2.0, 2.0]))),
    )
    builder.add("robot/b1/goal_ack", ack)
    (goals,) = by_topic(builder.add("world/truth", a_truth(0.0)))[TOPIC_GOALS]
    ring = _entity(goals, "goal/b1")["lines"][0]["points"]
    centre = np.mean([[q.get("x", 0.0), q.get("y", 0.0)] for q in ring], axis=0)
    assert centre == pytest.approx([2.0, 2.0])  # the last waypoint
    ring = _entity(goals, "goal/f1")["lines"][0]["points"]  # no ack: truth's final goal
    centre = np.mean([[q.get("x", 0.0), q.get("y", 0.0)] for q in ring], axis=0)
    assert centre == pytest.approx([-3.0, 0.0])
    # Goals are repeated once a sim second for clients that join late.
    assert TOPIC_GOALS not in by_topic(builder.add("world/truth", a_truth(0.5)))
    assert TOPIC_GOALS in by_topic(builder.add("world/truth", a_truth(1.0)))


def test_events_as_log_entries(builder):
    hit = Event(stamp=3.0, kind="collision_begin", a="b1", b="obstacle:1")
    (out,) = builder.add("world/events", hit)
    d = decoded(out)
    assert out.topic == TOPIC_EVENTS and d["level"] == "WARNING"
    assert "b1" in d["message"] and "obstacle:1" in d["message"]
    (out,) = builder.add("world/events", Event(stamp=4.0, kind="goal_reached", a="d1"))
    assert decoded(out)["level"] == "INFO" and "goal reached: d1" == decoded(out)["message"]


def test_truth_with_arrays_of_different_lengths_is_rejected(builder):
    t = a_truth(0.0)
    t.yaw = np.zeros(2)
    assert builder.add("world/truth", t) == []
    assert builder.rejected["truth: arrays of different lengths"] == 1


def test_keys_outside_the_scene_are_ignored(builder):
    assert builder.add("robot/b1/odom", object()) == []
    assert builder.add("fleet/state", object()) == []
    assert builder.add("something/else", object()) == []
