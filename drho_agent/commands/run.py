"""``drho-agent run --robot NAME --scenario SCENARIO``: one robot's planner process."""

from __future__ import annotations

import signal
import sys
import threading
import time

from protocol.impair import add_impair_args
from protocol.transport import add_transport_args


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run one robot's planner (perception, local map, prediction, regions, QP)",
        description=(
            "Plan for one robot. Reads only its own robot's model, start and waypoints from the "
            "scenario; hears its own odometry, scans and goals, and other robots only through the "
            "anonymous fleet/state channel; publishes its trajectory, its anonymous state and a "
            "diagnostics record every plan cycle. Stops cleanly on SIGINT/SIGTERM."
        ),
    )
    p.add_argument("--robot", required=True, metavar="NAME", help="this robot's name")
    p.add_argument(
        "--scenario",
        default="default",
        help="built-in scenario name or TOML file the robot is described in (default: default)",
    )
    p.add_argument(
        "--namespace",
        default="default",
        help="Zenoh key namespace, drho/<ns>/... (default: default)",
    )
    p.add_argument(
        "--planner-config",
        default=None,
        metavar="FILE",
        help="TOML file of planner parameter overrides: top-level fields and "
        "one table per section of PlannerConfig (see docs/planner.md)",
    )
    p.add_argument(
        "--plan-period",
        type=float,
        default=0.04,
        metavar="S",
        help="feedback cycle period in sim seconds (default: 0.04, 25 Hz as in the paper)",
    )
    p.add_argument(
        "--perception",
        choices=("paper", "lsq"),
        default=None,
        help="obstacle shape method (default: the perception module's default)",
    )
    p.add_argument(
        "--lost-timeout",
        type=float,
        default=1.0,
        metavar="S",
        help="wall seconds without clock/odometry before braking (default: 1)",
    )
    p.add_argument(
        "--no-lead",
        action="store_true",
        help="plan from the odometry's own time, not ahead of the latency measured in sim time "
        "(by default each plan starts that much later, from where the robot will be)",
    )
    add_impair_args(p)
    add_transport_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from drho_agent.planning.config import ConfigError, planner_config_for
    from drho_agent.runtime import AgentRuntime, RuntimeOptions
    from protocol import Keys, ProtocolError
    from protocol.impair import Impairment, receiver_seed, specs_from_args
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.transport import TransportError, open_session, options_from_args

    prog = "drho-agent run"
    try:
        keys = Keys(args.namespace)
        scenario = load_scenario(args.scenario)
        robot = scenario.robot(args.robot)
        cfg = planner_config_for(robot, args.planner_config)
        specs = specs_from_args(args)
    except (ScenarioError, ConfigError, ProtocolError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    except KeyError:
        print(
            f"{prog}: --robot: no robot named {args.robot!r} in scenario {args.scenario!r}",
            file=sys.stderr,
        )
        return 2
    if args.plan_period <= 0 or args.lost_timeout <= 0:
        print(f"{prog}: --plan-period and --lost-timeout must be > 0", file=sys.stderr)
        return 2

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(options_from_args(args))
    except TransportError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    opts = RuntimeOptions(
        plan_period_s=args.plan_period,
        lost_timeout_s=args.lost_timeout,
        perception_method=args.perception,
        lead_latency=not args.no_lead,
    )
    impairment = (
        Impairment(specs, seed=receiver_seed(args.impair_seed, robot.name)) if specs else None
    )
    agent = AgentRuntime(session, keys, robot, cfg, opts, impairment=impairment)
    try:
        agent.start()
        print(
            f"{prog}: {robot.name} ({robot.model.name}) planning on namespace {args.namespace!r}",
            file=sys.stderr,
            flush=True,
        )
        while not stop.wait(0.5):
            pass
    finally:
        agent.stop()
        session.close()
    if impairment is not None:
        print(f"{prog}: {robot.name} impairment: {impairment.stats()}", file=sys.stderr, flush=True)
    dropped = dict(agent.inbox.dropped)
    print(
        f"{prog}: {robot.name} stopped after {agent.cycles} plan cycles; dropped "
        f"{sum(dropped.values())} malformed messages"
        + (f" { ({f'{k}: {r}': n for (k, r), n in dropped.items()}) }" if dropped else ""),
        file=sys.stderr,
        flush=True,
    )
    print(
        f"{prog}: {robot.name} CPU s: {cpu_report(agent.thread_cpu_s)}", file=sys.stderr, flush=True
    )
    return 0


def cpu_report(thread_cpu_s: dict[str, float]) -> str:
    """The process's CPU seconds split by thread: the feedback and preparation threads, and the
    rest (startup, Zenoh's own threads, the decoding callbacks that run on them)."""
    total = time.process_time()
    parts = {name: thread_cpu_s.get(name, 0.0) for name in ("feedback", "preparation")}
    parts["rest"] = max(0.0, total - sum(parts.values()))
    return f"total {total:.2f}, " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items())
