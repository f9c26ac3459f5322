"""Reading drho run recordings (MCAP), tolerant of a file whose recorder was killed.

In ``protocol`` because both sides read recordings: the world's tools and the agent's replay.

A run file holds one channel per Zenoh key (topic = the full key expression, ``drho/<ns>/...``),
message encoding ``msgpack``, the raw payloads as received. Everything here reads the file
sequentially (no summary needed), so a truncated file yields every record up to its last complete
chunk; the reason reading stopped early is kept on ``RunFile.truncated``.

    run = RunFile("run.mcap")
    for m in run.messages(keys={"world/truth"}):
        truth = m.decode()
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

MCAP_MAGIC = b"\x89MCAP0\r\n"
DRHO_METADATA = "drho"  # header metadata: namespace, start wall time, drho version
STATS_METADATA = "drho.recorder"  # written at a clean close: per-key counts and malformed counts
# Bound on one record's length: a corrupt length field must not make the reader allocate GiBs.
RECORD_SIZE_LIMIT = 512 * 1024 * 1024


class RecordingError(Exception):
    """Base of the errors of reading or writing a run recording."""


class NotMcapError(RecordingError):
    """The file is missing, unreadable or not an MCAP file at all."""


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One recorded message, payload undecoded.

    ``key`` is the namespace-relative key (``robot/a/odom``); ``type_name`` the contract's message
    type for it (None outside the contract). Times in integer nanoseconds.
    """

    topic: str
    key: str
    type_name: str | None
    log_time_ns: int
    publish_time_ns: int
    data: bytes

    def decode(self) -> Any:
        """The decoded message; raises ``protocol.ProtocolError`` (malformed or unknown type)."""
        from protocol.codec import decode_named

        if self.type_name is None:
            from protocol.errors import ProtocolError

            raise ProtocolError(f"key {self.key!r} carries no contract message type", "key")
        return decode_named(self.type_name, self.data)


def relative_key(topic: str) -> str:
    """``drho/<ns>/rest`` -> ``rest``; any other topic is returned unchanged."""
    parts = topic.split("/", 2)
    if len(parts) == 3 and parts[0] == "drho":
        return parts[2]
    return topic


def check_mcap(path: str | Path) -> None:
    """Raise NotMcapError with the reason unless ``path`` starts with the MCAP magic."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise NotMcapError(f"{p}: cannot open: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        what = "empty file" if not head else "bad magic bytes"
        raise NotMcapError(f"{p}: not an MCAP file ({what})")


KeyFilter = Iterable[str] | Callable[[str], bool] | None


def _key_predicate(keys: KeyFilter) -> Callable[[str], bool]:
    if keys is None:
        return lambda _k: True
    if callable(keys):
        return keys
    wanted = frozenset(keys)
    return wanted.__contains__


class RunFile:
    """A recorded run, read sequentially; each iteration reopens the file.

    After an iteration finishes, ``truncated`` is None for a complete file, or the reason reading
    stopped early (the records before it were all yielded); ``complete`` says whether the footer
    was reached.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        check_mcap(self.path)
        self.truncated: str | None = None
        self.complete = False
        self.header_seen = False
        self.orphans = 0

    def records(self) -> Iterator[Any]:
        """Every mcap record in file order (chunks broken up), stopping at the first defect."""
        from mcap.records import Footer, Header
        from mcap.stream_reader import StreamReader

        self.truncated = None
        self.complete = False
        self.header_seen = False
        with self.path.open("rb") as f:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT)
            it = reader.records
            while True:
                try:
                    record = next(it)
                except StopIteration:
                    break
                except Exception as exc:  # truncation surfaces as many unrelated error types
                    if not self.complete:  # past the footer only the closing magic is missing
                        self.truncated = _describe(exc, f)
                    break
                if isinstance(record, Footer):
                    self.complete = True
                elif isinstance(record, Header):
                    self.header_seen = True
                yield record
        if not self.complete and self.truncated is None:
            self.truncated = "no footer (recorder did not finish the file)"

    def messages(self, keys: KeyFilter = None) -> Iterator[RawMessage]:
        """Messages in file (= receive) order, optionally only those whose relative key matches.

        ``keys``: a set of relative keys, a predicate on the relative key, or None for all.
        Messages whose channel or schema record was lost are skipped (counted in ``orphans``).
        """
        from mcap.records import Channel, Message, Schema

        from protocol.keys import message_type_for_relative

        want = _key_predicate(keys)
        channels: dict[int, tuple[str, str, str | None, bool]] = {}
        self.orphans = 0
        for record in self.records():
            if isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    self.orphans += 1
                    continue
                topic, rel, type_name, wanted = ch
                if wanted:
                    yield RawMessage(
                        topic,
                        rel,
                        type_name,
                        record.log_time,
                        record.publish_time,
                        bytes(record.data),
                    )
            elif isinstance(record, Channel):
                rel = relative_key(record.topic)
                channels[record.id] = (
                    record.topic,
                    rel,
                    message_type_for_relative(rel),
                    bool(want(rel)),
                )
            elif isinstance(record, Schema):
                pass  # types come from the key contract, not from the schema name

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name wins).

        A complete file is read through its summary index (fast); otherwise sequentially.
        """
        out = _metadata_from_summary(self.path)
        if out is not None:
            return out
        from mcap.records import Metadata

        out = {}
        for record in self.records():
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
        return out

    def recorder_stats(self) -> dict | None:
        """The recorder's close-time statistics (``counts``, ``malformed``, ``overflow``), or None
        when the file was not closed cleanly."""
        meta = self.metadata().get(STATS_METADATA)
        if not meta:
            return None
        try:
            return {
                "counts": json.loads(meta["counts"]),
                "malformed": json.loads(meta["malformed"]),
                "overflow": int(meta.get("overflow", "0")),
            }
        except (KeyError, ValueError, TypeError):
            return None


def _metadata_from_summary(path: Path) -> dict[str, dict[str, str]] | None:
    from mcap.reader import SeekingReader

    try:
        with path.open("rb") as f:
            reader = SeekingReader(f, record_size_limit=RECORD_SIZE_LIMIT)
            if reader.get_summary() is None:
                return None
            return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception:  # no footer / summary: fall back to the sequential read
        return None


def _describe(exc: Exception, f) -> str:
    try:
        where = f" near byte {f.tell()}"
    except (OSError, ValueError):
        where = ""
    text = str(exc) or type(exc).__name__
    return f"file ends or is corrupt{where}: {type(exc).__name__}: {text}"
