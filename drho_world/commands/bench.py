"""``drho-world bench [SUITE | SCENARIO ...]``: run scenarios as fleets and print one table."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from drho_world.commands.bench_files import sim_seconds


def _seeds(text: str) -> int:
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if k < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return k


def _first_seed(text: str) -> int:
    try:
        k = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}") from None
    if k < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text!r}")
    return k


def _robots(text: str) -> int:
    from protocol.scenario import MIXED_ROBOTS

    lo, hi = MIXED_ROBOTS
    try:
        n = int(text)
    except ValueError:
        n = -1
    if not lo <= n <= hi:
        raise argparse.ArgumentTypeError(f"expected an integer from {lo} to {hi}, got {text!r}")
    return n


def register(sub) -> None:
    from drho_world.bench.suites import SUITES, VARIANT_SUITES

    suites = "; ".join(f"{k}: {', '.join(v)}" for k, v in SUITES.items() if k != "all")
    suites += "".join(f"; {k}: {len(v)} rows (see --list {k})" for k, v in VARIANT_SUITES.items())
    p = sub.add_parser(
        "bench",
        help="run suites of scenarios as fleets (lockstep) and print their metrics",
        description=(
            "Run each scenario (once per seed 0..K-1 where it is random, once where it is fixed) "
            "as a fleet in lockstep as fast as the machine allows, through `launch`; show "
            "progress on stderr; print one table per scenario: success rate, collisions, min "
            "clearance, makespan and its ratio to the straight-line lower bound (longest route "
            "over v_max), path length ratio, plan rate, feedback p95, stalled robots. "
            f"Suites: {suites}; all: paper + literature. Robustness rows run a scenario under "
            "impaired fleet/state, in real time on few cores, or with an agent killed or frozen "
            "by the launcher; a killed agent is no crash there, and its row succeeds when every "
            "surviving robot reached with no contact. Exit status: 0 when it ran (even if "
            "runs failed: the table says so), 2 bad arguments, 3 a run crashed. "
            "`bench stress --seeds N` runs the stress suite instead: random-mixed-<seed> (8-24 "
            "robots of all five models among 0-20 obstacles, every goal reachable) for seeds "
            "--first-seed .. --first-seed + N - 1, each in lockstep, and prints per seed the "
            "robots, success, robots reached, contacts, minimum clearance, the makespan ratio to "
            "the straight-line bound and the worst robot's ratio to its own, then every robot "
            "that did not arrive with its last planner mode and position, and a summary (robots "
            "arriving, total contacts, worst clearance)."
        ),
    )
    p.add_argument(
        "targets",
        nargs="*",
        metavar="SUITE|SCENARIO",
        help="suite names and/or scenario names or files (default: literature)",
    )
    p.add_argument(
        "--seeds",
        type=_seeds,
        default=1,
        metavar="K",
        help="run random scenarios with seeds 0..K-1; with stress: run K seeds (default: 1)",
    )
    p.add_argument(
        "--first-seed",
        type=_first_seed,
        default=None,
        metavar="S",
        help="stress only: the first seed, an integer >= 0 (default: 0)",
    )
    p.add_argument(
        "--robots",
        type=_robots,
        default=None,
        metavar="N",
        help="stress only: force N robots in every scene (random-mixed-<seed>-n<N>, 8-24; "
        "default: the seed's own count)",
    )
    p.add_argument(
        "--duration",
        type=sim_seconds,
        default=None,
        metavar="S",
        help="stress only: cap each run at S sim s (default: the scene's own duration, 3x "
        "its slowest straight-line time plus 10 s)",
    )
    p.add_argument(
        "--json",
        default=None,
        metavar="FILE",
        help='write {"machine", "commit", "runs": [...], "summary": [...]} to FILE (stress: '
        '{"bench": "stress", ..., "rows": [per seed], "summary": {...}, "runs": [...]})',
    )
    p.add_argument(
        "--out-dir",
        default=None,
        metavar="DIR",
        help="keep every run's recording and logs in DIR (default: a temporary "
        "directory, removed when every run succeeded)",
    )
    p.add_argument(
        "--planner-config",
        default=None,
        metavar="FILE",
        help="TOML file of planner parameter overrides passed to every agent",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="wall seconds to wait for each fleet to come up (default: 60)",
    )
    p.add_argument("--list", action="store_true", help="list the runs and exit")
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def _err(msg: str) -> None:
    print(f"drho-world bench: {msg}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace, runner=None) -> int:
    """The command; ``runner`` replaces the launcher (tests)."""
    from drho_world.bench.fleet import (
        EXIT_USAGE,
        BenchError,
        LauncherRunner,
        Progress,
        aggregate,
        bench_json,
        exit_status,
        format_table,
        plan_runs,
        run_until_signal,
    )
    from drho_world.bench.suites import STRESS
    from drho_world.commands.bench_files import finish, run_dir

    stress_only = [
        flag
        for flag, value in (
            ("--first-seed", args.first_seed),
            ("--robots", args.robots),
            ("--duration", args.duration),
        )
        if value is not None
    ]
    if STRESS in args.targets:
        if len(args.targets) > 1:
            others = ", ".join(t for t in args.targets if t != STRESS)
            _err(f"{STRESS}: runs alone; got also {others}")
            return EXIT_USAGE
        return _run_stress(args, runner)
    if stress_only:
        _err(f"{', '.join(stress_only)}: only with the stress suite (bench stress --seeds N)")
        return EXIT_USAGE
    try:
        specs = plan_runs(args.targets or ["literature"], args.seeds)
    except BenchError as exc:
        _err(str(exc))
        return EXIT_USAGE
    problem = _check_common(args)
    if problem:
        _err(problem)
        return EXIT_USAGE
    if args.list:
        width = max([28, *(len(s.label) for s in specs if s.label)])
        for s in specs:
            print(
                f"{s.label or s.name:<{width}} {s.robots:>3} robots  lower bound "
                f"{s.lower_bound_s:6.1f} s  duration {s.duration_s:6.1f} s"
                + (f"  ({s.name})" if s.label and s.random else "")
            )
        return 0

    try:
        out_dir, temp = run_dir(args.out_dir, "drho-bench-")
    except OSError as exc:
        _err(f"--out-dir: {exc}")
        return EXIT_USAGE
    if runner is None:
        runner = LauncherRunner(
            out_dir, planner_config=args.planner_config, start_timeout_s=args.start_timeout
        )

    progress = None if args.quiet else Progress(len(specs))
    rows, interrupted = run_until_signal(specs, runner, progress)

    all_ok = (
        rows
        and len(rows) == len(specs)
        and all(r["ran_as_intended"] and r.get("success") for r in rows)
    )
    return finish(
        format_table(aggregate(rows)) if rows else "no run finished",
        bench_json(rows),
        exit_status(rows),
        done=len(rows),
        planned=len(specs),
        interrupted=interrupted,
        json_path=args.json,
        out_dir=out_dir,
        temp=temp,
        all_ok=bool(all_ok),
        err=_err,
    )


def _check_common(args: argparse.Namespace) -> str | None:
    """Why the flags every bench run takes cannot be used, or None."""
    if not args.start_timeout > 0:
        return f"--start-timeout: expected a number > 0, got {args.start_timeout}"
    if args.planner_config and not Path(args.planner_config).is_file():
        return f"--planner-config: no such file: {args.planner_config}"
    if args.json and not Path(args.json).resolve().parent.is_dir():
        return f"--json: no such directory for {args.json}"
    return None


def _run_stress(args: argparse.Namespace, runner=None) -> int:
    """``bench stress``: random-mixed-<seed> per seed through the fleet bench's machinery."""
    from drho_world.bench.fleet import (
        EXIT_USAGE,
        BenchError,
        Progress,
        exit_status,
        run_until_signal,
    )
    from drho_world.bench.stress import (
        StressRunner,
        format_table,
        plan_stress_runs,
        stress_json,
    )
    from drho_world.commands.bench_files import finish, run_dir

    first = args.first_seed or 0
    try:
        specs, facts = plan_stress_runs(args.seeds, first, args.robots, args.duration)
    except BenchError as exc:
        _err(str(exc))
        return EXIT_USAGE
    problem = _check_common(args)
    if problem:
        _err(problem)
        return EXIT_USAGE
    if args.list:
        for s in specs:
            f = facts[s.name]
            print(
                f"{s.name:<24} {s.robots:>3} robots {f['obstacles']:>3} obstacles  lower bound "
                f"{s.lower_bound_s:6.1f} s  duration {s.duration_s:6.1f} s"
            )
        return 0
    try:
        out_dir, temp = run_dir(args.out_dir, "drho-bench-stress-")
    except OSError as exc:
        _err(f"--out-dir: {exc}")
        return EXIT_USAGE
    if runner is None:
        runner = StressRunner(
            out_dir, planner_config=args.planner_config, start_timeout_s=args.start_timeout
        )
    progress = None if args.quiet else Progress(len(specs))
    rows, interrupted = run_until_signal(specs, runner, progress)
    doc = stress_json(rows, facts, first, args.seeds, args.robots, args.duration)
    all_ok = rows and len(rows) == len(specs) and all(r["success"] for r in doc["rows"])
    return finish(
        format_table(doc) if rows else "no run finished",
        doc,
        exit_status(rows),
        done=len(rows),
        planned=len(specs),
        interrupted=interrupted,
        json_path=args.json,
        out_dir=out_dir,
        temp=temp,
        all_ok=bool(all_ok),
        err=_err,
    )
