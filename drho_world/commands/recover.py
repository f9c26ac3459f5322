"""`drho-world recover IN OUT`: rewrite a run file whose recorder was killed into a proper MCAP.

Reads IN sequentially (no summary needed), keeps every record of every complete chunk (schemas,
channels, messages) plus metadata and attachments, and writes them to OUT with a summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def register(sub) -> None:
    p = sub.add_parser(
        "recover",
        help="rewrite a truncated run file (recorder killed) into a valid MCAP",
        description=(
            "Rewrite IN, whose recorder was killed before finishing it, into OUT: "
            "every complete chunk's schemas, channels and messages are kept."
        ),
    )
    p.add_argument("input", metavar="IN", help="truncated MCAP file")
    p.add_argument("output", metavar="OUT", help="MCAP file to write")
    p.set_defaults(func=run)


class RecoverResult:
    def __init__(self) -> None:
        self.messages = 0
        self.channels = 0
        self.schemas = 0
        self.metadata = 0
        self.orphans = 0  # messages whose channel record was lost
        self.truncated: str | None = None


def recover(src: str | Path, dst: str | Path) -> RecoverResult:
    """Copy every readable record of ``src`` into a new, finished MCAP ``dst``.

    Raises ``NotMcapError`` if ``src`` is not an MCAP file, ``RecordingError`` if ``dst`` cannot
    be written.
    """
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    from drho_world.recording.mcap_io import RecordingError, RunFile

    run = RunFile(src)
    res = RecoverResult()
    try:
        out = Path(dst).open("wb")
    except OSError as exc:
        raise RecordingError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    with out:
        w = Writer(out, compression=CompressionType.ZSTD)
        started = False
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for record in run.records():
            if isinstance(record, Header):
                if not started:
                    w.start(profile=record.profile, library=record.library or "drho-recover")
                    started = True
                continue
            if not started:  # a file without a header record: start with ours
                w.start(profile="", library="drho-recover")
                started = True
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = w.register_schema(
                        record.name, record.encoding, record.data
                    )
                    res.schemas += 1
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    if record.schema_id and record.schema_id not in schema_ids:
                        schema = 0  # its schema record was lost: keep the channel, schemaless
                    else:
                        schema = schema_ids.get(record.schema_id, 0)
                    channel_ids[record.id] = w.register_channel(
                        record.topic, record.message_encoding, schema, dict(record.metadata)
                    )
                    res.channels += 1
            elif isinstance(record, Message):
                cid = channel_ids.get(record.channel_id)
                if cid is None:
                    res.orphans += 1
                    continue
                w.add_message(
                    cid,
                    log_time=record.log_time,
                    data=record.data,
                    publish_time=record.publish_time,
                    sequence=record.sequence,
                )
                res.messages += 1
            elif isinstance(record, Metadata):
                w.add_metadata(record.name, dict(record.metadata))
                res.metadata += 1
            elif isinstance(record, Attachment):
                w.add_attachment(
                    record.create_time, record.log_time, record.name, record.media_type, record.data
                )
        if not started:
            w.start(profile="", library="drho-recover")
        w.finish()
    res.truncated = run.truncated
    return res


def run(args: argparse.Namespace) -> int:
    from drho_world.recording.mcap_io import NotMcapError, RecordingError

    src, dst = Path(args.input), Path(args.output)
    try:
        if dst.exists() and src.resolve() == dst.resolve():
            print("recover: OUT must differ from IN", file=sys.stderr)
            return 2
    except OSError:
        pass
    try:
        res = recover(src, dst)
    except NotMcapError as exc:
        print(f"recover: {exc}", file=sys.stderr)
        return 2
    except RecordingError as exc:
        print(f"recover: {exc}", file=sys.stderr)
        return 2
    state = f"input stopped: {res.truncated}" if res.truncated else "input was complete"
    print(
        f"recover: recovered {res.messages} messages on {res.channels} channels "
        f"({res.schemas} schemas) -> {dst}; {state}"
    )
    if res.orphans:
        print(f"recover: skipped {res.orphans} messages whose channel record was lost")
    return 0
