"""Opening a Zenoh session from command-line flags (the one place both CLIs build a config).

Defaults keep everything on loopback and deterministic: peer mode, multicast scouting off, gossip
on (so peers that connect to one hub find each other and form a mesh; a hub alone does not route
between peers), every process listening on ``tcp/127.0.0.1:0`` unless told otherwise. The world
listens on ``DEFAULT_HUB``; every other process connects to it. ``--zenoh-config FILE`` loads a full
Zenoh config (see ``deploy/``) and the flags are applied on top of it.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_HUB = "tcp/127.0.0.1:7447"
LOOPBACK_ANY = "tcp/127.0.0.1:0"


class TransportError(RuntimeError):
    """The Zenoh session could not be configured or opened."""


@dataclass
class TransportOptions:
    mode: str | None = "peer"  # None: keep the config file's mode
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    config_file: str | None = None


def add_transport_args(parser: argparse.ArgumentParser, hub: bool = False) -> None:
    """Add ``--mode --listen --connect --zenoh-config`` to a parser.

    ``hub``: this process is the one the others connect to (the world): it listens on
    ``DEFAULT_HUB`` by default instead of connecting to it.
    """
    g = parser.add_argument_group("zenoh transport")
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help="Zenoh session mode (default: peer, or the --zenoh-config file's mode)",
    )
    g.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=(
            "endpoint to listen on, repeatable (default: "
            + (DEFAULT_HUB if hub else LOOPBACK_ANY)
            + ")"
        ),
    )
    g.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=(
            "endpoint to connect to, repeatable (default: " + ("none" if hub else DEFAULT_HUB) + ")"
        ),
    )
    g.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="Zenoh JSON5 config file; the flags above override its endpoints and mode",
    )
    parser.set_defaults(_transport_hub=hub)


def options_from_args(args: argparse.Namespace) -> TransportOptions:
    hub = getattr(args, "_transport_hub", False)
    listen = args.listen
    connect = args.connect
    if args.zenoh_config is None:
        if listen is None:
            listen = [DEFAULT_HUB if hub else LOOPBACK_ANY]
        if connect is None:
            connect = [] if hub else [DEFAULT_HUB]
    mode = args.mode if args.mode or args.zenoh_config else "peer"
    return TransportOptions(mode, listen or [], connect or [], args.zenoh_config)


def make_config(opts: TransportOptions):
    import zenoh

    if opts.config_file:
        path = Path(opts.config_file)
        if not path.is_file():
            raise TransportError(f"--zenoh-config: no such file: {path}")
        try:
            cfg = zenoh.Config.from_file(str(path))
        except Exception as exc:
            raise TransportError(f"--zenoh-config {path}: {exc}") from None
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "true")
    try:
        if opts.mode:
            cfg.insert_json5("mode", json.dumps(opts.mode))
        if opts.listen:
            cfg.insert_json5("listen/endpoints", json.dumps(opts.listen))
        if opts.connect:
            cfg.insert_json5("connect/endpoints", json.dumps(opts.connect))
    except Exception as exc:
        raise TransportError(f"invalid Zenoh endpoint or mode: {exc}") from None
    return cfg


def open_session(opts: TransportOptions):
    """Open a Zenoh session; raises TransportError with the reason."""
    import zenoh

    cfg = make_config(opts)
    try:
        return zenoh.open(cfg)
    except Exception as exc:
        raise TransportError(f"cannot open Zenoh session ({opts}): {exc}") from None
