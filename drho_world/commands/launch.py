"""``drho-world launch [SCENARIO]``: the main job — a whole fleet as separate processes."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.impair import add_impair_args


def register(sub) -> None:
    p = sub.add_parser(
        "launch",
        help="run a scenario as a fleet: world, recorder and one agent process per robot",
        description=(
            "Start the world, the MCAP recorder and one drho-agent process per robot, joined over "
            "Zenoh on loopback; show progress; end when every robot has held its last waypoint "
            "for 1 s or at the duration; stop every process; print the run's summary. "
            "A process that dies while the fleet runs is reported at once and listed in the "
            "summary. A dead agent does not end the run: its robot brakes and stays where it "
            "stops, and the run ends when every robot whose agent lives has held its goal. A dead "
            "recorder does not end it either: the file keeps everything up to the death "
            "(`drho-world recover IN OUT` rewrites it), and the summary covers only that part. A "
            "dead world ends the run. Exit status: 0 success, 1 finished with a collision or a "
            "goal missed (or interrupted), 2 usage or scenario error, 3 a process died (even when "
            "every surviving robot arrived), never came up, or the hub port was taken."
        ),
    )
    p.add_argument(
        "scenario",
        nargs="?",
        default="default",
        help="built-in scenario name (see `drho-world scenarios`) or a TOML file "
        "(default: default)",
    )
    p.add_argument(
        "--record",
        default="run.mcap",
        metavar="FILE",
        help="MCAP file to record every message of the run to (default: run.mcap)",
    )
    p.add_argument(
        "--namespace",
        default="default",
        help="Zenoh key namespace of the run, drho/<ns>/... (default: default)",
    )
    p.add_argument(
        "--lockstep",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="the world waits for every live agent's plan each period, so results do "
        "not depend on machine load; with --rtf 1 it runs at real time when the "
        "machine keeps up and slower when it does not. --no-lockstep runs free "
        "(real time; on a small machine late plans then degrade the run) "
        "(default: --lockstep)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="wall-clock seconds the world waits for a plan in lockstep (default: 2)",
    )
    p.add_argument(
        "--lockstep-lag",
        type=int,
        choices=(0, 1),
        default=0,
        metavar="N",
        help="plan periods between the odometry a plan answers and the plan taking "
        "effect: 0 none; 1 the world simulates the next period while the agents "
        "plan (a deterministic 40 ms plan latency, to test the planner against "
        "it) (default: 0)",
    )
    p.add_argument(
        "--rtf",
        type=float,
        default=1.0,
        metavar="X",
        help="real-time factor: sim time runs at X times wall time (0 = as fast as "
        "possible; with --lockstep the agents set the pace) (default: 1)",
    )
    p.add_argument(
        "--duration",
        type=float,
        default=None,
        metavar="S",
        help="sim seconds before the run is ended (default: the scenario's)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="seed for noise and random scenarios (default: the scenario's)",
    )
    p.add_argument(
        "--planner-config",
        default=None,
        metavar="FILE",
        help="TOML file of planner parameter overrides passed to every agent",
    )
    p.add_argument(
        "--log-dir",
        default=None,
        metavar="DIR",
        help="where each process's stdout/stderr go (default: RECORD with .logs)",
    )
    p.add_argument(
        "--start-timeout",
        type=float,
        default=60.0,
        metavar="S",
        help="wall seconds to wait for the recorder and every agent to come up (default: 60)",
    )
    p.add_argument(
        "--port",
        type=int,
        default=None,
        metavar="P",
        help="loopback TCP port the world listens on, for tools such as "
        "`drho-world goal --connect tcp/127.0.0.1:P` (default: a free port)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        type=int,
        const=8765,
        default=None,
        metavar="PORT",
        help="also start `drho-world view`: serve the run live to Foxglove on "
        "ws://127.0.0.1:PORT (PORT default: 8765)",
    )
    p.add_argument(
        "--no-lead",
        action="store_true",
        help="agents plan from their odometry's time, not ahead of the latency they measure "
        "(drho-agent run --no-lead)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    add_impair_args(p)  # handed to every agent: each impairs what it receives
    p.set_defaults(func=run)


def run(args) -> int:
    from drho_world.launcher import EXIT_USAGE, Launcher, LaunchOptions

    if args.rtf < 0:
        print("drho-world launch: --rtf: expected a number >= 0")
        return EXIT_USAGE
    from protocol.impair import ImpairError, impair_argv, specs_from_args

    try:
        specs_from_args(args)  # refused here, not in every agent
    except ImpairError as exc:
        print(f"drho-world launch: {exc}", file=sys.stderr)
        return 2
    if args.foxglove is not None and not 0 <= args.foxglove <= 65535:
        print("drho-world launch: --foxglove: expected a port 0 to 65535", file=sys.stderr)
        return 2
    if args.impair_config:
        args.impair_config = str(Path(args.impair_config).resolve())
    opts = LaunchOptions(
        scenario=args.scenario,
        record=args.record,
        namespace=args.namespace,
        lockstep=args.lockstep,
        rtf=args.rtf,
        duration_s=args.duration,
        seed=args.seed,
        quiet=args.quiet,
        planner_config=args.planner_config,
        log_dir=args.log_dir,
        start_timeout_s=args.start_timeout,
        lockstep_timeout_s=args.lockstep_timeout,
        lockstep_lag=args.lockstep_lag,
        port=args.port,
        extra_agent_args=impair_argv(args) + (["--no-lead"] if args.no_lead else []),
        foxglove_port=args.foxglove,
    )
    return Launcher(opts).run()
