"""`drho-world plot FILE.mcap -o OUT.png`: the paper's figure types from a recorded run."""

from __future__ import annotations

import argparse
import sys

KIND_CHOICES = ("paths", "xyt", "velocity", "regions", "modes", "all")


def register(sub) -> None:
    p = sub.add_parser(
        "plot",
        help="draw a recorded run: paths, x-y-t, velocity, safe regions",
        description=(
            "Draw figures from a run recording: paths in the plane with obstacles "
            "(starts as circles, goals as triangles), x-y against time in 3D, velocity "
            "per axis, one plan cycle's safe regions (--kind regions --robot NAME "
            "--at T), or paths coloured by planner mode (--kind modes [--robot NAME]). "
            "--kind all writes OUT-<kind>.png for each. Needs matplotlib "
            "(pip install 'drho[plot]')."
        ),
    )
    p.add_argument("file", metavar="FILE.mcap", help="run recording")
    p.add_argument("-o", "--out", required=True, metavar="OUT.png", help="image to write")
    p.add_argument(
        "--kind", choices=KIND_CHOICES, default="paths", help="figure type (default: paths)"
    )
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME",
        help="robot for --kind regions (default: the first with regions) and modes (default: all)",
    )
    p.add_argument(
        "--at",
        type=float,
        default=None,
        metavar="T",
        help="sim time (s) of the plan cycle for --kind regions (default: of the "
        "cycles with obstacle halfspaces, the one with the most neighbour "
        "halfspaces)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_world.recording.mcap_io import RecordingError
    from drho_world.recording.plot import plot_file

    try:
        written, skipped = plot_file(args.file, args.out, args.kind, robot=args.robot, at_s=args.at)
    except RecordingError as exc:  # PlotError, NotMcapError
        print(f"plot: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"plot: cannot write {args.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    for path in written:
        print(f"plot: wrote {path}")
    for kind, why in skipped.items():
        print(f"plot: skipped {kind}: {why}")
    return 0 if written else 2
