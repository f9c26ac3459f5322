"""``drho-world run SCENARIO``: the simulated world as a Zenoh node (docs/design.md)."""

from __future__ import annotations

import argparse
import math
import signal
import sys

from protocol.impair import add_impair_args
from protocol.transport import add_transport_args

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _number(lo: float, lo_ok: bool, what: str):
    def parse(text: str) -> float:
        try:
            x = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(x) or x < lo or (x == lo and not lo_ok):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return x

    return parse


positive = _number(0.0, False, "a number > 0")
non_negative = _number(0.0, True, "a number >= 0")


def register(sub) -> None:
    p = sub.add_parser(
        "run",
        help="run the simulated world (robots' bodies, LiDARs, clock) as a Zenoh node",
        description=(
            "Run the pymunk world for SCENARIO and serve it on Zenoh under drho/<namespace>/: "
            "clock, robot/<name>/odom and scan, world/truth, world/map, world/events; it follows "
            "each robot's latest robot/<name>/traj and takes goals on robot/<name>/goal. "
            "Ends after the duration, on --stop-when-reached, or on SIGINT/SIGTERM (exit 0), "
            "then prints a one-line summary."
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
        "--namespace",
        default="default",
        help="key namespace: everything is under drho/<NS>/ (default: default)",
    )
    p.add_argument(
        "--duration",
        type=positive,
        default=None,
        metavar="S",
        help="sim seconds to run (default: the scenario's)",
    )
    p.add_argument(
        "--rtf",
        type=non_negative,
        default=1.0,
        metavar="X",
        help="real-time factor: sim time runs at X times wall time; 0 = as fast as "
        "possible; with --lockstep it caps the speed (default: 1.0)",
    )
    p.add_argument(
        "--seed",
        type=int,
        default=None,
        help="random seed for sensor noise (default: the scenario's)",
    )
    p.add_argument(
        "--stop-when-reached",
        action="store_true",
        help="end once every robot has been at its final goal for 1 s of sim time",
    )
    p.add_argument(
        "--lockstep",
        action="store_true",
        help="at every plan period, wait for a trajectory from each live agent "
        "(liveliness token at drho/<NS>/alive/<name>) before stepping on",
    )
    p.add_argument(
        "--plan-period",
        type=positive,
        default=0.04,
        metavar="S",
        help="lockstep plan period, sim s (default: 0.04)",
    )
    p.add_argument(
        "--lockstep-timeout",
        type=positive,
        default=2.0,
        metavar="S",
        help="lockstep: wall seconds to wait for late agents before stepping on "
        "anyway; counted (default: 2)",
    )
    p.add_argument(
        "--lockstep-lag",
        type=int,
        choices=(0, 1),
        default=0,
        metavar="N",
        help="lockstep: plan periods between a boundary's odometry and the plans "
        "answering it taking effect. 0: each plan acts at its own boundary "
        "(zero latency). 1: the world simulates the next period while the agents "
        "plan, so every plan acts one period late: a deterministic 40 ms "
        "latency, for testing the planner against it (default: 0)",
    )
    p.add_argument(
        "--wait-agents",
        type=non_negative,
        default=None,
        metavar="S",
        help="hold sim time at 0 (publishing clock, odom, map) until every robot's "
        "agent is live, at most S wall seconds (default: 30 with --lockstep, "
        "no hold without)",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="FILE",
        help="also record everything under the namespace to this MCAP file",
    )
    p.add_argument(
        "--no-lidar", action="store_true", help="do not simulate the LiDARs (no scan messages)"
    )
    p.add_argument(
        "--physics-dt",
        type=positive,
        default=0.005,
        metavar="S",
        help="physics step, sim s; at most 0.01 (default: 0.005)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress line")
    add_impair_args(p)  # on the trajectories and goal answers the world receives
    add_transport_args(p, hub=True)
    p.set_defaults(func=run)


def _err(msg: str) -> None:
    print(f"drho-world run: {msg}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    from drho_world.node import NodeOptions, WorldNode
    from drho_world.sim.world import SimError, SimWorld
    from protocol import Keys, ProtocolError
    from protocol.impair import ImpairError, Impairment, receiver_seed, specs_from_args
    from protocol.scenario import ScenarioError, load_scenario
    from protocol.transport import TransportError, open_session, options_from_args

    try:
        keys = Keys(args.namespace)
    except ProtocolError as exc:
        _err(f"--namespace: {exc}")
        return EXIT_USAGE
    try:
        specs = specs_from_args(args)
    except ImpairError as exc:
        _err(str(exc))
        return EXIT_USAGE
    impairment = Impairment(specs, seed=receiver_seed(args.impair_seed, "world")) if specs else None
    if args.physics_dt > 0.01:
        _err(f"--physics-dt: expected at most 0.01 s (physics at >= 100 Hz), got {args.physics_dt}")
        return EXIT_USAGE
    if args.lockstep and args.plan_period < args.physics_dt:
        _err(f"--plan-period {args.plan_period} is shorter than the physics step {args.physics_dt}")
        return EXIT_USAGE
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as exc:
        _err(str(exc))
        return EXIT_USAGE
    try:
        sim = SimWorld(
            scenario, seed=args.seed, lidar=not args.no_lidar, physics_dt_s=args.physics_dt
        )
    except (SimError, ValueError) as exc:
        _err(f"{args.scenario}: {exc}")
        return EXIT_USAGE

    recorder_cls = None
    if args.record:
        try:
            from drho_world.recording.recorder import Recorder as recorder_cls
        except ImportError as exc:
            _err(f"--record: the recorder is not available ({exc})")
            return EXIT_FAILED

    duration = args.duration if args.duration is not None else float(scenario.duration_s)
    wait_agents = (
        args.wait_agents if args.wait_agents is not None else (30.0 if args.lockstep else 0.0)
    )
    opts = NodeOptions(
        duration_s=duration,
        rtf=args.rtf,
        stop_when_reached=args.stop_when_reached,
        lockstep=args.lockstep,
        plan_period_s=args.plan_period,
        lockstep_timeout_s=args.lockstep_timeout,
        lockstep_lag=args.lockstep_lag,
        wait_agents_s=wait_agents,
        progress=not args.quiet,
    )

    try:
        session = open_session(options_from_args(args))
    except TransportError as exc:
        _err(str(exc))
        return EXIT_FAILED

    node = WorldNode(
        sim,
        session,
        keys,
        opts,
        sim_error=SimError,
        err_is_tty=sys.stderr.isatty(),
        impairment=impairment,
    )
    previous = {}

    def on_signal(signum, frame) -> None:
        node.stop()

    for sig in (signal.SIGINT, signal.SIGTERM):
        previous[sig] = signal.signal(sig, on_signal)

    recorder = None
    status = EXIT_OK
    try:
        if recorder_cls is not None:
            # Subscribed before anything is published, so the record misses nothing.
            try:
                recorder = recorder_cls(session, keys, args.record)
                recorder.start()
            except Exception as exc:
                _err(f"--record {args.record}: {exc}")
                return EXIT_FAILED
        node.open()
        summary = node.run()
    finally:
        if recorder is not None:
            try:
                recorder.close()
            except Exception as exc:
                _err(f"--record {args.record}: could not finish the file: {exc}")
                status = EXIT_FAILED
        node.close()
        session.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    line = summary.line()
    if recorder is not None:
        line += f", recorded {sum(recorder.counts.values())} messages to {args.record}"
        if recorder.overflow:
            line += f" ({recorder.overflow} lost: the writer fell behind)"
        if recorder.error:
            _err(f"--record {args.record}: {recorder.error}")
            status = EXIT_FAILED
    print(line, flush=True)
    return status
