"""The wire messages (docs/protocol.md) as dataclasses.

SI units, radians, one world frame (x right, y up, yaw counter-clockwise from +x). Every message
has ``stamp``: sim time in seconds. Arrays are numpy arrays in memory and packed little-endian
bytes on the wire. Each class's ``FIELDS`` table is the single source of the codec and schema.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from protocol.errors import ProtocolError
from protocol.fields import (
    Array,
    Bool,
    Float,
    Int,
    ListOf,
    Optional,
    Record,
    Str,
)

PROTOCOL_VERSION = 3

# Plausibility bounds: values no robot of any model can have. A well-formed message outside
# them is dropped and counted like a malformed one.
MAX_SIM_S = 1e7  # sim time, s (115 days)
MAX_POS_M = 1e4  # any coordinate, m
MAX_SPEED_MPS = 50.0  # any velocity component, m/s
MAX_ACC_MPS2 = 1000.0  # any acceleration component (contacts read as impulses), m/s^2
MAX_SIZE_M = 10.0  # any size number, m

STAMP = Float(min=0.0, max=MAX_SIM_S, doc="sim time, s")
POS = Array("<f8", (2,), bounds=(-MAX_POS_M, MAX_POS_M), doc="position, m")
VEL = Array("<f8", (2,), bounds=(-MAX_SPEED_MPS, MAX_SPEED_MPS), doc="velocity, m/s")
ACC = Array("<f8", (2,), bounds=(-MAX_ACC_MPS2, MAX_ACC_MPS2), doc="acceleration, m/s^2")
VEC2 = Array("<f8", (2,))

# Bounds keep a hostile or broken sender from making a receiver allocate without limit.
MAX_CTRL = 512
MAX_RAYS = 8192
MAX_ROBOTS = 4096


@dataclass(eq=False)
class Clock:
    """Sim time published by the world."""

    stamp: float
    FIELDS = {"stamp": STAMP}


@dataclass(eq=False)
class State:
    """Anonymous time-stamped state on ``fleet/state``: no name, id or counter.

    ``size``: 1 number = sphere radius; 2 = cylinder radius and height; 3 = box l, w, h (m).
    """

    stamp: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    size: np.ndarray
    FIELDS = {
        "stamp": STAMP,
        "p": POS,
        "v": VEL,
        "a": ACC,
        "size": Array(
            "<f8",
            (None,),
            min_rows=1,
            max_rows=3,
            bounds=(1e-3, MAX_SIZE_M),
            doc="size numbers, m",
        ),
    }


@dataclass(eq=False)
class Odom:
    """A robot's own state estimate, world -> that robot's agent."""

    stamp: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    yaw: float
    yaw_rate: float
    plan_stamp: float = -1.0
    plan_since: float = -1.0
    FIELDS = {
        "stamp": STAMP,
        "p": POS,
        "v": VEL,
        "a": ACC,
        "yaw": Float(doc="heading, rad"),
        "yaw_rate": Float(doc="heading rate, rad/s"),
        "plan_stamp": Float(
            min=-1.0,
            max=MAX_SIM_S,
            doc="stamp of the newest trajectory the robot has received, s (-1: none)",
        ),
        "plan_since": Float(
            min=-1.0, max=MAX_SIM_S, doc="sim time it received that trajectory, s (-1: none)"
        ),
    }


@dataclass(eq=False)
class Scan:
    """One LiDAR revolution. Ray i is cast at ``stamp + i*dt`` in direction
    ``yaw(t_i) + angle_min + i*angle_inc`` from the pose at that time; no return = +inf."""

    stamp: float
    dt: float
    angle_min: float
    angle_inc: float
    range_min: float
    range_max: float
    ranges: np.ndarray
    FIELDS = {
        "stamp": Float(min=0.0, doc="sim time of ray 0, s"),
        "dt": Float(min=0.0, doc="time between rays, s"),
        "angle_min": Float(doc="angle of ray 0 in the sensor frame, rad"),
        "angle_inc": Float(doc="angle between rays, rad"),
        "range_min": Float(min=0.0, doc="m"),
        "range_max": Float(min=0.0, doc="m"),
        "ranges": Array(
            "<f4", (None,), min_rows=1, max_rows=MAX_RAYS, allow_inf=True, doc="ranges, m"
        ),
    }


@dataclass(eq=False)
class Trajectory:
    """A uniform B-spline plan, agent -> world.

    Knots are ``t0 + (i - degree)*dt_knot``; the valid span is ``[t0, t0 + (m - degree)*dt_knot]``
    for ``m`` control points. ``stamp`` is the time of the odometry the plan answers; ``t0`` is
    that time or later, when the agent planned ahead of its latency (the world then follows the
    plan before until ``t0``).
    """

    stamp: float
    t0: float
    dt_knot: float
    degree: int
    ctrl: np.ndarray
    FIELDS = {
        "stamp": STAMP,
        "t0": Float(doc="start of the valid span, s"),
        "dt_knot": Float(min=1e-3, max=100.0, doc="segment duration, s"),
        "degree": Int(min=1, max=9),
        "ctrl": Array(
            "<f8",
            (None, 2),
            min_rows=2,
            max_rows=MAX_CTRL,
            bounds=(-MAX_POS_M, MAX_POS_M),
            doc="control points, m",
        ),
    }

    def __post_init__(self) -> None:
        self.ctrl = np.asarray(self.ctrl, dtype=float).reshape(-1, 2)

    @property
    def t_end(self) -> float:
        return self.t0 + (len(self.ctrl) - self.degree) * self.dt_knot


@dataclass(eq=False)
class Waypoint:
    """A desired position, optionally at a time and with an end velocity."""

    p: np.ndarray
    t: float | None = None
    v: np.ndarray | None = None
    FIELDS = {
        "p": POS,
        "t": Optional(Float(min=0.0, max=MAX_SIM_S, doc="desired arrival sim time, s")),
        "v": Optional(
            Array(
                "<f8",
                (2,),
                bounds=(-MAX_SPEED_MPS, MAX_SPEED_MPS),
                doc="velocity at the waypoint, m/s",
            )
        ),
    }


@dataclass(eq=False)
class Goal:
    """A new waypoint list for one robot; replaces the current one. ``id`` names it in the
    agent's ``GoalAck`` (0: no acknowledgement asked for)."""

    stamp: float
    waypoints: tuple
    id: int = 0
    FIELDS = {
        "stamp": STAMP,
        "waypoints": ListOf(Record(Waypoint), min_len=1, max_len=256),
        "id": Int(min=0, max=2**53, doc="the sender's goal id"),
    }


