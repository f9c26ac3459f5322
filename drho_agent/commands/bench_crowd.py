"""``drho-agent bench-crowd SCENARIO``: a whole fleet's planners in one process."""

from __future__ import annotations

import argparse
import sys


def register(sub) -> None:
    p = sub.add_parser(
        "bench-crowd",
        help="run every robot's planner of a scenario headless (ideal tracking, known map)",
        description=(
            "Run every robot of a scenario (circle-16, cross-8, intersection-aerial-13, ...) in "
            "one process, in lockstep at the plan period: each robot has its own planner and "
            "tracker and sees the others only through the anonymous states they broadcast, and is "
            "where its plan says (no world, no tracking error, no LiDAR, no network). Obstacles "
            "are known exactly: the scenario's shapes stand in for a perfect local map. Prints "
            "robots reached, makespan, mean arrival, minimum separation between robots and to "
            "obstacles, and fallback counts. Deterministic, and a fraction of a fleet run's time: "
            "the quick loop for tuning the neighbour contraction; confirm with `drho-world launch`"
            " or `drho-world bench`. Exit status: 0 when it ran, 2 on a bad scenario or planner "
            "config."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name or TOML file")
    p.add_argument("--seed", type=int, default=None,
                   help="layout seed of a random scenario (default: the scenario's)")
    p.add_argument("--planner-config", default=None, metavar="FILE",
                   help="TOML file of planner parameter overrides for every robot")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after this many sim seconds (default: the scenario's duration)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from drho_agent.bench_crowd import CrowdError, format_result, run_crowd
    from drho_agent.config import ConfigError, planner_config_for
    from drho_world.scenario import ScenarioError, load_scenario

    prog = "drho-agent bench-crowd"
    if args.duration is not None and not args.duration > 0:
        print(f"{prog}: --duration: expected > 0, got {args.duration}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario, args.seed)
        configs = [planner_config_for(r, args.planner_config) for r in scenario.robots]
    except (ScenarioError, ConfigError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2

    tty = sys.stderr.isatty()

    def progress(t_s: float, reached: int) -> None:
        line = f"{prog}: {scenario.name} t = {t_s:5.1f} s, {reached}/{len(configs)} reached"
        if tty:  # one line rewritten in place; a log file gets a line every 5 s
            print("\r" + line, end="", file=sys.stderr, flush=True)
        elif round(t_s) % 5 == 0:
            print(line, file=sys.stderr, flush=True)

    try:
        result = run_crowd(scenario, configs, args.duration,
                           progress=None if args.quiet else progress)
    except CrowdError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if not args.quiet and tty:
        print(file=sys.stderr)
    print(json.dumps(result.as_dict()) if args.json else format_result(result))
    return 0
