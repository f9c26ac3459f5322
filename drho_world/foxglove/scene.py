"""drho messages in, Foxglove messages out: the scene, scans, transforms, series and log of a
run (pure: no I/O, no threads; the live view and the export both feed it).

``SceneBuilder.add(key, msg)`` takes one decoded message with its namespace-relative key
(``world/truth``, ``robot/a/traj``...) and returns the ``Out`` records to log, stamped with sim
time. Topics (every scene entity in the ``world`` frame):

| topic | schema | from | what |
|---|---|---|---|
| ``/world/obstacles`` | foxglove.SceneUpdate | world/map | true obstacles (each map) |
| ``/fleet/robots`` | foxglove.SceneUpdate | world/truth | footprints by model, names |
| ``/fleet/plans`` | foxglove.SceneUpdate | robot/*/traj | each planned trajectory as a line |
| ``/fleet/goals`` | foxglove.SceneUpdate | robot/*/goal_ack, goal, truth | waypoints, goals |
| ``/fleet/regions`` | foxglove.SceneUpdate | robot/<picked>/regions | safe regions along the plan |
| ``/fleet/local_map`` | foxglove.SceneUpdate | robot/<picked>/debug | its local map's shapes |
| ``/fleet/predictions`` | foxglove.SceneUpdate | robot/<picked>/debug | neighbours it predicts |
| ``/tf`` | foxglove.FrameTransforms | world/truth | ``world`` -> ``robot/<name>`` |
| ``/robot/<name>/scan`` | foxglove.LaserScan | robot/<name>/scan | in frame ``robot/<name>`` |
| ``/robot/<name>/motion`` | drho.RobotMotion (JSON) | world/truth | speed, clearances |
| ``/robot/<name>/planner`` | drho.PlannerCycle (JSON) | robot/<name>/diag | latency, solve |
| ``/events`` | foxglove.Log | world/events | collisions, goals reached |

Robots, plans, goals, regions, the local map, predictions, transforms and motion go out at most
once per ``scene_period_s`` of sim time, on truth (0: on every truth). Obstacles go out with
every map and goals at least once a sim second, so a client that joins late sees them. Regions,
local map and predictions are the picked robot's only (``region_robot``); the agent sends its
``Debug`` (map, predictions) only while a viewer's debug token for it is declared. Input that
decodes but cannot be used (arrays of different lengths, an empty region set) is dropped and
counted in ``rejected``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove.messages import (
    FrameTransform,
    FrameTransforms,
    KeyValuePair,
    LaserScan,
    Log,
    LogLevel,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    Vector3,
)

from drho_world.foxglove import primitives as prim
from drho_world.foxglove import series
from drho_world.recording.metrics import obstacle_outline
from drho_world.recording.plot import clip_halfplanes, region_rows
from protocol.errors import ProtocolError
from protocol.models import MODELS
from protocol.trajectory import evaluate

WORLD_FRAME = "world"
TOPIC_OBSTACLES = "/world/obstacles"
TOPIC_ROBOTS = "/fleet/robots"
TOPIC_PLANS = "/fleet/plans"
TOPIC_GOALS = "/fleet/goals"
TOPIC_REGIONS = "/fleet/regions"
TOPIC_LOCAL_MAP = "/fleet/local_map"
TOPIC_PREDICTIONS = "/fleet/predictions"
DEBUG_TOPICS = (TOPIC_LOCAL_MAP, TOPIC_PREDICTIONS)
LOCAL_MAP_RGBA = (1.0, 0.55, 0.0, 1.0)  # the picked robot's map shapes
PREDICTION_RGBA = (0.8, 0.1, 0.7, 0.9)  # its predictions of the neighbours
TOPIC_TF = "/tf"
TOPIC_EVENTS = "/events"
GOALS_REPEAT_S = 1.0
MAX_REGIONS = 8  # regions drawn per cycle, spread evenly along the plan
REGION_WINDOW_M = 12.0  # half side of the box a region is clipped to around the robot
DEFAULT_RADIUS_M = 0.2  # footprint of a robot the map has not described yet
_EPS_S = 1e-9


def robot_frame(name: str) -> str:
    """The frame of robot ``name``'s body and LiDAR."""
    return f"robot/{name}"


def scan_topic(name: str) -> str:
    return f"/robot/{name}/scan"


def motion_topic(name: str) -> str:
    return f"/robot/{name}/motion"


def planner_topic(name: str) -> str:
    return f"/robot/{name}/planner"


