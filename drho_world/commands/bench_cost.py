"""``drho-world bench-cost``: CPU per sim s and memory per process role, messages per key, the
real-time factor, and the agents' cost against fleet size, over fleets run as ``launch`` runs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drho_world.commands.bench_files import sim_seconds


def _size(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2, got {text!r}") from None
    if n < 2:
        raise argparse.ArgumentTypeError(f"expected an integer >= 2, got {text!r}")
    return n


def register(sub) -> None:
    from drho_world.bench.cost import DEFAULT_DURATION_S, DEFAULT_ROBOTS, FAMILY

    p = sub.add_parser(
        "bench-cost",
        help="what a fleet costs: CPU per sim s and RSS per role, messages per key, the "
        "real-time factor, agent cost against fleet size",
        description=(
            "Launch fleets one at a time, each as `drho-world launch` runs it (lockstep, at "
            f"--rtf 1, recorded), capped at --duration sim s: {FAMILY}-N (N discs at a fixed "
            "density of one per 10 m^2, each touring 8 random waypoints; seed 0) for every N of "
            "--robots, then the --scenarios. Print one line per run (the real-time factor "
            "reached; CPU s per sim s, start-up included, for the agents' mean and largest, the "
            "world, the recorder and the whole fleet; peak RSS per role), the messages per sim "
            "s of every key (robot/<name>/<leaf> keys collapsed into robot/*/<leaf>: per robot "
            "and the fleet's total), the agents' mean cost against fleet size with its ratio to "
            "the smallest fleet, the targets met, and the machine and commit. Progress goes to "
            "stderr. Exit status: 0 when every run ran (a capped run that ends before its "
            "robots arrive ran), 2 bad arguments, 3 a run crashed, 130 stopped by SIGINT or "
            "SIGTERM (the finished runs are still printed)."
        ),
    )
    p.add_argument(
        "--robots",
        type=_size,
        nargs="+",
        default=list(DEFAULT_ROBOTS),
        metavar="N",
        help=f"fleet sizes of the {FAMILY}-N family, each >= 2, run in ascending order "
        f"(default: {' '.join(map(str, DEFAULT_ROBOTS))})",
    )
    p.add_argument(
        "--scenarios",
        nargs="*",
        default=["default"],
        metavar="SCENARIO",
        help="further scenarios (built-in names or TOML files) run after the family, each "
        "once, a random one at seed 0; give the flag alone for none (default: default)",
    )
    p.add_argument(
        "--duration",
        type=sim_seconds,
        default=DEFAULT_DURATION_S,
        metavar="S",
        help="sim s each run is capped at (its scenario's own duration if that is shorter; "
        f"default: {DEFAULT_DURATION_S:g})",
    )
    p.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help='write {"bench": "cost", "machine", "commit", "rows": [...], "scaling", '
        '"targets", ...} to FILE',
    )
    p.add_argument(
        "--out-dir",
        default=None,
        metavar="DIR",
        help="keep every run's NNN-NAME.mcap, NNN-NAME.logs/ and NNN-NAME.launch.txt in DIR "
        "(default: a temporary directory, removed unless a run crashed)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def _err(msg: str) -> None:
    print(f"drho-world bench-cost: {msg}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace, runner=None) -> int:
    """The command; ``runner`` replaces the launcher (tests)."""
    from drho_world.bench.cost import (
        CostProgress,
        CostRunner,
        bench_json,
        cost_rows,
        exit_status,
        format_table,
        plan_cost_runs,
    )
    from drho_world.bench.fleet import EXIT_USAGE, BenchError, run_until_signal
    from drho_world.commands.bench_files import finish, run_dir

    try:
        specs = plan_cost_runs(args.robots, args.scenarios, args.duration)
    except BenchError as exc:
        _err(str(exc))
        return EXIT_USAGE
    family_runs = len(set(args.robots))
    if args.json and not Path(args.json).resolve().parent.is_dir():
        _err(f"--json: no such directory for {args.json}")
        return EXIT_USAGE
    try:
        out_dir, temp = run_dir(args.out_dir, "drho-bench-cost-")
    except OSError as exc:
        _err(f"--out-dir: {exc}")
        return EXIT_USAGE
    if runner is None:
        runner = CostRunner(out_dir)

    progress = None if args.quiet else CostProgress(len(specs))
    runs, interrupted = run_until_signal(specs, runner, progress)

    rows = cost_rows(runs, specs, family_runs)
    doc = bench_json(rows, args.duration)
    status = exit_status(rows)
    return finish(
        format_table(doc) if rows else "no run finished",
        doc,
        status,
        done=len(rows),
        planned=len(specs),
        interrupted=interrupted,
        json_path=args.json,
        out_dir=out_dir,
        temp=temp,
        all_ok=status == 0 and not interrupted,
        err=_err,
    )
