"""``drho-world goal NAME X Y``: send one robot a new goal (a single waypoint) at run time."""

from __future__ import annotations

import argparse
import math
import sys
import time

from protocol.transport import add_transport_args

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def _finite(text: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(x):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return x


def register(sub) -> None:
    p = sub.add_parser(
        "goal",
        help="send a robot a new goal (one waypoint) while a run is going",
        description=(
            "Publish one Goal with a single waypoint on drho/<NS>/robot/NAME/goal; it replaces "
            "the robot's waypoint list (its agent replans, the world judges 'reached' against "
            "it). Stamped with the world's current sim time when a clock is heard. Exit 0 once "
            "delivered to a subscriber, 1 if nobody subscribed within --wait."
        ),
    )
    p.add_argument("name", help="robot name")
    p.add_argument("x", type=_finite, help="goal x, m (world frame)")
    p.add_argument("y", type=_finite, help="goal y, m (world frame)")
    p.add_argument(
        "--t",
        type=_finite,
        default=None,
        metavar="T",
        help="desired arrival sim time, s (default: none, as soon as possible)",
    )
    p.add_argument(
        "--v",
        type=_finite,
        nargs=2,
        default=None,
        metavar=("VX", "VY"),
        help="velocity at the goal, m/s (default: none, i.e. stop there)",
    )
    p.add_argument(
        "--namespace", default="default", help="key namespace of the run (default: default)"
    )
    p.add_argument(
        "--wait",
        type=_finite,
        default=3.0,
        metavar="S",
        help="wall seconds to wait for a subscriber to the goal key (default: 3)",
    )
    add_transport_args(p, hub=False)
    p.set_defaults(func=run)


def _err(msg: str) -> None:
    print(f"drho-world goal: {msg}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import zenoh

    from protocol import Clock, Goal, Keys, ProtocolError, Waypoint, decode, encode
    from protocol.transport import TransportError, open_session, options_from_args

    try:
        keys = Keys(args.namespace)
        key = keys.goal(args.name)
    except ProtocolError as exc:
        _err(str(exc))
        return EXIT_USAGE
    if args.t is not None and args.t < 0:
        _err(f"--t: expected a sim time >= 0, got {args.t}")
        return EXIT_USAGE
    try:
        session = open_session(options_from_args(args))
    except TransportError as exc:
        _err(str(exc))
        return EXIT_FAILED
    try:
        clock = session.declare_subscriber(keys.clock(), zenoh.handlers.RingChannel(1))
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + max(0.0, args.wait)
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        matched = pub.matching_status.matching
        stamp = 0.0
        clock_deadline = time.monotonic() + (0.5 if matched else 0.0)
        while True:
            sample = clock.try_recv()
            if sample is not None:
                try:
                    stamp = decode(Clock, sample.payload.to_bytes()).stamp
                except ProtocolError:
                    pass
                break
            if time.monotonic() >= clock_deadline:
                break
            time.sleep(0.01)
        wp = Waypoint(
            p=np.array([args.x, args.y]), t=args.t, v=None if args.v is None else np.array(args.v)
        )
        pub.put(encode(Goal(stamp=stamp, waypoints=(wp,))))
        time.sleep(0.2)  # let the put leave before the session closes
        pub.undeclare()
        clock.undeclare()
    finally:
        session.close()
    where = f"({args.x:g}, {args.y:g})" + (f" at t={args.t:g}s" if args.t is not None else "")
    if not matched:
        _err(
            f"published goal {where} on {key}, but nobody subscribed within {args.wait:g} s "
            "(is the run going, with this namespace and transport?)"
        )
        return EXIT_FAILED
    print(f"goal {where} sent to {args.name} (sim t={stamp:.2f}s)")
    return EXIT_OK
