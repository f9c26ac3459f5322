"""`drho-world record --out FILE`: record every message of a namespace until SIGINT/SIGTERM."""

from __future__ import annotations

import argparse
import signal
import sys
import threading


def register(sub) -> None:
    from protocol.transport import add_transport_args

    p = sub.add_parser(
        "record",
        help="record every message under drho/<ns>/** to an MCAP file",
        description=(
            "Subscribe to drho/<ns>/** and stream every message to an MCAP file "
            "(one channel per key, raw msgpack payloads, zstd chunks) until SIGINT or "
            "SIGTERM, then finish the file and print per-key counts."
        ),
    )
    p.add_argument("--out", required=True, metavar="FILE", help="MCAP file to write")
    p.add_argument("--namespace", default="default", help="run namespace (default: default)")
    p.add_argument(
        "--chunk-size",
        type=int,
        default=256 * 1024,
        metavar="BYTES",
        help="uncompressed bytes per chunk (default: 262144)",
    )
    p.add_argument(
        "--flush-interval",
        type=float,
        default=1.0,
        metavar="S",
        help="flush a partial chunk after this many wall seconds (default: 1)",
    )
    p.add_argument(
        "--check",
        choices=("full", "envelope"),
        default="full",
        help=(
            "what counts a payload as malformed: full, it does not decode as its type (every "
            "field validated; about half the recorder's CPU); envelope, it is not a msgpack map "
            "of this protocol version with a finite stamp (default: full)"
        ),
    )
    p.add_argument("--quiet", action="store_true", help="print only errors")
    add_transport_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drho_world.recording.mcap_io import RecordingError
    from drho_world.recording.recorder import Recorder
    from protocol.errors import ProtocolError
    from protocol.keys import Keys
    from protocol.transport import TransportError, options_from_args

    if args.chunk_size < 1024:
        print("record: --chunk-size: expected >= 1024 bytes", file=sys.stderr)
        return 2
    if not args.flush_interval > 0:
        print("record: --flush-interval: expected > 0 s", file=sys.stderr)
        return 2
    try:
        keys = Keys(args.namespace)
    except ProtocolError as exc:
        print(f"record: --namespace: {exc}", file=sys.stderr)
        return 2

    stop = threading.Event()

    def on_signal(signum, _frame):
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    try:
        session = open_recorder_session(options_from_args(args))
    except TransportError as exc:
        print(f"record: {exc}", file=sys.stderr)
        return 2
    rec = Recorder(
        session,
        keys,
        args.out,
        chunk_size=args.chunk_size,
        flush_interval_s=args.flush_interval,
        check=args.check,
    )
    try:
        try:
            rec.start()
        except RecordingError as exc:
            print(f"record: {exc}", file=sys.stderr)
            return 2
        if not args.quiet:
            print(f"record: writing {args.out} (namespace {keys.ns}); Ctrl-C to stop", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        rec.close()
        try:
            session.close()
        except Exception:
            pass
    if rec.error:
        print(f"record: {rec.error}", file=sys.stderr)
    if not args.quiet:
        print(format_counts(rec.counts, rec.malformed, rec.overflow, args.out), flush=True)
    return 1 if rec.error else 0


def open_recorder_session(opts):
    """The recorder's Zenoh session: the transport's usual one, without shared memory.

    Zenoh puts payloads over 3 KiB (every agent's ``diag``) into a 16 MiB shared-memory pool per
    publisher; a subscriber maps each pool it hears from, and the touched pages count in its RSS:
    16 agents' pools made 280 of the recorder's 390 MB. The recorder copies every payload out at
    once, so shared memory saves it nothing; without it its peers send those over TCP.
    """
    import zenoh

    from protocol.transport import TransportError, make_config

    cfg = make_config(opts)
    try:
        cfg.insert_json5("transport/shared_memory/enabled", "false")
        return zenoh.open(cfg)
    except Exception as exc:
        raise TransportError(f"cannot open Zenoh session ({opts}): {exc}") from None


def format_counts(
    counts: dict[str, int], malformed: dict[str, int], overflow: int, path: str
) -> str:
    total = sum(counts.values())
    lines = [f"record: {total} messages on {len(counts)} keys -> {path}"]
    width = max((len(k) for k in counts), default=3)
    for key in sorted(counts):
        bad = malformed.get(key, 0)
        note = f"  ({bad} malformed)" if bad else ""
        lines.append(f"  {key:<{width}}  {counts[key]:>8}{note}")
    if overflow:
        lines.append(f"  dropped (writer fell behind): {overflow}")
    return "\n".join(lines)
