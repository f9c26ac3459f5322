"""``drho-agent bench-planner [--json]``: per-phase planner timings on representative problems."""

from __future__ import annotations

from drho_agent.commands import HelpFormatter


def register(sub) -> None:
    p = sub.add_parser(
        "bench-planner",
        help="time the planner's phases (regions, prediction, contraction, QP build, PIQP solve)",
        description=(
            "Run the planner in closed loop (ideal integrator, no processes) on representative "
            "problems: 0/4/8/16 neighbours x 0/10/30 map obstacles x order 2 and 4 x both safety "
            "modes, and print per-phase wall times (p50/p95/max, ms), QP size and iterations, "
            "with the same QPs solved by daqp for comparison."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument(
        "--json", action="store_true", help='print {"rows": [...]} as JSON, with machine and commit'
    )
    p.add_argument("--cycles", type=int, default=25, help="plan cycles per problem")
    p.add_argument("--seed", type=int, default=0, help="random map / neighbour seed")
    p.add_argument(
        "--neighbours",
        type=int,
        nargs="*",
        default=None,
        metavar="N",
        help="only these neighbour counts (default 0 4 8 16)",
    )
    p.add_argument(
        "--obstacles",
        type=int,
        nargs="*",
        default=None,
        metavar="N",
        help="only these obstacle counts (default 0 10 30)",
    )
    p.add_argument(
        "--order",
        type=int,
        nargs="*",
        default=None,
        choices=(2, 4),
        help="only these planning orders (default 2 and 4)",
    )
    p.add_argument(
        "--safety",
        nargs="*",
        default=None,
        choices=("samples", "hull"),
        help="only these safety modes (default both)",
    )
    p.add_argument("--no-other", action="store_true", help="skip the daqp comparison")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from drho_agent.bench.planner import bench_json, default_grid, format_table, run_bench

    if args.cycles < 1:
        print("bench-planner: --cycles must be >= 1")
        return 2
    grid = [
        row
        for row in default_grid()
        if (args.neighbours is None or row[0] in args.neighbours)
        and (args.obstacles is None or row[1] in args.obstacles)
        and (args.order is None or row[2] in args.order)
        and (args.safety is None or row[3] in args.safety)
    ]
    if not grid:
        print("bench-planner: the filters select no problem")
        return 2
    other = not args.no_other
    if other:
        try:
            import daqp  # noqa: F401
        except ImportError:
            other = False
    result = run_bench(cycles=args.cycles, seed=args.seed, grid=grid, other=other)
    if args.json:
        print(json.dumps(bench_json(result, cycles=args.cycles, seed=args.seed)))
    else:
        print(format_table(result))
        print(
            "\ntimes: wall ms; feedback = association + prediction + contraction + QP build + "
            "solve; preparation = static regions along the last plan; ratio = PIQP p50 / "
            "daqp p50 on the same QPs"
        )
    return 0
