"""The picked robot's ``Debug`` (local map shapes, predictions of the neighbours) and
``Regions`` on the wire, and the agent's conversion of its map and tracks into them."""

from __future__ import annotations

import numpy as np
import pytest

from drho_agent.core import debug_message
from drho_agent.tracking.association import Tracker
from protocol import Debug, Diag, Keys, ProtocolError, Regions, State, decode, encode
from protocol.geometry import (
    Box,
    Circle,
    ConvexPolygon,
    Triangle,
    from_message,
    signed_distance,
    to_message,
)
from protocol.messages import MAX_POLYGON_PTS


def test_regions_and_debug_have_their_own_keys_and_diag_no_regions():
    keys = Keys("unit")
    assert keys.message_type_for(keys.regions("a")) == "Regions"
    assert keys.message_type_for(keys.debug("a")) == "Debug"
    assert keys.debug_token("a") == "drho/unit/debug/a"
    assert keys.debug_token("a", "v1") == "drho/unit/debug/a/v1"
    assert keys.debug_tokens("a") == "drho/unit/debug/a/**"
    assert keys.message_type_for(keys.debug_token("a")) is None  # a token, not a message
    assert not any(name.startswith("region_") for name in Diag.FIELDS)
    with pytest.raises(ProtocolError):
        keys.debug_token("a", "no/slash")


def test_regions_round_trip():
    r = Regions(
        stamp=1.0,
        cycle=25,
        region_t=np.array([1.0, 1.1]),
        region_counts=np.array([1, 2], np.int32),
        region_ab=np.ones((3, 3), np.float32),
        region_src=np.array([0, 1, 2], np.uint8),
    )
    back = decode(Regions, encode(r))
    assert back.cycle == 25 and back.region_counts.tolist() == [1, 2]
    assert back.region_ab.dtype == np.float32 and back.region_ab.shape == (3, 3)


@pytest.mark.parametrize(
    "shape",
    [
        Circle(np.array([1.0, 2.0]), 0.3),
        Box(np.array([-1.0, 0.5]), np.array([0.4, 0.1]), 0.7),
        Triangle(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])),
        ConvexPolygon(np.array([[0.0, 0.0], [2.0, 0.0], [2.5, 1.0], [1.0, 2.0], [-0.5, 1.0]])),
    ],
)
def test_map_shapes_become_obstacle_records_and_back(shape):
    rec = to_message(shape)
    msg = Debug(stamp=0.5, obstacles=(rec,))
    (back,) = decode(Debug, encode(msg)).obstacles
    model = from_message(back)
    pts = np.random.default_rng(0).uniform(-3.0, 3.0, (50, 2))
    for p in pts:
        assert signed_distance(model, p) == pytest.approx(signed_distance(shape, p), abs=1e-9)


def test_a_polygon_beyond_the_record_limit_keeps_a_convex_subset():
    a = np.linspace(0.0, 2.0 * np.pi, 100, endpoint=False)
    big = ConvexPolygon(np.column_stack([np.cos(a), np.sin(a)]))
    rec = to_message(big)
    assert rec.kind == "polygon" and len(rec.pts) == MAX_POLYGON_PTS
    decode(Debug, encode(Debug(stamp=0.0, obstacles=(rec,))))  # within the wire's bounds


def _tracks(n: int):
    tracker = Tracker()
    for k in range(8):
        t = 0.04 * k
        states = [
            State(
                stamp=t,
                p=np.array([2.0 * i + 0.5 * t, 1.0]),
                v=np.array([0.5, 0.0]),
                a=np.zeros(2),
                size=np.array([0.1 + 0.05 * i]),
            )
            for i in range(n)
        ]
        tracker.update(states, t)
    return tracker.tracks


def test_debug_message_predicts_each_neighbour_at_the_sample_times():
    tracks = _tracks(3)
    times = 0.28 + 0.1 * np.arange(6)
    shapes = [Circle(np.array([3.0, 3.0]), 0.5), Box(np.zeros(2), np.array([1.0, 0.2]))]
    msg = debug_message(0.28, 7, shapes, tracks, times, np.zeros(2))
    back = decode(Debug, encode(msg))
    assert back.cycle == 7 and [o.kind for o in back.obstacles] == ["circle", "box"]
    pred = back.predictions()
    assert pred.shape == (3, 6, 2)
    order = np.argsort(pred[:, 0, 0])
    assert back.pred_r[order] == pytest.approx([0.1, 0.15, 0.2])
    # Constant velocity 0.5 m/s along +x: the prediction follows it.
    for i, j in enumerate(order):
        want = np.column_stack([2.0 * i + 0.5 * times, np.ones(6)])
        assert pred[j] == pytest.approx(want, abs=0.02)


def test_debug_message_without_neighbours_or_map():
    msg = decode(Debug, encode(debug_message(1.0, 0, (), (), np.arange(3.0), np.zeros(2))))
    assert msg.obstacles == () and msg.predictions().shape == (0, 0, 2)


def test_predictions_that_do_not_fill_n_by_k_are_refused():
    msg = Debug(stamp=0.0, pred_t=np.arange(3.0), pred_p=np.zeros((5, 2)), pred_r=np.ones(2))
    with pytest.raises(ProtocolError, match="pred_p"):
        decode(Debug, encode(msg)).predictions()
