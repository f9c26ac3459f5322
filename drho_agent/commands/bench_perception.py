"""``drho-agent bench-perception``: the local map built from simulated scans vs ground truth."""

from __future__ import annotations

import argparse
import json

from drho_agent.commands import HelpFormatter


def register(sub) -> None:
    p = sub.add_parser(
        "bench-perception",
        help="score perception + local map against ground truth on built-in scenes",
        description=(
            "Drives a robot at top speed along a scripted path through each scene, casts its "
            "LiDAR with the world's own ray caster (motion-distorted, ray by ray), builds the "
            "local map from the scans and the agent's odometry, and prints per scene, method, "
            "noise and motion compensation: coverage (fraction of the seen true obstacle area "
            "inside mapped shapes), excess (mapped area outside true obstacles / seen true "
            "area), false and missed obstacles, per-scan time p50/p95 (ms) and map size."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--scenario",
        nargs="+",
        default=None,
        metavar="NAME",
        help="scenes to run (intersection, field, clutter; default: all)",
    )
    p.add_argument(
        "--method",
        choices=("paper", "lsq", "both"),
        default="both",
        help="shape detection method(s)",
    )
    p.add_argument(
        "--noise",
        type=float,
        nargs="+",
        default=None,
        metavar="SIGMA",
        help="LiDAR range noise sigma(s), m (default: 0 and 0.01)",
    )
    p.add_argument(
        "--robot",
        choices=("disc", "burger"),
        default="disc",
        help="robot and LiDAR: disc 1 m/s, 360 rays, 5 m, 10 Hz; burger 0.22 m/s, "
        "360 rays, 3.5 m, 5 Hz",
    )
    p.add_argument(
        "--compensation",
        choices=("ray", "cluster"),
        default="ray",
        help="motion compensation when on: every ray placed with the pose at its "
        "own time, or each cluster with the pose at its median ray time "
        "(the paper)",
    )
    p.add_argument(
        "--odom-noise",
        type=float,
        default=0.0,
        metavar="SIGMA",
        help="odometry noise sigma (m, and rad for heading)",
    )
    p.add_argument(
        "--max-scans",
        type=int,
        default=None,
        metavar="N",
        help="stop each drive after N scans (smoke runs; default: the whole drive)",
    )
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=func)


def func(args: argparse.Namespace) -> int:
    from drho_agent.bench.perception import SCENES, bench_json, format_table, run_bench, summary
    from drho_agent.perception.shapes import METHODS

    scenes = args.scenario or list(SCENES)
    unknown = [s for s in scenes if s not in SCENES]
    if unknown:
        print(
            f"bench-perception: unknown scene {unknown[0]!r}; expected one of {', '.join(SCENES)}"
        )
        return 2
    noises = args.noise if args.noise is not None else [0.0, 0.01]
    if any(not (0.0 <= s < 1.0) for s in noises) or not (0.0 <= args.odom_noise < 1.0):
        print("bench-perception: expected noise sigmas in [0, 1) m")
        return 2
    if args.max_scans is not None and args.max_scans < 2:
        print("bench-perception: expected --max-scans >= 2")
        return 2
    methods = list(METHODS) if args.method == "both" else [args.method]
    rows = run_bench(
        scenes,
        methods,
        noises,
        sensor=args.robot,
        compensation_mode=args.compensation,
        odom_noise_m=args.odom_noise,
        seed=args.seed,
        max_scans=args.max_scans,
    )
    if args.json:
        settings = dict(
            robot=args.robot,
            compensation_mode=args.compensation,
            odom_noise_m=args.odom_noise,
            seed=args.seed,
            max_scans=args.max_scans,
        )
        print(json.dumps(bench_json(rows, **settings), indent=2))
    else:
        print(format_table(rows))
        print(summary(rows))
    return 0
