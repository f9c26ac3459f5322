"""A run recording as an MCAP file of Foxglove-schema channels (``drho-world export``).

Reads RUN's raw msgpack channels in file order, turns them into the scene, scans, transforms,
series and log of ``scene.SceneBuilder`` (every truth sample: no throttling) and writes those
with the Foxglove SDK's MCAP writer, log time = sim time. The raw channels are not copied: they
stay the source of truth in RUN.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from drho_world.recording.mcap_io import NotMcapError, RecordingError, RunFile
from protocol.errors import ProtocolError

# Keys the scene reads; the rest of a recording (odom, fleet/state, clock) is skipped unread.
_LEAVES = frozenset({"traj", "scan", "diag", "regions", "debug", "goal_ack", "goal"})
_WORLD = frozenset({"world/map", "world/truth", "world/events"})


def wanted(key: str) -> bool:
    """Whether the scene uses messages on namespace-relative ``key``."""
    if key in _WORLD:
        return True
    parts = key.split("/")
    return len(parts) == 3 and parts[0] == "robot" and parts[2] in _LEAVES


@dataclass
class ExportResult:
    messages_read: int = 0
    malformed: int = 0
    written: int = 0
    topics: list[str] = field(default_factory=list)
    robots: list[str] = field(default_factory=list)
    rejected: dict[str, int] = field(default_factory=dict)
    truncated: str | None = None  # why reading RUN stopped early (None: it was complete)


def export(src: str | Path, dst: str | Path, robot: str | None = None) -> ExportResult:
    """Write ``src``'s scene to ``dst`` (overwritten). ``robot``: whose safe regions (and local
    map and predictions, if a viewer asked for them during the run) to draw.

    Raises ``NotMcapError`` when ``src`` is not a readable recording, ``RecordingError`` when
    ``dst`` cannot be written.
    """
    import foxglove

    from drho_world.foxglove.scene import SceneBuilder
    from drho_world.foxglove.sink import Sink

    run = RunFile(src)
    builder = SceneBuilder(robot=robot, scene_period_s=0.0)
    res = ExportResult()
    ctx = foxglove.Context()
    try:
        writer = foxglove.open_mcap(str(dst), allow_overwrite=True, context=ctx)
    except Exception as exc:  # the SDK raises its own error types for I/O failures
        raise RecordingError(f"{dst}: cannot write: {exc}") from None
    sink = Sink(ctx)
    try:
        for m in run.messages(keys=wanted):
            res.messages_read += 1
            try:
                msg = m.decode()
            except ProtocolError:
                res.malformed += 1
                continue
            sink.log(builder.add(m.key, msg))
    finally:
        writer.close()
    if not run.header_seen:
        Path(dst).unlink(missing_ok=True)
        raise NotMcapError(f"{src}: unreadable MCAP ({run.truncated})")
    res.written = sink.logged
    res.topics = sink.topics
    res.robots = builder.robots
    res.rejected = dict(builder.rejected)
    res.truncated = run.truncated
    return res