@dataclass(eq=False)
class GoalAck:
    """An agent's answer to a ``Goal``, and, repeated every second, the goal it plans to.

    ``accepted``: the waypoints it now plans to (the world judges arrival against these);
    otherwise ``reason`` says why it kept its previous ones. ``id`` 0: the scenario's waypoints.
    """

    stamp: float
    id: int
    accepted: bool
    reason: str
    waypoints: tuple
    FIELDS = {
        "stamp": STAMP,
        "id": Int(min=0, max=2**53, doc="id of the goal answered, or of the active one"),
        "accepted": Bool(doc="whether the robot plans to these waypoints now"),
        "reason": Str(max_len=200, doc="why a goal was refused ('' when accepted)"),
        "waypoints": ListOf(Record(Waypoint), min_len=0, max_len=256),
    }


@dataclass(eq=False)
class Diag:
    """One plan cycle of one agent: timings, QP outcome, counts and mode (its safe regions
    are a ``Regions`` message on their own key, published right after it)."""

    stamp: float
    feedback_ms: float
    preparation_ms: float
    solve_ms: float
    latency_ms: float
    qp_status: int
    iterations: int
    fallback: str
    tracks: int
    obstacles: int
    dropped: int
    cycle: int = 0
    prep_seq: int = -1
    states_crc: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.uint32))
    lead_s: float = 0.0
    mode: str = "free"
    guide_p: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    stall_engaged: bool = False
    slow_s: float = 0.0
    no_progress_s: float = 0.0
    FIELDS = {
        "stamp": STAMP,
        "feedback_ms": Float(min=0.0, doc="feedback phase duration, ms wall"),
        "preparation_ms": Float(min=0.0, doc="last preparation phase duration, ms wall"),
        "solve_ms": Float(min=0.0, doc="QP solve time, ms wall"),
        "latency_ms": Float(min=0.0, doc="new odom received -> trajectory published, ms wall"),
        "qp_status": Int(doc="solver status (PIQP: 1 solved; 0 no QP this cycle: hold)"),
        "iterations": Int(min=0),
        "fallback": Str(
            choices=("none", "samples", "previous", "knots", "brake", "yield", "hold"),
            doc="fallback used (hold: parked at the goal, no QP needed)",
        ),
        "tracks": Int(min=0, doc="neighbour tracks"),
        "obstacles": Int(min=0, doc="obstacles in the local map"),
        "dropped": Int(min=0, doc="malformed messages dropped so far"),
        "cycle": Int(min=0, doc="feedback cycles the agent ran before this one"),
        "prep_seq": Int(min=-1, doc="the PrepTrace whose regions this cycle used (-1: none)"),
        "states_crc": Array(
            "<u4", (None,), max_rows=MAX_ROBOTS, doc="CRC-32 of each fleet/state payload taken"
        ),
        "lead_s": Float(
            min=0.0, max=10.0, doc="sim s the plan starts after its odometry (its latency)"
        ),
        "mode": Str(
            choices=("free", "guided", "yielding", "roundabout", "holding", "fallback"),
            doc="what the planner did this cycle (docs/planner.md, Modes)",
        ),
        "guide_p": Array(
            "<f8",
            (None, 2),
            max_rows=1,
            bounds=(-MAX_POS_M, MAX_POS_M),
            doc="the guide point aimed at (one row while guided, else none), m",
        ),
        "stall_engaged": Bool(doc="the stall trigger is engaged (the guide may take over)"),
        "slow_s": Float(min=0.0, max=MAX_SIM_S, doc="sim s the robot has been slow"),
        "no_progress_s": Float(
            min=0.0, max=MAX_SIM_S, doc="sim s since the robot last got closer to its target"
        ),
    }


