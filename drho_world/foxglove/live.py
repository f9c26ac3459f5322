"""The live view's runtime: a Zenoh session's fleet messages served through the Foxglove SDK's
WebSocket server, with sim time as the server's time.

It must never stall the fleet, so the Zenoh callbacks only copy the payload into a bounded
queue (when full the oldest entry is dropped and counted) and return; one worker thread decodes,
converts (``scene.SceneBuilder``) and logs. Logging never waits for a client: the SDK keeps a
bounded backlog per client and drops its oldest message. Scans, the bulk of the traffic, are
neither decoded nor converted while no client subscribes to that robot's scan topic, and only
the latest plan of each robot is decoded when the scene is next drawn.

Safe regions, local map and predictions are drawn for one robot, the picked one: ``--robot`` at
start (else the map's first), then the server parameter ``robot`` (Foxglove's Parameters panel)
switches it while the view runs. Only that robot's ``regions`` key is subscribed to (every
robot's regions were ~5 KB a cycle each). While a client subscribes to its local map or
predictions topic, the view declares the robot's debug token (``Keys.debug_token``), and only
then does its agent build and send ``Debug`` (at most 5 Hz): nobody watching costs nothing.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque

from foxglove.websocket import ServerListener

from protocol.errors import ProtocolError
from protocol.keys import Keys, message_type_for_relative

log = logging.getLogger(__name__)

# Leaves of robot/<name>/<leaf> the view subscribes to for every robot (never odom, clock or
# fleet/state), and for the picked robot only.
ROBOT_LEAVES = ("traj", "scan", "diag", "goal_ack", "goal")
PICKED_LEAVES = ("regions", "debug")
WATCH_CHECK_S = 0.1  # wall s between checks whether a client looks at the debug topics
QUEUE_SIZE = 4096
POLL_S = 0.01
ROBOT_PARAMETER = "robot"


class View:
    """Serves ``keys``' fleet heard on ``session`` on a Foxglove WebSocket server."""

    def __init__(
        self,
        session,
        keys: Keys,
        *,
        host: str = "127.0.0.1",
        port: int = 8765,
        robot: str | None = None,
        scene_period_s: float = 1.0 / 15.0,
        queue_size: int = QUEUE_SIZE,
    ) -> None:
        self.session = session
        self.keys = keys
        self.host = host
        self.port = port
        self.robot = robot
        self.scene_period_s = scene_period_s
        self._q: deque = deque()
        self._q_max = int(queue_size)
        self._q_lock = threading.Lock()
        self.dropped = 0  # queue overflow: oldest entries dropped
        self.malformed: Counter[str] = Counter()  # key -> payloads that failed to decode
        self.errors = 0  # conversions that raised (logged, the worker goes on)
        self.handled = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._subs: list = []
        self._server = None
        self._sink = None
        self._builder = None
        self._pending_robot: list[str | None] = []  # set from the server's thread
        self._last_time_ns = -1
        self._last_log = 0.0
        self._put_kind = None
        self._plans: dict[str, bytes] = {}  # relative key -> latest undecoded trajectory
        # The picked robot's subscriptions (regions, debug) and debug token, and for whom.
        self._picked_subs: list = []
        self._picked_for: str | None = None
        self._token = None
        self._token_for: str | None = None
        self._viewer_id: str | None = None
        self._watch_t = 0.0

    # -- start and stop ------------------------------------------------------------------
    def start(self) -> int:
        """Start the server and subscribe; return the port the server listens on."""
        import foxglove
        from foxglove.websocket import Capability

        from drho_world.foxglove.scene import SceneBuilder
        from drho_world.foxglove.sink import Sink

        ctx = foxglove.Context()
        self._builder = SceneBuilder(robot=self.robot, scene_period_s=self.scene_period_s)
        self._sink = Sink(ctx)
        self._server = foxglove.start_server(
            name=f"drho {self.keys.ns}",
            host=self.host,
            port=self.port,
            capabilities=[Capability.Time, Capability.Parameters],
            server_listener=_Listener(self),
            context=ctx,
        )
        self._advertise_debug()
        self._viewer_id = str(self.session.info.zid())
        self._thread = threading.Thread(target=self._run, name="view-worker", daemon=True)
        self._thread.start()
        import zenoh

        self._put_kind = zenoh.SampleKind.PUT
        k = self.keys
        keys = [k.world_map(), k.truth(), k.events()]
        keys += [f"{k.prefix}/robot/*/{leaf}" for leaf in ROBOT_LEAVES]
        for key in keys:
            self._subs.append(self.session.declare_subscriber(key, self._on_sample))
        return self._server.port

    def _advertise_debug(self) -> None:
        """Advertise the local map and predictions topics before any Debug exists: a client
        subscribing to them is what makes the view ask for Debug."""
        from foxglove.messages import SceneUpdate

        from drho_world.foxglove.scene import DEBUG_TOPICS, Out

        for topic in DEBUG_TOPICS:
            self._sink.channel(Out(topic, SceneUpdate(), 0))

    def _follow_picked(self) -> None:
        """Subscribe to the picked robot's regions and debug keys (once per pick), and hold its
        debug token while a client subscribes to a debug topic (worker thread)."""
        if self.session is None or self._builder is None:
            return
        name = self._builder.region_robot
        changed = name != self._picked_for
        if changed:
            self._undeclare(self._picked_subs)
            self._picked_for = name
            if name is not None:
                for leaf in PICKED_LEAVES:
                    key = self.keys.robot(name, leaf)
                    self._picked_subs.append(self.session.declare_subscriber(key, self._on_sample))
        now = time.monotonic()
        if not changed and now - self._watch_t < WATCH_CHECK_S:
            return
        self._watch_t = now
        want = name if name is not None and self.watching_debug() else None
        if want != self._token_for:
            if self._token is not None:
                self._undeclare([self._token])
                self._token = None
            if want is not None:
                key = self.keys.debug_token(want, self._viewer_id)
                self._token = self.session.liveliness().declare_token(key)
            self._token_for = want

    def watching_debug(self) -> bool:
        """Whether a client subscribes to the local map or predictions topic."""
        from drho_world.foxglove.scene import DEBUG_TOPICS

        return any(self._sink.subscribed(t) for t in DEBUG_TOPICS)

    @staticmethod
    def _undeclare(items: list) -> None:
        for s in items:
            try:
                s.undeclare()
            except Exception as exc:  # the session may be closed already
                log.debug("view: undeclare: %s", exc)
        items.clear()

    def close(self) -> None:
        """Unsubscribe, stop the worker and the server (idempotent)."""
        self._undeclare(self._subs)
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None
        self._undeclare(self._picked_subs)
        if self._token is not None:
            self._undeclare([self._token])
            self._token = None
        if self._server is not None:
            self._server.stop()
            self._server = None

    # -- the Zenoh side: enqueue only ----------------------------------------------------
    def _on_sample(self, sample) -> None:
        if sample.kind != self._put_kind:
            return
        item = (str(sample.key_expr), sample.payload.to_bytes())
        with self._q_lock:
            if len(self._q) >= self._q_max:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)

    def enqueue(self, key: str, data: bytes) -> None:
        """What the Zenoh callback does, for callers without a sample (tests, replays)."""
        with self._q_lock:
            if len(self._q) >= self._q_max:
                self._q.popleft()
                self.dropped += 1
            self._q.append((key, data))

    # -- the worker ----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop.is_set():
            with self._q_lock:
                batch = list(self._q)
                self._q.clear()
            self._apply_robot_choice()
            self._follow_picked()
            for key, data in batch:
                try:
                    self._handle(key, data)
                except Exception as exc:  # one bad message must not end the view
                    self.errors += 1
                    self._rate_limited(f"view: converting {key} failed: {exc!r}")
            if not batch:
                time.sleep(POLL_S)

    def _handle(self, key: str, data: bytes) -> None:
        from drho_world.foxglove.scene import scan_topic

        try:
            rel = self.keys.relative(key)
        except ProtocolError:
            return
        type_name = message_type_for_relative(rel)
        if type_name is None:
            return
        if type_name == "Scan" and not self._sink.wants(scan_topic(rel.split("/")[1])):
            return  # nobody looks at it: not even decoded
        if type_name == "Trajectory":
            self._plans[rel] = data  # latest wins: decoded only when the scene is drawn
            return
        msg = self._decode(rel, type_name, data)
        if msg is None:
            return
        if type_name == "Truth" and self._plans and self._builder.due(msg.stamp):
            plans, self._plans = self._plans, {}
            for plan_key, plan_data in plans.items():
                plan = self._decode(plan_key, "Trajectory", plan_data)
                if plan is not None:
                    self._builder.add(plan_key, plan)
        rejected = self._builder.rejected.total()
        outs = self._builder.add(rel, msg)
        if self._builder.rejected.total() != rejected:
            self._rate_limited(f"view: dropped unusable input on {rel}: {self._rejections()}")
        if type_name == "Truth":
            ns = round(msg.stamp * 1e9)
            if ns != self._last_time_ns:
                self._last_time_ns = ns
                self._server.broadcast_time(ns)
        if outs:
            self._sink.log(outs)

    def _decode(self, rel: str, type_name: str, data: bytes):
        from protocol import codec

        try:
            msg = codec.decode_named(type_name, data)
        except ProtocolError as exc:
            self.malformed[rel] += 1
            self._rate_limited(f"view: dropped a malformed message on {rel}: {exc}")
            return None
        self.handled += 1
        return msg

    def _rejections(self) -> str:
        return ", ".join(f"{n} {why}" for why, n in sorted(self._builder.rejected.items()))

    def _rate_limited(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_log >= 1.0:
            self._last_log = now
            log.warning(text)

    # -- the picked robot: its regions, local map and predictions are drawn ---------------
    def request_robot(self, name: str | None) -> None:
        """Switch the picked robot to ``name`` (thread-safe; applied by the worker)."""
        with self._q_lock:
            self._pending_robot.append(name)

    def _apply_robot_choice(self) -> None:
        with self._q_lock:
            choice = self._pending_robot[-1:] if self._pending_robot else None
            self._pending_robot.clear()
        if choice:
            self.robot = choice[0]
            self._builder.set_region_robot(choice[0])

    @property
    def region_robot(self) -> str | None:
        return self._builder.region_robot if self._builder else self.robot

    def stats(self) -> str:
        bad = sum(self.malformed.values())
        rejected = sum(self._builder.rejected.values()) if self._builder else 0
        return (
            f"view: {self.handled} messages converted, {self._sink.logged if self._sink else 0} "
            f"logged, {self.dropped} dropped (queue full), {bad} malformed, {rejected} "
            f"rejected, {self.errors} conversion errors"
        )


class _Listener(ServerListener):
    """The server's callbacks: the ``robot`` parameter (the picked robot, whose regions, local
    map and predictions are drawn); the rest keep ``ServerListener``'s defaults."""

    def __init__(self, view: View) -> None:
        self.view = view

    def _param(self):
        import foxglove

        return foxglove.Parameter(ROBOT_PARAMETER, value=self.view.region_robot or "")

    def on_get_parameters(self, client, param_names, request_id=None):
        if param_names and ROBOT_PARAMETER not in param_names:
            return []
        return [self._param()]

    def on_set_parameters(self, client, parameters, request_id=None):
        for p in parameters:
            if p.name == ROBOT_PARAMETER:
                value = p.get_value()
                if isinstance(value, str):
                    self.view.request_robot(value or None)
                    return [foxglove_parameter(value)]
        return [self._param()]


def foxglove_parameter(value: str):
    import foxglove

    return foxglove.Parameter(ROBOT_PARAMETER, value=value)