@dataclass(frozen=True, slots=True)
class Out:
    """One message to log: a ``foxglove.messages`` object, or a dict for a JSON topic with its
    JSON Schema in ``schema``. ``log_time_ns``: sim time, ns."""

    topic: str
    msg: Any
    log_time_ns: int
    schema: dict | None = None


@dataclass
class _Robot:
    index: int
    model: str | None = None
    radius_m: float = DEFAULT_RADIUS_M
    goal_tol_m: float = 0.1
    size: tuple = (DEFAULT_RADIUS_M,)
    traj: Any = None
    traj_new: bool = False
    waypoints: np.ndarray | None = None  # (k, 2) the plan's waypoints (GoalAck), m
    requested: np.ndarray | None = None  # (k, 2) the last Goal asked for, m
    final_goal: np.ndarray | None = None  # from truth, m
    final_goal_xy: tuple = ()
    fallbacks: int = 0


class SceneBuilder:
    """Turns one run's decoded messages into Foxglove messages (see the module docstring).

    ``robot``: whose safe regions, local map and predictions to draw (None: the first robot
    of the map).
    """

    def __init__(self, robot: str | None = None, scene_period_s: float = 0.05) -> None:
        self.region_robot = robot
        self.scene_period_s = float(scene_period_s)
        self.rejected: Counter[str] = Counter()
        self.sim_t = 0.0
        self._robots: dict[str, _Robot] = {}
        self._shapes: list = []
        self._map_seen = False
        self._last_tick: float | None = None
        self._last_goals: float | None = None
        self._goals_dirty = True
        self._regions = None  # latest Regions of the picked robot
        self._regions_new = False
        self._debug = None  # latest Debug of the picked robot
        self._debug_new = False
        self._truth = None

    # -- input ---------------------------------------------------------------------------
    def set_region_robot(self, name: str | None) -> None:
        """Draw ``name``'s safe regions, local map and predictions from now on (None: the map's
        first robot)."""
        if name != self.region_robot:
            self.region_robot = name
            self._regions = self._debug = None
            self._regions_new = self._debug_new = True  # clears the drawings at the next tick

    @property
    def robots(self) -> list[str]:
        """Robot names seen so far, map order first."""
        return list(self._robots)

    def add(self, key: str, msg) -> list[Out]:
        """Outputs for one decoded message on namespace-relative ``key``."""
        if key == "world/truth":
            return self._add_truth(msg)
        if key == "world/map":
            return self._add_map(msg)
        if key == "world/events":
            return self._add_event(msg)
        parts = key.split("/")
        if len(parts) != 3 or parts[0] != "robot":
            return []
        name, leaf = parts[1], parts[2]
        if leaf == "traj":
            rb = self._robot(name)
            rb.traj, rb.traj_new = msg, True
            return []
        if leaf == "scan":
            return self._add_scan(name, msg)
        if leaf == "diag":
            return self._add_diag(name, msg)
        if leaf == "regions":
            if name == self.region_robot:
                self._regions, self._regions_new = msg, True
            return []
        if leaf == "debug":
            if name == self.region_robot:
                self._debug, self._debug_new = msg, True
            return []
        if leaf == "goal_ack":
            if msg.accepted:
                self._robot(name).waypoints = _waypoint_array(msg.waypoints)
                self._goals_dirty = True
            return []
        if leaf == "goal":
            self._robot(name).requested = _waypoint_array(msg.waypoints)
            self._goals_dirty = True
            return []
        return []

    def _robot(self, name: str) -> _Robot:
        rb = self._robots.get(name)
        if rb is None:
            rb = self._robots[name] = _Robot(index=len(self._robots))
        return rb

    # -- map, events, scans, diag --------------------------------------------------------
    def _add_map(self, m) -> list[Out]:
        self._map_seen = True
        self._shapes = series.obstacle_shapes(m.obstacles)
        for info in m.robots:
            rb = self._robot(info.name)
            rb.model, rb.radius_m, rb.goal_tol_m = info.model, float(info.radius), info.goal_tol
            spec = MODELS.get(info.model)
            rb.size = (
                _scaled_size(spec.size, spec.radius_m, rb.radius_m) if spec else (rb.radius_m,)
            )
        if self.region_robot is None and m.robots:
            self.region_robot = m.robots[0].name
        entities = []
        for i, ob in enumerate(m.obstacles):
            prims = prim.obstacle_primitives(ob)
            if not prims:
                self.rejected["map: incomplete obstacle"] += 1
                continue
            entities.append(self._entity(f"obstacle/{i}", m.stamp, prims, kind="obstacle"))
        update = SceneUpdate(
            deletions=[_delete_all(m.stamp)],
            entities=entities,
        )
        return [Out(TOPIC_OBSTACLES, update, prim.to_ns(m.stamp))]

    def _add_event(self, e) -> list[Out]:
        if e.kind == "collision_begin":
            level, text = LogLevel.Warning, f"collision: {e.a} with {e.b}"
        elif e.kind == "collision_end":
            depth = f", max depth {e.depth:.3f} m" if e.depth is not None else ""
            level, text = LogLevel.Info, f"collision over: {e.a} with {e.b}{depth}"
        elif e.kind == "goal_reached":
            level, text = LogLevel.Info, f"goal reached: {e.a}"
        else:
            level, text = LogLevel.Warning, f"{e.kind.replace('_', ' ')}: {e.a}"
        log = Log(
            timestamp=prim.timestamp(e.stamp),
            level=level,
            message=text,
            name="world",
        )
        return [Out(TOPIC_EVENTS, log, prim.to_ns(e.stamp))]

    def _add_scan(self, name: str, s) -> list[Out]:
        ranges = np.asarray(s.ranges, float)
        n = ranges.size
        ranges = np.where(np.isfinite(ranges), ranges, np.nan)  # no return: not drawn
        scan = LaserScan(
            timestamp=prim.timestamp(s.stamp),
            frame_id=robot_frame(name),
            pose=prim.pose(0.0, 0.0),
            start_angle=float(s.angle_min),
            end_angle=float(s.angle_min + (n - 1) * s.angle_inc),
            ranges=ranges.tolist(),
        )
        return [Out(scan_topic(name), scan, prim.to_ns(s.stamp))]

    def _add_diag(self, name: str, d) -> list[Out]:
        rb = self._robot(name)
        rb.fallbacks += series.is_fallback(d.fallback)
        sample = series.planner_sample(name, d, rb.fallbacks)
        return [Out(planner_topic(name), sample, prim.to_ns(d.stamp), series.PLANNER_SCHEMA)]

    # -- truth: the scene tick -----------------------------------------------------------
    def _add_truth(self, t) -> list[Out]:
        n = len(t.names)
        if not (len(t.p) == len(t.v) == len(t.yaw) == len(t.goal) == len(t.reached) == n):
            self.rejected["truth: arrays of different lengths"] += 1
            return []
        self.sim_t = float(t.stamp)
        for j, name in enumerate(t.names):
            rb = self._robot(name)
            g = (float(t.goal[j][0]), float(t.goal[j][1]))
            if rb.final_goal is None or g != rb.final_goal_xy:
                rb.final_goal, rb.final_goal_xy = np.array(g), g
                self._goals_dirty = True
        if self._last_tick is not None and t.stamp < self._last_tick:
            self._last_tick = self._last_goals = None  # time went back: a new run
        if not self.due(t.stamp):
            return []
        self._last_tick = float(t.stamp)
        self._truth = t
        ns = prim.to_ns(t.stamp)
        out = [
            Out(TOPIC_TF, self._transforms(t), ns),
            Out(TOPIC_ROBOTS, self._robot_update(t), ns),
        ]
        out.extend(self._motion(t, ns))
        if any(rb.traj_new for rb in self._robots.values()):
            out.append(Out(TOPIC_PLANS, self._plan_update(t.stamp), ns))
        if (
            self._goals_dirty
            or self._last_goals is None
            or t.stamp - self._last_goals >= GOALS_REPEAT_S - _EPS_S
        ):
            self._goals_dirty = False
            self._last_goals = float(t.stamp)
            out.append(Out(TOPIC_GOALS, self._goal_update(t.stamp), ns))
        if self._regions_new:
            self._regions_new = False
            out.append(Out(TOPIC_REGIONS, self._region_update(t), ns))
        if self._debug_new:
            self._debug_new = False
            out.extend(Out(topic, u, ns) for topic, u in self._debug_updates(t.stamp))
        return out

    def due(self, stamp_s: float) -> bool:
        """Whether a truth sample stamped ``stamp_s`` would update the scene (plans drawn then
        are the latest added before it; a caller may hold back older ones undecoded)."""
        if self._last_tick is None or stamp_s < self._last_tick:
            return True
        return stamp_s - self._last_tick >= self.scene_period_s - _EPS_S

    def _transforms(self, t) -> FrameTransforms:
        ts = prim.timestamp(t.stamp)
        return FrameTransforms(
            transforms=[
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=WORLD_FRAME,
                    child_frame_id=robot_frame(name),
                    translation=Vector3(x=float(t.p[j][0]), y=float(t.p[j][1]), z=0.0),
                    rotation=prim.yaw_quaternion(float(t.yaw[j])),
                )
                for j, name in enumerate(t.names)
            ]
        )

    def _robot_update(self, t) -> SceneUpdate:
        entities = []
        for j, name in enumerate(t.names):
            rb = self._robots[name]
            x, y, yaw = float(t.p[j][0]), float(t.p[j][1]), float(t.yaw[j])
            prims = prim.footprint_primitives(
                rb.size, x, y, yaw, prim.robot_rgb(rb.index), rb.radius_m
            )
            top = max(rb.size[-1] if len(rb.size) > 1 else 2.0 * rb.size[0], 0.2)
            prims["texts"] = [prim.label(name, x, y, top + 0.15)]
            entities.append(self._entity(f"robot/{name}", t.stamp, prims, kind="robot", robot=name))
        return SceneUpdate(entities=entities)

    def _plan_update(self, stamp_s: float) -> SceneUpdate:
        entities, deletions = [], []
        for name, rb in self._robots.items():
            if not rb.traj_new:
                continue
            rb.traj_new = False
            xy = _sample_plan(rb.traj)
            if xy is None:
                self.rejected["traj: empty span"] += 1
                deletions.append(
                    SceneEntityDeletion(timestamp=prim.timestamp(stamp_s), id=f"plan/{name}")
                )
                continue
            rgba = prim.robot_rgb(rb.index) + (1.0,)
            prims = {"lines": [prim.line(xy, rgba, thickness_px=3.0, z_m=0.03)]}
            entities.append(self._entity(f"plan/{name}", stamp_s, prims, kind="plan", robot=name))
        return SceneUpdate(deletions=deletions, entities=entities)

    def _goal_update(self, stamp_s: float) -> SceneUpdate:
        entities = []
        for name, rb in self._robots.items():
            wps = rb.waypoints if rb.waypoints is not None and len(rb.waypoints) else None
            if wps is None and rb.final_goal is not None:
                wps = rb.final_goal.reshape(1, 2)
            if wps is None:
                continue
            rgb = prim.robot_rgb(rb.index)
            lines = [prim.line(prim.circle_points(wps[-1], rb.goal_tol_m), rgb + (1.0,), loop=True)]
            for p in wps[:-1]:
                lines.append(prim.line(prim.circle_points(p, 0.06, 12), rgb + (0.8,), loop=True))
            if len(wps) > 1:
                lines.append(prim.line(wps, rgb + (0.35,), thickness_px=1.0))
            if rb.requested is not None and len(rb.requested):
                for p in rb.requested:
                    cross = np.array([p + (-0.08, -0.08), p + (0.08, 0.08)])
                    lines.append(prim.line(cross, rgb + (0.6,), thickness_px=1.0))
            entities.append(
                self._entity(f"goal/{name}", stamp_s, {"lines": lines}, kind="goal", robot=name)
            )
        return SceneUpdate(entities=entities)

    def _region_update(self, t) -> SceneUpdate:
        """The picked robot's safe regions of its latest cycle: up to ``MAX_REGIONS`` outlines
        spread over its sample times, fading along the plan (rows before the robot-radius
        shrink)."""
        deletions = [_delete_all(t.stamp)]
        d, name = self._regions, self.region_robot
        if d is None or name is None:
            return SceneUpdate(deletions=deletions)
        counts = np.asarray(d.region_counts, int)
        if counts.sum() != len(d.region_ab) or len(counts) != len(d.region_t):
            self.rejected["regions: region arrays disagree"] += 1
            return SceneUpdate(deletions=deletions)
        centre = self._centre(name, t)
        if centre is None:
            return SceneUpdate(deletions=deletions)
        w = REGION_WINDOW_M
        window = (centre[0] - w, centre[0] + w, centre[1] - w, centre[1] + w)
        lines = []
        k_n = len(counts)
        for k in sorted(set(np.linspace(0, k_n - 1, min(k_n, MAX_REGIONS)).round().astype(int))):
            a, b, src = region_rows(d, k)
            v, _ = clip_halfplanes(a, b, src, window)
            if len(v) < 3:
                self.rejected["regions: empty region"] += 1
                continue
            f = k / max(1, k_n - 1)
            rgba = (0.1 + 0.8 * f, 0.7 - 0.5 * f, 0.9 - 0.3 * f, 1.0 - 0.6 * f)
            lines.append(prim.line(v, rgba, loop=True, thickness_px=1.5, z_m=0.005 + 0.001 * k))
        entity = self._entity(
            f"regions/{name}", d.stamp, {"lines": lines}, kind="regions", robot=name
        )
        return SceneUpdate(deletions=deletions, entities=[entity])

    def _debug_updates(self, stamp_s: float) -> list[tuple[str, SceneUpdate]]:
        """The picked robot's local map (shape outlines, one colour) and its predictions of the
        neighbours (a line through each one's predicted centres, a disc of its radius at the
        first sample), from its latest ``Debug``; empty updates clear them."""
        d, name = self._debug, self.region_robot
        maps, preds = [], []
        if d is not None and name is not None:
            maps = self._local_map_entities(d, name)
            preds = self._prediction_entities(d, name)
        return [
            (topic, SceneUpdate(deletions=[_delete_all(stamp_s)], entities=entities))
            for topic, entities in ((TOPIC_LOCAL_MAP, maps), (TOPIC_PREDICTIONS, preds))
        ]

    def _local_map_entities(self, d, name: str) -> list[SceneEntity]:
        lines = []
        for ob in d.obstacles:
            shape = obstacle_outline(ob)
            if shape is None:
                self.rejected["debug: incomplete obstacle"] += 1
                continue
            kind, data, r = shape
            v = prim.circle_points(data, r, 24) if kind == "circle" else np.asarray(data, float)
            lines.append(prim.line(v, LOCAL_MAP_RGBA, loop=True, thickness_px=2.0, z_m=0.02))
        prims = {"lines": lines}
        return [self._entity(f"local_map/{name}", d.stamp, prims, kind="local_map", robot=name)]

    def _prediction_entities(self, d, name: str) -> list[SceneEntity]:
        try:
            centres = d.predictions()
        except ProtocolError:
            self.rejected["debug: prediction arrays disagree"] += 1
            return []
        prims: dict[str, list] = {"lines": [], "cylinders": []}
        for c, r in zip(centres, np.asarray(d.pred_r, float), strict=True):
            if len(c) > 1:
                prims["lines"].append(prim.line(c, PREDICTION_RGBA, thickness_px=2.0, z_m=0.04))
            if len(c):
                prims["cylinders"].append(prim.disc(c[0], float(r), PREDICTION_RGBA[:3] + (0.35,)))
        return [self._entity(f"predictions/{name}", d.stamp, prims, kind="predictions", robot=name)]

    def _centre(self, name: str, t) -> np.ndarray | None:
        if name in t.names:
            return np.asarray(t.p[list(t.names).index(name)], float)
        return None

    def _motion(self, t, ns: int) -> list[Out]:
        r = np.array([self._robots[n].radius_m for n in t.names], float)
        to_robot, to_ob = series.clearances(np.asarray(t.p, float), r, self._shapes)
        return [
            Out(
                motion_topic(name),
                series.motion_sample(
                    t.stamp, name, t.v[j], to_robot[j], to_ob[j], bool(t.reached[j])
                ),
                ns,
                series.MOTION_SCHEMA,
            )
            for j, name in enumerate(t.names)
        ]

    @staticmethod
    def _entity(eid: str, stamp_s: float, prims: dict, **meta: str) -> SceneEntity:
        return SceneEntity(
            timestamp=prim.timestamp(stamp_s),
            frame_id=WORLD_FRAME,
            id=eid,
            metadata=[KeyValuePair(key=k, value=v) for k, v in meta.items()],
            **prims,
        )


