"""`drho-world bench-world`: world cost per simulated second and the real-time factor it allows."""

from __future__ import annotations

import argparse
import json


def register(sub) -> None:
    p = sub.add_parser(
        "bench-world",
        help="time the world (8 and 32 robots, with/without LiDAR) per simulated second",
        description="Runs circle-N with scripted trajectories and prints wall seconds per "
        "simulated second and the real-time factor that allows.",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument(
        "--sim-seconds",
        type=float,
        default=5.0,
        metavar="S",
        help="simulated seconds per configuration (default 5)",
    )
    p.add_argument(
        "--robots",
        type=int,
        nargs="+",
        default=[8, 32],
        metavar="N",
        help="fleet sizes (default 8 32)",
    )
    p.add_argument(
        "--physics-dt",
        type=float,
        default=0.005,
        metavar="S",
        help="physics step, s (default 0.005)",
    )
    p.set_defaults(func=func)


def func(args: argparse.Namespace) -> int:
    if (
        not (args.sim_seconds > 0)
        or any(n < 2 for n in args.robots)
        or not (0 < args.physics_dt <= 0.05)
    ):
        print("bench-world: expected --sim-seconds > 0, --robots >= 2, 0 < --physics-dt <= 0.05")
        return 2
    from drho_world.bench.world import bench_json, format_table, run_bench

    rows = run_bench(args.sim_seconds, tuple(args.robots), args.physics_dt)
    if args.json:
        print(json.dumps(bench_json(rows, args.physics_dt), indent=2))
    else:
        print(format_table(rows, args.physics_dt))
    return 0
