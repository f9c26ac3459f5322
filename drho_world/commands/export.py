"""`drho-world export RUN.mcap OUT.mcap [--robot NAME]`: a recording Foxglove opens as it is."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "export",
        help="write a run's scene and series as Foxglove-schema channels (MCAP)",
        description=(
            "Read a run recording (raw msgpack channels) and write OUT.mcap with the scene "
            "(obstacles, robot footprints, plans, goals and waypoints, one robot's safe "
            "regions, and its local map and predictions if a live view asked for them during "
            "the run), LiDAR scans with their transforms, per-robot time series (speed, "
            "clearances, latency, solve time, fallbacks) and collisions and goals reached as log "
            "entries, all in Foxglove schemas, log time = sim time: Foxglove opens the file with "
            "no extension (docs/foxglove-layout.json lays it out). Exit status: 0 written; 1 "
            "RUN is incomplete (OUT holds what it had up to the defect); 2 RUN is no recording "
            "or OUT cannot be written."
        ),
    )
    p.add_argument("input", metavar="RUN.mcap", help="run recording (drho-world record)")
    p.add_argument("output", metavar="OUT.mcap", help="MCAP file to write (overwritten)")
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME",
        help="robot whose safe regions (local map, predictions) are drawn (default: the map's "
        "first robot)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_world.foxglove.export import export
    from drho_world.recording.mcap_io import RecordingError

    src, dst = Path(args.input), Path(args.output)
    try:
        if dst.exists() and src.resolve() == dst.resolve():
            print("export: OUT.mcap must differ from RUN.mcap", file=sys.stderr)
            return 2
    except OSError:
        pass
    try:
        res = export(src, dst, robot=args.robot)
    except RecordingError as exc:  # NotMcapError too
        print(f"export: {exc}", file=sys.stderr)
        return 2
    if args.robot is not None and args.robot not in res.robots:
        print(f"export: warning: no robot {args.robot!r} in {src}: no safe regions drawn")
    print(
        f"export: {res.written} messages on {len(res.topics)} topics for {len(res.robots)} "
        f"robots -> {dst} (read {res.messages_read}, {res.malformed} malformed skipped)"
    )
    for reason, n in sorted(res.rejected.items()):
        print(f"export: dropped {n}: {reason}")
    if res.truncated:
        print(
            f"export: error: {src} is incomplete ({res.truncated}); {dst} holds what it had up "
            f"to there. `drho-world recover {src} FIXED.mcap` rewrites it as a complete file.",
            file=sys.stderr,
        )
        return 1
    return 0
