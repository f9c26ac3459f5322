"""`drho-world inspect FILE [--json]`: a recorded run's metrics (see ``drho_world.metrics``)."""

from __future__ import annotations

import argparse
import json
import sys

# Types the metrics read; other payloads are only counted (and decoded just to count malformed
# ones when the recorder did not leave its own tally, i.e. it was killed).
NEEDED_TYPES = frozenset({"Map", "Truth", "Event", "Diag", "Clock"})


def register(sub) -> None:
    p = sub.add_parser(
        "inspect", help="print a recorded run's metrics",
        description=("Compute a run's metrics (success, collisions, clearance, makespan, path "
                     "ratio, plan timings, message counts) from its MCAP recording."),
    )
    p.add_argument("file", metavar="FILE", help="run recording (.mcap)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=run)


def read_metrics(path: str) -> tuple[dict, str | None]:
    """The metrics dict of a recording and, for a truncated file, why reading stopped early.

    Raises ``NotMcapError`` for a file that is not an MCAP at all.
    """
    from drho_world.mcap_io import NotMcapError, RunFile
    from drho_world.metrics import RunMetrics
    from protocol.errors import ProtocolError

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


def run(args: argparse.Namespace) -> int:
    from drho_world.mcap_io import NotMcapError
    from drho_world.metrics import format_summary

    try:
        out, truncated = read_metrics(args.file)
    except NotMcapError as exc:
        print(f"inspect: {exc}", file=sys.stderr)
        print("inspect: a run file whose recorder was killed is still readable up to its last "
              "chunk, and `drho-world recover IN OUT` rewrites it; this one is not an MCAP "
              "recording at all", file=sys.stderr)
        return 2
    if truncated:
        print(f"inspect: warning: {args.file} is incomplete ({truncated}); the metrics cover "
              "what was written before that. `drho-world recover IN OUT` rewrites it as a "
              "proper file.", file=sys.stderr)
    text = json.dumps(out, indent=2) if args.json else format_summary(out)
    try:
        print(text, flush=True)
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stdout = None
    return 0
