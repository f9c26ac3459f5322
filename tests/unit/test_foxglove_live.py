"""The live view's hand-off and worker step (drho_world.foxglove.live) without Zenoh or a server:
a bounded drop-oldest queue, malformed input counted, sim time as server time, scans skipped
while nobody watches them."""

from __future__ import annotations

import foxglove
import numpy as np

from drho_world.foxglove.live import View
from drho_world.foxglove.scene import SceneBuilder, scan_topic
from drho_world.foxglove.sink import Sink
from protocol import Keys, encode
from protocol.messages import Scan
from tests.unit.test_foxglove_scene import a_map, a_truth


class _Server:
    def __init__(self) -> None:
        self.times: list[int] = []

    def broadcast_time(self, ns: int) -> None:
        self.times.append(ns)


def _view(queue_size: int = 4096) -> View:
    v = View(None, Keys("unit"), queue_size=queue_size)
    v._builder = SceneBuilder(scene_period_s=0.05)
    v._sink = Sink(foxglove.Context())  # a context without sinks: logging goes nowhere
    v._server = _Server()
    return v


def test_a_full_queue_drops_its_oldest_entries_and_counts_them():
    v = _view(queue_size=3)
    for i in range(5):
        v.enqueue(f"drho/unit/k{i}", b"x")
    assert v.dropped == 2
    assert [k for k, _ in v._q] == ["drho/unit/k2", "drho/unit/k3", "drho/unit/k4"]


def test_malformed_and_foreign_payloads_are_counted_and_dropped():
    v = _view()
    keys = Keys("unit")
    v._handle(keys.truth(), b"\x93not msgpack")
    v._handle(keys.diag("b1"), encode(a_truth(0.0)))  # a Truth where a Diag belongs
    v._handle("drho/other/world/truth", encode(a_truth(0.0)))  # another namespace: ignored
    v._handle(keys.prefix + "/custom/thing", b"\x01")  # outside the contract: ignored
    assert dict(v.malformed) == {"world/truth": 1, "robot/b1/diag": 1}
    assert v.handled == 0 and v._server.times == []


def test_truth_sets_the_server_time_to_sim_time_and_logs_the_scene():
    v = _view()
    keys = Keys("unit")
    v._handle(keys.world_map(), encode(a_map()))
    v._handle(keys.truth(), encode(a_truth(1.5)))
    v._handle(keys.truth(), encode(a_truth(1.5)))  # the same time is not sent again
    v._handle(keys.truth(), encode(a_truth(1.52)))
    assert v._server.times == [1_500_000_000, 1_520_000_000]
    assert "/fleet/robots" in v._sink.topics and v._sink.logged > 0


def test_scans_are_not_converted_while_nobody_subscribes():
    v = _view()
    keys = Keys("unit")
    scan = Scan(
        stamp=0.1,
        dt=1e-3,
        angle_min=0.0,
        angle_inc=0.1,
        range_min=0.1,
        range_max=5.0,
        ranges=np.ones(8, np.float32),
    )
    v._handle(keys.scan("d1"), encode(scan))  # the first one advertises the channel
    assert scan_topic("d1") in v._sink.topics and v.handled == 1
    v._handle(keys.scan("d1"), encode(scan))
    assert v.handled == 1  # no subscriber: skipped before decoding


def test_the_region_robot_is_switched_by_the_worker():
    v = _view()
    v._handle(Keys("unit").world_map(), encode(a_map()))
    assert v.region_robot == "b1"
    v.request_robot("f1")
    v._apply_robot_choice()
    assert v.region_robot == "f1" and v._builder.region_robot == "f1"


def test_only_the_latest_plan_is_decoded_when_the_scene_is_drawn():
    from protocol.messages import Trajectory

    v = _view()
    keys = Keys("unit")
    v._handle(keys.world_map(), encode(a_map()))
    v._handle(keys.truth(), encode(a_truth(0.0)))
    handled = v.handled
    for x in (1.0, 2.0, 3.0):
        ctrl = np.array([[x, 0.0], [x + 1, 0.0], [x + 2, 0.0], [x + 3, 0.0]])
        plan = Trajectory(stamp=0.01, t0=0.01, dt_knot=0.5, degree=3, ctrl=ctrl)
        v._handle(keys.traj("b1"), encode(plan))
    v._handle(keys.traj("f1"), b"\x93garbage")
    assert v.handled == handled  # held back, undecoded
    v._handle(keys.truth(), encode(a_truth(0.02)))  # not due yet: still held
    assert v.handled == handled + 1
    v._handle(keys.truth(), encode(a_truth(0.1)))
    assert v.handled == handled + 3  # the truth, the latest plan of b1; f1's is malformed
    assert v.malformed["robot/f1/traj"] == 1
    assert v._builder._robots["b1"].traj.ctrl[0][0] == 3.0


def test_unusable_input_is_counted_and_logged(caplog):
    v = _view()
    t = a_truth(0.0)
    t.yaw = np.zeros(1)  # decodes, but its arrays disagree
    with caplog.at_level("WARNING"):
        v._handle(Keys("unit").truth(), encode(t))
    assert v._builder.rejected["truth: arrays of different lengths"] == 1
    assert "arrays of different lengths" in caplog.text


class _Declared:
    def __init__(self, log: list, key: str) -> None:
        self.log, self.key = log, key
        log.append(("declare", key))

    def undeclare(self) -> None:
        self.log.append(("undeclare", self.key))


class _Session:
    """What the view asks of a Zenoh session for the picked robot, recorded in ``log``."""

    def __init__(self) -> None:
        self.log: list = []

    def declare_subscriber(self, key, _cb):
        return _Declared(self.log, key)

    def liveliness(self):
        return self

    def declare_token(self, key):
        return _Declared(self.log, "token " + key)


def test_the_picked_robot_alone_is_subscribed_and_its_token_held_while_watched():
    v = _view()
    v.session = _Session()
    v._viewer_id = "v1"
    v._advertise_debug()  # the debug topics exist before any Debug does
    assert {"/fleet/local_map", "/fleet/predictions"} <= set(v._sink.topics)
    v._follow_picked()
    assert v.session.log == []  # no map yet: nobody picked
    v._handle(Keys("unit").world_map(), encode(a_map()))
    v._follow_picked()
    assert v.session.log == [
        ("declare", "drho/unit/robot/b1/regions"),
        ("declare", "drho/unit/robot/b1/debug"),
    ]
    assert not v.watching_debug()  # no client: no token, so the agent sends no Debug
    v.session.log.clear()
    v.watching_debug = lambda: True
    v._watch_t = -1.0
    v._follow_picked()
    assert v.session.log == [("declare", "token drho/unit/debug/b1/v1")]
    v.session.log.clear()
    v.request_robot("f1")
    v._apply_robot_choice()
    v._follow_picked()
    assert v.session.log == [
        ("undeclare", "drho/unit/robot/b1/regions"),
        ("undeclare", "drho/unit/robot/b1/debug"),
        ("declare", "drho/unit/robot/f1/regions"),
        ("declare", "drho/unit/robot/f1/debug"),
        ("undeclare", "token drho/unit/debug/b1/v1"),
        ("declare", "token drho/unit/debug/f1/v1"),
    ]
    v.session.log.clear()
    v.watching_debug = lambda: False  # the client went away
    v._watch_t = -1.0
    v._follow_picked()
    assert v.session.log == [("undeclare", "token drho/unit/debug/f1/v1")]
