"""`drho-world inspect FILE [--json]`: a recorded run's metrics (``recording.metrics``)."""

from __future__ import annotations

import argparse
import json
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "inspect",
        help="print a recorded run's metrics",
        description=(
            "Compute a run's metrics (success, collisions, clearance, makespan, path "
            "ratio, plan timings, message counts) from its MCAP recording."
        ),
    )
    p.add_argument("file", metavar="FILE", help="run recording (.mcap)")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_world.recording.mcap_io import NotMcapError
    from drho_world.recording.metrics import format_summary
    from drho_world.recording.report import read_metrics

    try:
        out, truncated = read_metrics(args.file)
    except NotMcapError as exc:
        print(f"inspect: {exc}", file=sys.stderr)
        print(
            "inspect: a run file whose recorder was killed is still readable up to its last "
            "chunk, and `drho-world recover IN OUT` rewrites it; this one is not an MCAP "
            "recording at all",
            file=sys.stderr,
        )
        return 2
    if truncated:
        print(
            f"inspect: warning: {args.file} is incomplete ({truncated}); the metrics cover "
            "what was written before that. `drho-world recover IN OUT` rewrites it as a "
            "proper file.",
            file=sys.stderr,
        )
    text = json.dumps(out, indent=2) if args.json else format_summary(out)
    try:
        print(text, flush=True)
    except BrokenPipeError:  # e.g. piped into `head`
        sys.stdout = None
    return 0
