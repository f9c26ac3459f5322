"""``drho-agent router``: a site's Zenoh router as a small Python process (see ``deploy/``)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from protocol.transport import DEFAULT_HUB

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2


def register(sub) -> None:
    p = sub.add_parser(
        "router",
        help="run a Zenoh router that robots, the world and tools connect to (multi-host)",
        description=(
            "Open a Zenoh session in router mode and route between every client and peer that "
            "connects to it, and to other routers it connects to, until SIGINT/SIGTERM (exit "
            "0). Prints the endpoints it listens on. The mode is always router; --listen and "
            "--connect replace the endpoint lists of --zenoh-config. See deploy/README.md."
        ),
    )
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on, repeatable (default: the config file's, or "
        f"{DEFAULT_HUB} without one)",
    )
    p.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="another router to connect to, repeatable (default: the config file's, or none)",
    )
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file, e.g. deploy/router.json5",
    )
    p.add_argument(
        "--no-adminspace",
        action="store_true",
        help="do not serve the read-only admin space @/<zid>/router (then port 0 "
        "endpoints are printed unresolved)",
    )
    p.add_argument(
        "--quiet", action="store_true", help="do not log sessions connecting and disconnecting"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_agent.router import Router, router_options
    from protocol.transport import TransportError

    prog = "drho-agent router"
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())

    opts = router_options(args.listen, args.connect, args.zenoh_config)
    try:
        router = Router(
            opts, adminspace=not args.no_adminspace, log=None if args.quiet else sys.stderr
        )
    except TransportError as exc:  # bad file, endpoint or value
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        return EXIT_USAGE
    try:
        router.open()
    except TransportError as exc:  # e.g. the port is taken
        print(f"{prog}: {exc}", file=sys.stderr, flush=True)
        return EXIT_FAILED
    try:
        print(
            f"{prog}: {router.zid()} listening on {' '.join(router.locators()) or 'nothing'}"
            + (f", connecting to {' '.join(opts.connect)}" if opts.connect else ""),
            flush=True,
        )
        while not stop.wait(0.5):
            pass
        still = len(router.connected())
    finally:
        router.close()
    s = router.stats
    print(
        f"{prog}: stopped; {s.opened} sessions connected, {s.closed} disconnected, "
        f"{still} still connected at exit",
        file=sys.stderr,
        flush=True,
    )
    return EXIT_OK
