"""drho's wire contract: keys, messages, codec, schemas and the trajectory evaluator.

Imports neither zenoh nor mcap, so both sides (and offline tools) can use it.
"""

from protocol.codec import decode, decode_named, encode
from protocol.errors import ProtocolError
from protocol.keys import Keys
from protocol.messages import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    Clock,
    Debug,
    Diag,
    Event,
    Goal,
    GoalAck,
    ImpairReport,
    Map,
    Obstacle,
    Odom,
    PrepTrace,
    Regions,
    RobotInfo,
    Scan,
    State,
    Trajectory,
    Truth,
    Waypoint,
)
from protocol.trajectory import collocation, evaluate

__all__ = [
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "Clock",
    "Debug",
    "Diag",
    "Event",
    "Goal",
    "GoalAck",
    "ImpairReport",
    "Keys",
    "Map",
    "Obstacle",
    "Odom",
    "PrepTrace",
    "ProtocolError",
    "Regions",
    "RobotInfo",
    "Scan",
    "State",
    "Trajectory",
    "Truth",
    "Waypoint",
    "collocation",
    "decode",
    "decode_named",
    "encode",
    "evaluate",
]
