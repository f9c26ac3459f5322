"""``drho-world goal NAME X Y``: send one robot a new goal (a single waypoint) at run time."""

from __future__ import annotations

import argparse
import math
import sys
import time

from protocol.transport import add_transport_args

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
RESEND_S = 0.5  # wall s between re-sends of the goal until its agent answers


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
            "the goal the agent acknowledges). Stamped with the world's current sim time when "
            "a clock is heard; re-sent every 0.5 s until the robot's agent answers on "
            "robot/NAME/goal_ack. Exit 0 once the agent accepted it, 1 if it refused it (the "
            "reason is printed) or did not answer within --wait, 2 on a usage error."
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
        default=5.0,
        metavar="S",
        help="wall seconds to wait for the agent's answer (default: 5)",
    )
    add_transport_args(p, hub=False)
    p.set_defaults(func=run)


def _err(msg: str) -> None:
    print(f"drho-world goal: {msg}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    import secrets

    import numpy as np
    import zenoh

    from protocol import Clock, Goal, GoalAck, Keys, ProtocolError, Waypoint, decode, encode
    from protocol.messages import MAX_POS_M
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
    if max(abs(args.x), abs(args.y)) > MAX_POS_M:
        _err(f"X Y: expected coordinates within +-{MAX_POS_M:g} m, got ({args.x:g}, {args.y:g})")
        return EXIT_USAGE
    try:
        session = open_session(options_from_args(args))
    except TransportError as exc:
        _err(str(exc))
        return EXIT_FAILED
    goal_id = 1 + secrets.randbelow(2**53 - 1)
    answer: list = []
    stamp = 0.0
    try:
        clock = session.declare_subscriber(keys.clock(), zenoh.handlers.RingChannel(1))

        def on_ack(sample) -> None:
            try:
                ack = decode(GoalAck, sample.payload.to_bytes())
            except ProtocolError:
                return
            if ack.id == goal_id:
                answer.append(ack)

        acks = session.declare_subscriber(keys.goal_ack(args.name), on_ack)
        pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        wp = Waypoint(
            p=np.array([args.x, args.y]), t=args.t, v=None if args.v is None else np.array(args.v)
        )
        deadline = time.monotonic() + max(0.0, args.wait)
        next_put = 0.0
        # Re-sent until the agent answers: a put reaches only the peers this session is linked
        # to so far, and the link to the agent may still be forming.
        while not answer and time.monotonic() < deadline:
            sample = clock.try_recv()
            if sample is not None:
                try:
                    stamp = decode(Clock, sample.payload.to_bytes()).stamp
                except ProtocolError:
                    pass
            if time.monotonic() >= next_put:
                pub.put(encode(Goal(stamp=stamp, waypoints=(wp,), id=goal_id)))
                next_put = time.monotonic() + RESEND_S
            time.sleep(0.01)
        pub.undeclare()
        acks.undeclare()
        clock.undeclare()
    finally:
        session.close()
    where = f"({args.x:g}, {args.y:g})" + (f" at t={args.t:g}s" if args.t is not None else "")
    if not answer:
        _err(
            f"goal {where} for {args.name}: no answer from its agent within {args.wait:g} s "
            f"on {keys.goal_ack(args.name)} (is the run going, with this namespace and "
            "transport?)"
        )
        return EXIT_FAILED
    ack = answer[0]
    if not ack.accepted:
        _err(f"goal {where} refused by {args.name}: {ack.reason}")
        return EXIT_FAILED
    print(f"goal {where} accepted by {args.name} (sim t={ack.stamp:.2f}s)")
    return EXIT_OK