def _delete_all(stamp_s: float) -> SceneEntityDeletion:
    return SceneEntityDeletion(timestamp=prim.timestamp(stamp_s), type=SceneEntityDeletionType.All)


def _waypoint_array(waypoints) -> np.ndarray:
    if not waypoints:
        return np.zeros((0, 2))
    return np.array([np.asarray(w.p, float) for w in waypoints]).reshape(-1, 2)


def _scaled_size(size: tuple, model_radius_m: float, radius_m: float) -> tuple:
    """A model's size numbers scaled in the plane to an overridden collision radius."""
    if model_radius_m <= 0 or abs(radius_m - model_radius_m) < 1e-9:
        return tuple(size)
    s = radius_m / model_radius_m
    if len(size) == 3:
        return (size[0] * s, size[1] * s, size[2])
    if len(size) == 2:
        return (size[0] * s, size[1])
    return (size[0] * s,)


def _sample_plan(traj, max_points: int = 64) -> np.ndarray | None:
    """Points (k, 2) along a trajectory's valid span, or None if it has none."""
    t_end = traj.t_end
    if not t_end > traj.t0:
        return None
    segs = len(traj.ctrl) - traj.degree
    n = int(min(max_points, max(8, 4 * segs + 1)))
    return evaluate(traj, np.linspace(traj.t0, t_end, n))
