"""A recording's metrics: read an MCAP run file and feed its messages to ``metrics.RunMetrics``."""

from __future__ import annotations

from drho_world.recording.mcap_io import NotMcapError, RunFile
from drho_world.recording.metrics import RunMetrics
from protocol.errors import ProtocolError

# Types the metrics read; other payloads are only counted (and decoded just to count malformed
# ones when the recorder did not leave its own tally, i.e. it was killed).
NEEDED_TYPES = frozenset({"Map", "Truth", "Event", "Diag", "Clock"})


def read_metrics(path: str) -> tuple[dict, str | None]:
    """The metrics dict of a recording and, for a truncated file, why reading stopped early.

    Raises ``NotMcapError`` for a file that is not an MCAP at all.
    """
    run = RunFile(path)
    stats = run.recorder_stats()
    acc = RunMetrics()
    if stats is not None:
        acc.malformed_override = sum(int(v) for v in stats["malformed"].values())
    for m in run.messages():
        if m.type_name is None or (stats is not None and m.type_name not in NEEDED_TYPES):
            acc.add_undecoded(m.key)
            continue
        try:
            msg = m.decode()
        except ProtocolError:
            msg = None
        acc.add(m.key, msg)
    if not run.header_seen:
        raise NotMcapError(f"{path}: unreadable MCAP ({run.truncated})")
    return acc.result(), run.truncated


def inspect_file(path: str) -> dict:
    """The metrics dict of a recording (a truncated file gives the metrics of what it holds).

    Raises ``NotMcapError`` for a file that is not an MCAP at all.
    """
    return read_metrics(path)[0]
