"""`drho-world view`: serve a running fleet to Foxglove over the SDK's WebSocket server."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

DEFAULT_PORT = 8765


def register(sub) -> None:
    from protocol.transport import add_transport_args

    p = sub.add_parser(
        "view",
        help="serve a running fleet live to Foxglove (WebSocket, sim time)",
        description=(
            "Subscribe to a fleet's map, truth, events, plans, scans, goals and diagnostics over "
            "Zenoh and serve them through the Foxglove SDK's WebSocket server: the scene in the "
            "world frame (obstacles, footprints, plans, goals; for one robot its safe regions, "
            "local map and predictions of the neighbours), LiDAR "
            "scans with their transforms, per-robot time series and collisions and goals "
            "reached as log entries, with sim time as the server's time. In Foxglove: Open "
            "connection, Foxglove WebSocket, ws://HOST:PORT (docs/foxglove-layout.json lays it "
            "out). It never slows the fleet down: callbacks only enqueue (bounded, oldest "
            "dropped) and a slow client only loses its own oldest messages. Stops on SIGINT or "
            "SIGTERM."
        ),
    )
    p.add_argument(
        "--namespace", default="default", help="run namespace drho/<ns>/... (default: default)"
    )
    p.add_argument(
        "--port",
        type=int,
        default=DEFAULT_PORT,
        metavar="PORT",
        help=f"WebSocket port to serve on, 0 = a free one (default: {DEFAULT_PORT})",
    )
    p.add_argument(
        "--host",
        default="127.0.0.1",
        metavar="ADDR",
        help="address to serve on; 0.0.0.0 for other machines (default: 127.0.0.1)",
    )
    p.add_argument(
        "--robot",
        default=None,
        metavar="NAME",
        help="robot whose safe regions, local map and predictions are drawn; the server "
        "parameter 'robot' changes it "
        "while the view runs (default: the map's first robot)",
    )
    p.add_argument(
        "--scene-rate",
        type=float,
        default=15.0,
        metavar="HZ",
        help="sim-time rate of scene, transform and motion updates (default: 15)",
    )
    p.add_argument("--quiet", action="store_true", help="print only errors")
    add_transport_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_world.foxglove.live import View
    from protocol.errors import ProtocolError
    from protocol.keys import Keys, check_chunk
    from protocol.transport import TransportError, open_session, options_from_args

    if not 0 <= args.port <= 65535:
        print("view: --port: expected 0 to 65535", file=sys.stderr)
        return 2
    if not args.scene_rate > 0:
        print("view: --scene-rate: expected > 0 Hz", file=sys.stderr)
        return 2
    try:
        keys = Keys(args.namespace)
        if args.robot is not None:
            check_chunk(args.robot, "--robot")
    except ProtocolError as exc:
        print(f"view: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        session = open_session(options_from_args(args))
    except TransportError as exc:
        print(f"view: {exc}", file=sys.stderr)
        return 2
    view = View(
        session,
        keys,
        host=args.host,
        port=args.port,
        robot=args.robot,
        scene_period_s=1.0 / args.scene_rate,
    )
    try:
        try:
            port = view.start()
        except Exception as exc:  # the SDK's server error (port in use, bad address)
            print(f"view: cannot serve on {args.host}:{args.port}: {exc}", file=sys.stderr)
            return 2
        if not args.quiet:
            print(
                f"view: serving namespace {keys.ns} on ws://{args.host}:{port} "
                "(Foxglove: Open connection, Foxglove WebSocket); Ctrl-C to stop",
                flush=True,
            )
        while not stop.wait(0.5):
            pass
    finally:
        view.close()
        try:
            session.close()
        except Exception:
            pass
    if not args.quiet:
        print(view.stats(), flush=True)
    return 0