@dataclass(eq=False)
class Regions:
    """One plan cycle's safe regions, published by the agent right after that cycle's ``Diag``.

    ``region_t`` sample times; ``region_counts[k]`` rows of region k in ``region_ab`` (rows
    ``a_x, a_y, b`` meaning ``a . x <= b`` in world frame, before the robot-radius shrink);
    ``region_src`` per row: 0 map obstacle, 1 neighbour robot, 2 sensing-range bound.
    """

    stamp: float
    cycle: int = 0
    region_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    region_counts: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    region_ab: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.float32))
    region_src: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.uint8))
    FIELDS = {
        "stamp": Float(min=0.0, max=MAX_SIM_S, doc="the cycle's time (its Diag's stamp), s"),
        "cycle": Int(min=0, doc="the cycle (its Diag's cycle)"),
        "region_t": Array("<f8", (None,), max_rows=1000, doc="region sample times, s"),
        "region_counts": Array("<i4", (None,), max_rows=1000, doc="halfspaces per region"),
        "region_ab": Array("<f4", (None, 3), max_rows=100_000, doc="halfspace rows a_x a_y b"),
        "region_src": Array("<u1", (None,), max_rows=100_000, doc="row source"),
    }


@dataclass(eq=False)
class PrepTrace:
    """One preparation build of one agent: what it read, so ``drho-agent replay`` can redo it
    in the same order relative to the feedback cycles (the two threads interleave freely)."""

    stamp: float
    seq: int
    t_next: float
    plan_t0: float
    scan_stamp: float
    pose_stamp: float
    neighbours_cycle: int
    config_crc: int
    FIELDS = {
        "stamp": Float(min=0.0, max=MAX_SIM_S, doc="the odometry the build read, s"),
        "seq": Int(min=0, max=2**53, doc="build counter"),
        "t_next": Float(min=0.0, max=MAX_SIM_S, doc="cycle time its regions are for, s"),
        "plan_t0": Float(
            min=-1.0, max=MAX_SIM_S, doc="start of the plan it followed, s (-1: none)"
        ),
        "scan_stamp": Float(
            min=-1.0, max=MAX_SIM_S, doc="stamp of the scan it mapped, s (-1: none)"
        ),
        "pose_stamp": Float(min=-1.0, max=MAX_SIM_S, doc="newest pose it placed that scan with, s"),
        "neighbours_cycle": Int(min=-1, doc="the cycle whose neighbour tracks it read (-1)"),
        "config_crc": Int(min=0, max=2**32, doc="CRC-32 of the agent's planner config"),
    }


