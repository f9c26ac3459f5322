"""``drho-agent bench-crowd SCENARIO``: a whole fleet's planners in one process."""

from __future__ import annotations

import signal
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
            " or `drho-world bench`. --jitter runs the scene with its starts moved a little, "
            "--repeats times, and prints each run and the spread (a symmetric scene run exactly "
            "once says little about a fleet, whose symmetry never holds). Exit status: 0 when it "
            "ran, 1 when a worker process died, 2 on a bad scenario, planner config or flag, 130 "
            "when stopped by SIGINT or SIGTERM (in both of the last the runs done by then are "
            "printed)."
        ),
    )
    p.add_argument("scenario", metavar="SCENARIO", help="built-in name or TOML file")
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="layout seed of a random scenario (default: the scenario's own)",
    )
    p.add_argument(
        "--planner-config",
        default=None,
        metavar="FILE",
        help="TOML file of planner parameter overrides for every robot",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="stop after this many sim seconds (default: the scenario's duration)",
    )
    p.add_argument(
        "--jitter",
        type=float,
        default=0.0,
        metavar="M",
        help="move every start by up to M metres along each axis (uniform, seeded by "
        "the run's index; goals stay) and run --repeats such layouts; 0: the "
        "scene as it is, once (default: 0)",
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=None,
        metavar="K",
        help="how many jittered layouts to run (seeds 0 to K-1); needs --jitter > 0, "
        "since runs of one layout are identical (default: 12 with --jitter)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=1,
        metavar="N",
        help="run up to N layouts at once, each in a process of its own (one core "
        "each; default: 1)",
    )
    p.add_argument(
        "--json",
        action="store_true",
        help="print the result as one JSON object (with --jitter: {runs, summary})",
    )
    p.add_argument("--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=run)


def run(args) -> int:
    import json

    from drho_agent.bench.crowd import CrowdError, bench_json, format_result, run_crowd
    from drho_agent.planning.config import ConfigError, planner_config_for
    from protocol.scenario import ScenarioError, jitter_starts, load_scenario

    prog = "drho-agent bench-crowd"
    problem = _flag_problem(args)
    if problem:
        print(f"{prog}: {problem}", file=sys.stderr)
        return 2
    repeats = args.repeats if args.repeats is not None else (12 if args.jitter > 0 else 1)
    try:
        scenario = load_scenario(args.scenario, args.seed)
        configs = [planner_config_for(r, args.planner_config) for r in scenario.robots]
        for k in range(repeats if args.jitter > 0 else 0):  # every layout checked up front
            jitter_starts(scenario, args.jitter, k)
    except (ScenarioError, ConfigError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if args.jitter > 0:
        return _run_jittered(args, scenario.name, repeats, prog)

    tty = sys.stderr.isatty()

    def progress(t_s: float, reached: int) -> None:
        line = f"{prog}: {scenario.name} t = {t_s:5.1f} s, {reached}/{len(configs)} reached"
        if tty:  # one line rewritten in place; a log file gets a line every 5 s
            print("\r" + line, end="", file=sys.stderr, flush=True)
        elif round(t_s) % 5 == 0:
            print(line, file=sys.stderr, flush=True)

    try:
        result = run_crowd(
            scenario, configs, args.duration, progress=None if args.quiet else progress
        )
    except CrowdError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    if not args.quiet and tty:
        print(file=sys.stderr)
    if args.json:
        print(json.dumps(bench_json(result, args.planner_config)))
    else:
        print(format_result(result))
    return 0


def _flag_problem(args) -> str | None:
    """What is wrong with the numeric flags (one line), or None."""
    import math

    if args.duration is not None and not args.duration > 0:
        return f"--duration: expected > 0, got {args.duration}"
    if not (math.isfinite(args.jitter) and args.jitter >= 0):
        return f"--jitter: expected a distance >= 0 m, got {args.jitter}"
    if args.repeats is not None and args.repeats < 1:
        return f"--repeats: expected >= 1, got {args.repeats}"
    if args.repeats is not None and args.repeats > 1 and args.jitter == 0:
        return "--repeats: more than one run needs --jitter > 0 (runs of one layout are identical)"
    if args.jobs < 1:
        return f"--jobs: expected >= 1, got {args.jobs}"
    return None


def _one_layout(task: tuple):
    """One jittered run (in a worker process, or in this one with --jobs 1)."""
    from drho_agent.bench.crowd import run_crowd
    from drho_agent.planning.config import planner_config_for
    from protocol.scenario import jitter_starts, load_scenario

    name, seed, jitter_m, k, planner_config, duration_s = task
    scenario = jitter_starts(load_scenario(name, seed), jitter_m, k)
    configs = [planner_config_for(r, planner_config) for r in scenario.robots]
    return k, run_crowd(scenario, configs, duration_s)


def _worker(task: tuple, send) -> None:
    """A worker process: one run, its result sent back. It leaves SIGINT to the parent (which
    stops it) and dies with the parent."""
    from protocol.process import die_with_parent

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    die_with_parent()
    send.send(_one_layout(task))
    send.close()


class _WorkerDied(RuntimeError):
    """A worker process ended without a result (killed, out of memory, a crash)."""


def _run_parallel(tasks: list, jobs: int):
    """``(k, result)`` as the runs finish, each in a spawned process of its own (a clean start,
    not a fork of this one), at most ``jobs`` at once. Whatever ends this generator early (a
    stop, a dead worker) terminates the workers still running."""
    import multiprocessing
    from multiprocessing.connection import wait

    ctx = multiprocessing.get_context("spawn")
    pending, live = list(tasks), {}  # receiving end -> (process, run index)
    try:
        while pending or live:
            while pending and len(live) < jobs:
                task = pending.pop(0)
                recv, send = ctx.Pipe(duplex=False)
                proc = ctx.Process(target=_worker, args=(task, send), daemon=True)
                proc.start()
                send.close()  # the child holds the only sending end: EOF when it dies
                live[recv] = (proc, task[3])
            for recv in wait(list(live)):
                proc, k = live.pop(recv)
                try:
                    res = recv.recv()
                except (EOFError, OSError):
                    res = None
                recv.close()
                proc.join()
                if res is None:
                    raise _WorkerDied(f"run {k} ended with exit code {proc.exitcode}")
                yield res  # (k, result), as _one_layout returns it
    finally:
        for proc, _ in live.values():
            proc.terminate()
        for recv, (proc, _) in live.items():
            proc.join(5)
            recv.close()


def _run_jittered(args, name: str, repeats: int, prog: str) -> int:
    """``repeats`` jittered layouts, ``args.jobs`` at a time; each run's line and the summary.
    Stopped (SIGINT, SIGTERM) or with a worker gone (killed, out of memory), the runs done so
    far are printed all the same."""
    import json

    from drho_agent.bench.crowd import format_run_line, format_summary, jittered_json, summarize

    tasks = [
        (args.scenario, args.seed, args.jitter, k, args.planner_config, args.duration)
        for k in range(repeats)
    ]
    done: dict = {}
    stopped, failure = False, None
    # SIGTERM as SIGINT, and SIGINT even when this process was started with it ignored (from a
    # shell without job control): both stop the bench and print the runs done so far.
    previous = {
        sig: signal.signal(sig, signal.default_int_handler)
        for sig in (signal.SIGTERM, signal.SIGINT)
    }
    results = (
        _run_parallel(tasks, args.jobs)
        if args.jobs > 1 and repeats > 1
        else map(_one_layout, tasks)
    )
    try:
        for k, res in results:
            done[k] = res
            if not args.quiet:
                print(
                    f"{prog}: {len(done)}/{repeats} runs done ({res.scenario}: "
                    f"{res.reached}/{res.robots} reached)",
                    file=sys.stderr,
                    flush=True,
                )
    except KeyboardInterrupt:
        stopped = True
        print(f"{prog}: stopped; {len(done)} of {repeats} runs done", file=sys.stderr)
    except _WorkerDied as exc:
        failure = f"a worker process died: {exc}; {len(done)} of {repeats} runs done"
        print(f"{prog}: {failure}", file=sys.stderr)
    finally:
        close = getattr(results, "close", None)
        if close is not None:
            close()  # a generator's finally: the workers still running are terminated
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    runs = [done[k] for k in sorted(done)]
    if args.json:
        doc = jittered_json(name, args.jitter, runs, stopped, failure, args.planner_config)
        print(json.dumps(doc))
    else:
        print(f"{name}: starts jittered by up to {args.jitter:g} m per axis")
        for r in runs:
            print(format_run_line(r))
        print(format_summary(summarize(runs)))
    return 130 if stopped else (1 if failure else 0)
