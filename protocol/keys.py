"""Zenoh key expressions of the wire contract (docs/protocol.md), all under ``drho/<ns>/``.

Only strings are built here; nothing imports zenoh.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from protocol.errors import ProtocolError

ROOT = "drho"
DEFAULT_NAMESPACE = "default"

# A namespace or robot name is one key chunk: no '/', no wildcards or Zenoh's special characters.
_CHUNK = re.compile(r"^[A-Za-z0-9_\-.]{1,64}$")


def check_chunk(value: str, what: str) -> str:
    """Return ``value`` if it is one valid key chunk, else raise ProtocolError naming ``what``."""
    if not isinstance(value, str) or not _CHUNK.match(value) or value in (".", ".."):
        raise ProtocolError(
            f"{what}: expected 1-64 characters of [A-Za-z0-9_-.], got {value!r}", field=what
        )
    return value


@dataclass(frozen=True)
class Keys:
    """Key builders for one run's namespace."""

    ns: str = DEFAULT_NAMESPACE

    def __post_init__(self) -> None:
        check_chunk(self.ns, "namespace")

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.ns}"

    def all(self) -> str:
        """Every key of the run (what the recorder subscribes to)."""
        return f"{self.prefix}/**"

    def clock(self) -> str:
        return f"{self.prefix}/clock"

    def world_map(self) -> str:
        return f"{self.prefix}/world/map"

    def truth(self) -> str:
        return f"{self.prefix}/world/truth"

    def events(self) -> str:
        return f"{self.prefix}/world/events"

    def fleet_state(self) -> str:
        return f"{self.prefix}/fleet/state"

    def robot(self, name: str, leaf: str) -> str:
        check_chunk(name, "robot name")
        return f"{self.prefix}/robot/{name}/{leaf}"

    def odom(self, name: str) -> str:
        return self.robot(name, "odom")

    def scan(self, name: str) -> str:
        return self.robot(name, "scan")

    def traj(self, name: str) -> str:
        return self.robot(name, "traj")

    def goal(self, name: str) -> str:
        return self.robot(name, "goal")

    def goal_ack(self, name: str) -> str:
        """The agent's answer to a goal, and the goal it plans to (the world follows it)."""
        return self.robot(name, "goal_ack")

    def diag(self, name: str) -> str:
        return self.robot(name, "diag")

    def regions(self, name: str) -> str:
        """The agent's safe regions of each cycle (``Regions``), right after its diag."""
        return self.robot(name, "regions")

    def debug(self, name: str) -> str:
        """What the agent plans around (``Debug``), only while its debug token is declared."""
        return self.robot(name, "debug")

    def debug_token(self, name: str, viewer: str | None = None) -> str:
        """Liveliness token a viewer declares while it watches robot ``name``: its agent then
        publishes ``Debug`` on ``debug(name)``. ``viewer`` (one chunk, e.g. the session's id)
        keeps two viewers' tokens apart, so one leaving does not end the other's."""
        check_chunk(name, "robot name")
        if viewer is None:
            return f"{self.prefix}/debug/{name}"
        check_chunk(viewer, "viewer")
        return f"{self.prefix}/debug/{name}/{viewer}"

    def debug_tokens(self, name: str) -> str:
        """Every viewer's debug token for robot ``name`` (what its agent watches)."""
        return self.debug_token(name) + "/**"

    def prep(self, name: str) -> str:
        """The agent's preparation builds (``PrepTrace``), for replay."""
        return self.robot(name, "prep")

    def impair(self, name: str | None = None) -> str:
        """A receiver's impairment report: an agent's, or the world's (``name`` None)."""
        return f"{self.prefix}/world/impair" if name is None else self.robot(name, "impair")

    def alive(self, name: str) -> str:
        """Liveliness token an agent declares while it runs."""
        check_chunk(name, "robot name")
        return f"{self.prefix}/alive/{name}"

    def alive_all(self) -> str:
        return f"{self.prefix}/alive/*"

    def ready(self, what: str) -> str:
        """Liveliness token of a helper process once it is ready (e.g. ``recorder``)."""
        check_chunk(what, "ready name")
        return f"{self.prefix}/ready/{what}"

    def relative(self, key: str) -> str:
        """``key`` without the ``drho/<ns>/`` prefix, e.g. ``robot/a/odom`` (the MCAP topic)."""
        p = self.prefix + "/"
        if not key.startswith(p):
            raise ProtocolError(f"key {key!r} is not under {p}", field="key")
        return key[len(p) :]

    def message_type_for(self, key: str) -> str | None:
        """Name of the message type carried on ``key`` (None for a key outside the contract)."""
        return message_type_for_relative(self.relative(key))


_RELATIVE_TYPES = {
    "clock": "Clock",
    "world/map": "Map",
    "world/truth": "Truth",
    "world/events": "Event",
    "fleet/state": "State",
    "world/impair": "ImpairReport",
}
_ROBOT_TYPES = {
    "odom": "Odom",
    "scan": "Scan",
    "traj": "Trajectory",
    "goal": "Goal",
    "goal_ack": "GoalAck",
    "diag": "Diag",
    "regions": "Regions",
    "debug": "Debug",
    "prep": "PrepTrace",
    "impair": "ImpairReport",
}


def message_type_for_relative(rel: str) -> str | None:
    """Message type name for a namespace-relative key such as ``robot/a/traj``."""
    if rel in _RELATIVE_TYPES:
        return _RELATIVE_TYPES[rel]
    parts = rel.split("/")
    if len(parts) == 3 and parts[0] == "robot":
        return _ROBOT_TYPES.get(parts[2])
    return None