@dataclass(eq=False)
class Truth:
    """Ground truth of every robot (world -> recorder only)."""

    stamp: float
    names: tuple
    p: np.ndarray
    v: np.ndarray
    yaw: np.ndarray
    goal: np.ndarray
    reached: np.ndarray
    FIELDS = {
        "stamp": STAMP,
        "names": ListOf(Str(max_len=64), max_len=MAX_ROBOTS),
        "p": Array("<f8", (None, 2), max_rows=MAX_ROBOTS, doc="positions, m"),
        "v": Array("<f8", (None, 2), max_rows=MAX_ROBOTS, doc="velocities, m/s"),
        "yaw": Array("<f8", (None,), max_rows=MAX_ROBOTS, doc="headings, rad"),
        "goal": Array("<f8", (None, 2), max_rows=MAX_ROBOTS, doc="current final goal, m"),
        "reached": Array("<u1", (None,), max_rows=MAX_ROBOTS, doc="1 if at its final goal"),
    }


@dataclass(eq=False)
class Obstacle:
    """A static obstacle: ``circle`` (c, r), ``box`` (c, half, yaw) or ``polygon`` (pts, convex)."""

    kind: str
    c: np.ndarray | None = None
    r: float | None = None
    half: np.ndarray | None = None
    yaw: float | None = None
    pts: np.ndarray | None = None
    FIELDS = {
        "kind": Str(choices=("circle", "box", "polygon")),
        "c": Optional(Array("<f8", (2,), doc="centre, m")),
        "r": Optional(Float(min=0.0, doc="radius, m")),
        "half": Optional(Array("<f8", (2,), doc="half extents, m")),
        "yaw": Optional(Float(doc="rad")),
        "pts": Optional(Array("<f8", (None, 2), min_rows=3, max_rows=64, doc="vertices, m")),
    }


@dataclass(eq=False)
class RobotInfo:
    """Static facts about one robot, for the recorder and metrics."""

    name: str
    model: str
    radius: float
    goal_tol: float
    v_max: float
    start: np.ndarray
    FIELDS = {
        "name": Str(max_len=64),
        "model": Str(max_len=64),
        "radius": Float(min=0.0, doc="collision radius, m"),
        "goal_tol": Float(min=0.0, doc="goal tolerance, m"),
        "v_max": Float(min=0.0, doc="speed limit, m/s"),
        "start": Array("<f8", (2,), doc="start position, m"),
    }


@dataclass(eq=False)
class Map:
    """The static world (truth: for the recorder, never for agents)."""

    stamp: float
    scenario: str
    obstacles: tuple
    robots: tuple
    FIELDS = {
        "stamp": STAMP,
        "scenario": Str(max_len=128),
        "obstacles": ListOf(Record(Obstacle), max_len=100_000),
        "robots": ListOf(Record(RobotInfo), max_len=MAX_ROBOTS),
    }


