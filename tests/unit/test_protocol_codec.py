"""Codec round trips and every rejection (issue 2 §2)."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

import protocol as P
from protocol.codec import VERSION_FIELD
from protocol.schemas import json_schema


def samples():
    return [
        P.Clock(stamp=1.5),
        P.State(stamp=2.0, p=[1, 2], v=[0.1, -0.2], a=[0, 0.3], size=[0.138, 0.178, 0.192]),
        P.Odom(stamp=0.02, p=[1, 2], v=[0, 0], a=[0, 0], yaw=0.5, yaw_rate=-0.1),
        P.Scan(
            stamp=3.0,
            dt=1e-4,
            angle_min=-math.pi,
            angle_inc=2 * math.pi / 360,
            range_min=0.12,
            range_max=3.5,
            ranges=np.r_[np.full(359, 2.0), np.inf].astype(np.float32),
        ),
        P.Trajectory(stamp=4.0, t0=4.0, dt_knot=1.0, degree=3, ctrl=np.arange(14.0).reshape(7, 2)),
        P.Goal(stamp=0.0, waypoints=(P.Waypoint(p=[1, 2]), P.Waypoint(p=[3, 4], t=9.0, v=[1, 0]))),
        P.Goal(stamp=0.5, waypoints=(P.Waypoint(p=[1, 2]),), id=2**53),
        P.GoalAck(stamp=1.0, id=7, accepted=False, reason="too far", waypoints=()),
        P.Diag(
            stamp=1.0,
            feedback_ms=1.2,
            preparation_ms=3.0,
            solve_ms=0.5,
            latency_ms=1.5,
            qp_status=1,
            iterations=7,
            fallback="none",
            tracks=2,
            obstacles=5,
            dropped=0,
        ),
        P.Regions(
            stamp=1.0,
            cycle=3,
            region_t=np.array([1.0, 1.1]),
            region_counts=np.array([1, 2], np.int32),
            region_ab=np.ones((3, 3), np.float32),
            region_src=np.array([0, 1, 2], np.uint8),
        ),
        P.Truth(
            stamp=1.0,
            names=("a", "b"),
            p=np.zeros((2, 2)),
            v=np.ones((2, 2)),
            yaw=np.zeros(2),
            goal=np.ones((2, 2)),
            reached=np.array([0, 1], np.uint8),
        ),
        P.Map(
            stamp=0.0,
            scenario="default",
            obstacles=(
                P.Obstacle(kind="circle", c=[1, 1], r=0.5),
                P.Obstacle(kind="box", c=[0, 0], half=[1, 2], yaw=0.1),
                P.Obstacle(kind="polygon", pts=[[0, 0], [1, 0], [0, 1]]),
            ),
            robots=(
                P.RobotInfo(
                    name="a", model="disc", radius=0.2, goal_tol=0.1, v_max=1.0, start=[0, 0]
                ),
            ),
        ),
        P.Event(stamp=5.0, kind="collision_begin", a="a", b="obstacle:3", depth=0.01),
    ]


def _equal(x, y) -> bool:
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        return np.array_equal(np.asarray(x), np.asarray(y))
    if isinstance(x, (tuple, list)):
        return len(x) == len(y) and all(_equal(a, b) for a, b in zip(x, y, strict=True))
    if hasattr(x, "FIELDS"):
        return all(_equal(getattr(x, f), getattr(y, f)) for f in x.FIELDS)
    return x == y


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    back = P.decode(type(msg), P.encode(msg))
    assert type(back) is type(msg)
    assert _equal(back, msg)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_schema_lists_every_field(msg):
    s = json_schema(type(msg).__name__)
    assert set(type(msg).FIELDS) <= set(s["properties"])
    assert VERSION_FIELD in s["required"]


def _raw(msg) -> dict:
    return msgpack.unpackb(P.encode(msg), raw=False)


def _reject(cls, raw, field_part: str):
    with pytest.raises(P.ProtocolError) as info:
        P.decode(cls, msgpack.packb(raw, use_bin_type=True))
    assert field_part in str(info.value)
    return info.value


def test_rejects_garbage_bytes():
    with pytest.raises(P.ProtocolError):
        P.decode(P.State, b"\xc1\xff\x00garbage")
    with pytest.raises(P.ProtocolError):
        P.decode(P.State, msgpack.packb([1, 2, 3]))


def test_rejects_unknown_version():
    raw = _raw(samples()[1])
    raw[VERSION_FIELD] = 99
    _reject(P.State, raw, VERSION_FIELD)
    del raw[VERSION_FIELD]
    _reject(P.State, raw, VERSION_FIELD)


def test_rejects_missing_field_by_name():
    raw = _raw(samples()[1])
    del raw["v"]
    err = _reject(P.State, raw, "v: missing")
    assert err.field == "v"


def test_rejects_wrong_type_by_name():
    raw = _raw(samples()[0])
    raw["stamp"] = "soon"
    _reject(P.Clock, raw, "stamp")
    raw = _raw(samples()[4])
    raw["degree"] = 3.0
    _reject(P.Trajectory, raw, "degree")


def test_rejects_wrong_array_length():
    raw = _raw(samples()[1])
    raw["p"] = np.zeros(3).tobytes()
    _reject(P.State, raw, "p: expected 2 values")
    raw = _raw(samples()[1])
    raw["size"] = np.zeros(4).tobytes()
    _reject(P.State, raw, "size")
    raw = _raw(samples()[4])
    raw["ctrl"] = np.zeros(5).tobytes()  # not a whole number of 2-D rows
    _reject(P.Trajectory, raw, "ctrl")
    raw["ctrl"] = b"\x00" * 7  # not a whole number of float64s
    _reject(P.Trajectory, raw, "ctrl")


def test_rejects_non_finite():
    raw = _raw(samples()[1])
    raw["p"] = np.array([np.nan, 0.0]).tobytes()
    _reject(P.State, raw, "p")
    raw = _raw(samples()[0])
    raw["stamp"] = math.inf
    _reject(P.Clock, raw, "stamp")
    raw = _raw(samples()[4])
    raw["ctrl"] = np.array([[0, 0], [1, math.inf]], float).tobytes()
    _reject(P.Trajectory, raw, "ctrl")


# 4 and 16 values are checked as Python floats, 18 and 80 with numpy
@pytest.mark.parametrize("rows", [2, 8, 9, 40])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_in_small_and_large_arrays(rows, bad):
    raw = _raw(samples()[4])
    ctrl = np.arange(2.0 * rows).reshape(rows, 2)
    ctrl[rows - 1, 1] = bad
    raw["ctrl"] = ctrl.tobytes()
    _reject(P.Trajectory, raw, "ctrl")
    ctrl[rows - 1, 1] = 0.5
    raw["ctrl"] = ctrl.tobytes()
    out = P.decode(P.Trajectory, msgpack.packb(raw, use_bin_type=True))
    assert out.ctrl.shape == (rows, 2) and out.ctrl.dtype == np.float64
    np.testing.assert_array_equal(out.ctrl, ctrl)
    out.ctrl[0, 0] = 7.0  # a writable copy, not a view of the payload


@pytest.mark.parametrize("n", [4, 360])
def test_scan_allows_inf_in_short_and_long_scans(n):
    raw = _raw(samples()[3])
    r = np.full(n, 2.0, np.float32)
    r[1] = np.inf
    raw["ranges"] = r.tobytes()
    out = P.decode(P.Scan, msgpack.packb(raw, use_bin_type=True))
    assert out.ranges.dtype == np.float32 and np.isinf(out.ranges[1]) and out.ranges[0] == 2.0
    r[2] = np.nan
    raw["ranges"] = r.tobytes()
    _reject(P.Scan, raw, "ranges")


def test_scan_allows_inf_but_not_nan():
    raw = _raw(samples()[3])
    P.decode(P.Scan, msgpack.packb(raw, use_bin_type=True))  # +inf ranges are "no return"
    r = np.full(360, 2.0, np.float32)
    r[7] = np.nan
    raw["ranges"] = r.tobytes()
    _reject(P.Scan, raw, "ranges")


def test_rejects_bad_nested_waypoint_and_enum():
    raw = _raw(samples()[5])
    raw["waypoints"][1]["p"] = np.zeros(1).tobytes()
    _reject(P.Goal, raw, "waypoints[1].p")
    raw = _raw(next(m for m in samples() if isinstance(m, P.Diag)))
    raw["fallback"] = "pray"
    _reject(P.Diag, raw, "fallback")
    raw = _raw(samples()[5])
    raw["waypoints"] = []
    _reject(P.Goal, raw, "waypoints")


def test_state_carries_nothing_that_identifies_the_sender():
    assert set(P.State.FIELDS) == {"stamp", "p", "v", "a", "size"}


def test_keys_and_validation():
    k = P.Keys("t1")
    assert k.odom("r1") == "drho/t1/robot/r1/odom"
    assert k.fleet_state() == "drho/t1/fleet/state"
    assert k.message_type_for(k.traj("r1")) == "Trajectory"
    assert k.message_type_for("drho/t1/alive/r1") is None
    assert k.relative(k.truth()) == "world/truth"
    for bad in ("a/b", "*", "", "x$y", "é"):
        with pytest.raises(P.ProtocolError):
            k.odom(bad)
    with pytest.raises(P.ProtocolError):
        P.Keys("two/levels")


@pytest.mark.parametrize(
    "msg,field",
    [
        (P.State(stamp=1e18, p=[0, 0], v=[0, 0], a=[0, 0], size=[0.2]), "stamp"),
        (P.State(stamp=1.0, p=[1e300, 0], v=[0, 0], a=[0, 0], size=[0.2]), "p"),
        (P.State(stamp=1.0, p=[0, 0], v=[0, 1e3], a=[0, 0], size=[0.2]), "v"),
        (P.State(stamp=1.0, p=[0, 0], v=[0, 0], a=[0, 0], size=[1e6]), "size"),
        (P.State(stamp=1.0, p=[0, 0], v=[0, 0], a=[0, 0], size=[-0.2]), "size"),
        (P.Clock(stamp=1e18), "stamp"),
        (P.Goal(stamp=0.0, waypoints=(P.Waypoint(p=[1e6, 0]),)), "p"),
        (P.Trajectory(stamp=1.0, t0=1.0, dt_knot=1.0, degree=1, ctrl=[[0, 0], [1e300, 0]]), "ctrl"),
    ],
)
def test_well_formed_but_absurd_values_are_rejected_by_name(msg, field):
    # Plausibility: a value no robot can have is as unusable as a malformed one.
    with pytest.raises(P.ProtocolError, match=field):
        P.decode(type(msg), P.encode(msg))