MAX_DEBUG_SHAPES = 4096  # local-map shapes in one Debug
MAX_POLYGON_PTS = 64  # vertices of a polygon Obstacle


@dataclass(eq=False)
class Debug:
    """What one agent plans around, for a viewer watching that robot: its local map's shapes
    and its predictions of the neighbours. Sent only while the robot's debug token is declared
    (``Keys.debug_token``), at most 5 Hz.

    ``pred_p`` holds N x K rows for N neighbours at the K times ``pred_t``: neighbour i's
    predicted centre at ``pred_t[k]`` is row ``i*K + k``; ``pred_r`` is each one's radius.
    """

    stamp: float
    cycle: int = 0
    obstacles: tuple = ()
    pred_t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pred_p: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    pred_r: np.ndarray = field(default_factory=lambda: np.zeros(0))
    FIELDS = {
        "stamp": STAMP,
        "cycle": Int(min=0, doc="the feedback cycle it was taken in (its Diag's cycle)"),
        "obstacles": ListOf(Record(Obstacle), max_len=MAX_DEBUG_SHAPES, doc="local map shapes"),
        "pred_t": Array("<f8", (None,), max_rows=1000, doc="prediction sample times, s"),
        "pred_p": Array(
            "<f8",
            (None, 2),
            max_rows=MAX_ROBOTS * 100,
            bounds=(-MAX_POS_M, MAX_POS_M),
            doc="predicted neighbour centres, N x K rows, m",
        ),
        "pred_r": Array(
            "<f8", (None,), max_rows=MAX_ROBOTS, bounds=(0.0, MAX_SIZE_M), doc="radii, m"
        ),
    }

    def predictions(self) -> np.ndarray:
        """``pred_p`` as N x K x 2; ProtocolError if its rows are not N x K."""
        n, k = len(self.pred_r), len(self.pred_t)
        rows = len(self.pred_p)
        if rows != n * k or (rows and not k):
            raise ProtocolError(
                f"pred_p: expected {n} x {k} rows (pred_r x pred_t), got {rows}", "pred_p"
            )
        return np.asarray(self.pred_p, float).reshape(n, k, 2)


EVENT_KINDS = ("collision_begin", "collision_end", "goal_reached", "robot_stopped")


@dataclass(eq=False)
class Event:
    """A world event. Collisions name both parties (``b`` = robot name or ``obstacle:<i>``)."""

    stamp: float
    kind: str
    a: str
    b: str | None = None
    depth: float | None = None
    FIELDS = {
        "stamp": STAMP,
        "kind": Str(choices=EVENT_KINDS),
        "a": Str(max_len=64, doc="robot"),
        "b": Optional(Str(max_len=80, doc="other party")),
        "depth": Optional(Float(min=0.0, doc="max penetration depth over the episode so far, m")),
    }


@dataclass(eq=False)
class ImpairReport:
    """A receiver's impairment layer (``--impair``): what it was given and what it has done,
    published once a second while it is on, so a recording says how its run was disturbed."""

    stamp: float
    specs: tuple
    stats: str
    FIELDS = {
        "stamp": STAMP,
        "specs": ListOf(Str(max_len=200), max_len=64, doc="the specs, in matching order"),
        "stats": Str(
            max_len=65536,
            doc="JSON: per spec, messages received, dropped, duplicated, delayed, reordered",
        ),
    }


MESSAGE_TYPES: dict[str, type] = {
    cls.__name__: cls
    for cls in (
        Clock,
        State,
        Odom,
        Scan,
        Trajectory,
        Goal,
        GoalAck,
        Diag,
        Regions,
        Debug,
        PrepTrace,
        Truth,
        Map,
        Event,
        ImpairReport,
    )
}
