"""The run recorder: every message under ``drho/<ns>/**`` into one MCAP file, streamed to disk.

``RunWriter`` is the file side (no Zenoh): one channel per key (topic = the full key expression,
message encoding ``msgpack``, the key's JSON Schema registered once per type), the payload exactly
as received (malformed included, but counted), log time = receive time, publish time = the
message's sim ``stamp``. It cuts zstd chunks itself and flushes each to the OS at once, so a killed
recorder leaves a file readable to its last chunk (at most ``chunk_size`` bytes or
``flush_interval_s`` of data lost).

``Recorder`` adds the Zenoh side: a subscriber whose callback only enqueues (bounded queue,
overflow counted), a writer thread, and a ``ready/recorder`` liveliness token.
"""

from __future__ import annotations

import collections
import json
import logging
import math
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import msgpack

from drho_world.recording.mcap_io import DRHO_METADATA, STATS_METADATA, RecordingError
from drho_world.recording.mcap_writer import ChunkedWriter
from protocol import codec, schemas
from protocol.errors import ProtocolError
from protocol.keys import Keys, message_type_for_relative
from protocol.messages import PROTOCOL_VERSION

log = logging.getLogger(__name__)

MESSAGE_ENCODING = "msgpack"
SCHEMA_ENCODING = "jsonschema"
_MAX_TIME_NS = 2**63 - 1
# What makes a payload malformed to the recorder: "full", it does not decode as its type (every
# field validated, as a receiver would: about half the recorder's CPU at 16 robots); "envelope",
# it is not a msgpack map of this protocol version with a finite stamp.
CHECKS = ("full", "envelope")


def drho_version() -> str:
    try:
        from importlib.metadata import version

        return version("drho")
    except Exception:
        return "unknown"


class RunWriter:
    """Writes one run's messages to an MCAP file (``write`` from a single thread only)."""

    def __init__(
        self,
        path: str | Path,
        keys: Keys,
        *,
        chunk_size: int = 256 * 1024,
        flush_interval_s: float = 1.0,
        start_wall_ns: int | None = None,
        check: str = "full",
    ) -> None:
        if check not in CHECKS:
            raise RecordingError(f"check: expected one of {', '.join(CHECKS)}, got {check!r}")
        if chunk_size < 1:
            raise RecordingError(f"chunk_size: expected >= 1 byte, got {chunk_size}")
        self.path = Path(path)
        self.keys = keys
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = float(flush_interval_s)
        self.check = check
        self._stamp = self._decoded_stamp if check == "full" else self._envelope_stamp
        try:
            self._stream = self.path.open("wb")
        except OSError as exc:
            raise RecordingError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        # No message indexes (sequential readers need none): the writer holds one chunk's bytes
        # and a few integers per chunk, whatever the run's length.
        self._w = ChunkedWriter(self._stream, chunk_size=self.chunk_size)
        self._w.start(profile="", library=f"drho-recorder/{drho_version()}")
        start_ns = time.time_ns() if start_wall_ns is None else int(start_wall_ns)
        self._w.add_metadata(
            DRHO_METADATA,
            {
                "namespace": keys.ns,
                "start_wall_time": datetime.fromtimestamp(start_ns / 1e9, UTC).isoformat(),
                "start_wall_time_ns": str(start_ns),
                "drho_version": drho_version(),
                "protocol_version": str(PROTOCOL_VERSION),
            },
        )
        self._stream.flush()
        self._schemas: dict[str, int] = {}
        # key -> [channel id, relative key, type name, next sequence, messages]: one lookup a
        # message
        self._channels: dict[str, list] = {}
        self.malformed: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False

    @property
    def counts(self) -> dict[str, int]:
        """Relative key -> messages written."""
        out: dict[str, int] = {}
        for ch in list(self._channels.values()):
            if ch[4]:
                out[ch[1]] = out.get(ch[1], 0) + ch[4]
        return out

    def _channel(self, key: str) -> list:
        try:
            rel = self.keys.relative(key)
        except ProtocolError:
            rel = key
        type_name = message_type_for_relative(rel)
        schema_id = 0  # keys outside the contract get a schemaless channel
        if type_name is not None:
            schema_id = self._schemas.get(type_name, 0)
            if not schema_id:
                schema_id = self._w.register_schema(
                    type_name, SCHEMA_ENCODING, schemas.json_schema_bytes(type_name)
                )
                self._schemas[type_name] = schema_id
        cid = self._w.register_channel(key, MESSAGE_ENCODING, schema_id)
        self._channels[key] = ch = [cid, rel, type_name, 0, 0]
        return ch

    def write(self, key: str, data: bytes, log_time_ns: int) -> None:
        """Record one payload received on full key ``key`` at wall time ``log_time_ns``."""
        if self._closed:
            raise RecordingError("write after close")
        ch = self._channels.get(key) or self._channel(key)
        publish_ns = log_time_ns
        type_name = ch[2]
        if type_name is not None:
            stamp = self._stamp(type_name, data)
            if stamp is None:
                rel = ch[1]
                self.malformed[rel] = self.malformed.get(rel, 0) + 1
            else:
                ns = round(stamp * 1e9)
                if 0 <= ns <= _MAX_TIME_NS:
                    publish_ns = ns
        seq = ch[3]
        ch[3] = (seq + 1) & 0xFFFFFFFF
        ch[4] += 1
        w = self._w
        w.add_message(ch[0], log_time_ns, data, publish_ns, seq)
        if not w.buffered_messages:  # the writer cut a full chunk (and flushed it)
            self._last_flush = time.monotonic()

    @staticmethod
    def _decoded_stamp(type_name: str, data: bytes) -> float | None:
        """The stamp of a payload that decodes as its type, fields validated; None if malformed."""
        try:
            return codec.decode_named(type_name, data).stamp
        except ProtocolError:
            return None

    @staticmethod
    def _envelope_stamp(type_name: str, data: bytes) -> float | None:
        """The stamp of a payload that is a msgpack map of the protocol's version with a finite
        ``stamp``; None otherwise. The fields are left to the receivers to validate."""
        try:
            raw = msgpack.unpackb(data, raw=False, strict_map_key=True)
        except Exception:  # msgpack raises several unrelated types on garbage
            return None
        if not isinstance(raw, dict) or raw.get(codec.VERSION_FIELD) != PROTOCOL_VERSION:
            return None
        stamp = raw.get("stamp")
        if isinstance(stamp, bool) or not isinstance(stamp, (int, float)):
            return None
        return float(stamp) if math.isfinite(stamp) else None

    def tick(self) -> None:
        """Flush a partly filled chunk that has waited ``flush_interval_s``."""
        waited = time.monotonic() - self._last_flush
        if self._w.buffered_messages and waited >= self.flush_interval_s:
            self.flush()

    def flush(self) -> None:
        """End the current chunk and hand it to the OS."""
        self._w.flush()
        self._last_flush = time.monotonic()

    def close(self, overflow: int = 0) -> None:
        """Write the statistics metadata and the summary, then close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._w.add_metadata(
                STATS_METADATA,
                {
                    "counts": json.dumps(self.counts, sort_keys=True),
                    "malformed": json.dumps(self.malformed, sort_keys=True),
                    "overflow": str(int(overflow)),
                },
            )
            self._w.finish()
        finally:
            self._stream.close()


_STOP = object()


_BATCH = 64  # messages written between two pulls from Zenoh
_CHANNEL_SIZE = 4096  # samples Zenoh's channel holds before its receive blocks


class Recorder:
    """Records every key of ``keys``' namespace heard on ``session`` to ``path``.

    The subscriber hands samples to a Zenoh FIFO channel (in Rust) that the writer thread polls:
    no Python callback and no thread switch per message. It copies them into a bounded backlog
    and writes from that. A full backlog leaves samples in Zenoh's channel, and a full channel
    blocks Zenoh's receive rather than drop (publishers of recorded keys then block), so
    ``overflow`` stays 0; after a write error the thread keeps draining so Zenoh never blocks.
    """

    def __init__(
        self,
        session,
        keys: Keys,
        path: str,
        *,
        chunk_size: int = 256 * 1024,
        queue_size: int = 65536,
        flush_interval_s: float = 1.0,
        check: str = "full",
    ) -> None:
        self.session = session
        self.keys = keys
        self.path = str(path)
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.check = check
        self.queue_size = int(queue_size)
        self._writer: RunWriter | None = None
        self._thread: threading.Thread | None = None
        self._sub = None
        self._handler = None
        self._token = None
        self._lock = threading.Lock()
        self._closed = False
        self._stopping = threading.Event()
        self._backlog: collections.deque = collections.deque()
        self.overflow = 0  # messages dropped because the writer fell behind (none: it blocks)
        self.error: str | None = None  # first write error (the recorder then only counts)

    @property
    def counts(self) -> dict[str, int]:
        """Relative key -> messages written."""
        return dict(self._writer.counts) if self._writer else {}

    @property
    def malformed(self) -> dict[str, int]:
        """Relative key -> payloads written that failed to decode."""
        return dict(self._writer.malformed) if self._writer else {}

    def start(self) -> None:
        import zenoh

        self._writer = RunWriter(
            self.path,
            self.keys,
            chunk_size=self.chunk_size,
            flush_interval_s=self.flush_interval_s,
            check=self.check,
        )
        self._put_kind = zenoh.SampleKind.PUT
        self._sub = self.session.declare_subscriber(
            self.keys.all(), zenoh.handlers.FifoChannel(_CHANNEL_SIZE)
        )
        # Kept apart from the subscriber: it still yields what was queued once that is undeclared.
        self._handler = self._sub.handler
        self._thread = threading.Thread(target=self._run, name="recorder-writer", daemon=True)
        self._thread.start()
        self._token = self.session.liveliness().declare_token(self.keys.ready("recorder"))

    def _pull(self) -> bool:
        """Copy what Zenoh has queued into the backlog (up to ``queue_size`` items); False once the
        channel is undeclared and empty.

        Samples leave Zenoh's channel at once, copied: a queued sample pins the receive buffer its
        payload lies in (up to 64 KiB for a 100-byte message), a copy only its own bytes.
        """
        import zenoh

        backlog = self._backlog
        room = self.queue_size - len(backlog)
        recv = self._handler.try_recv
        put = self._put_kind
        now = time.time_ns
        while room > 0:
            try:
                sample = recv()
            except zenoh.ZError:  # undeclared and empty
                return False
            if sample is None:
                return True
            if sample.kind == put and self.error is None:  # after an error: drain, drop
                backlog.append((str(sample.key_expr), sample.payload.to_bytes(), now()))
                room -= 1
        return True  # backlog full: Zenoh's channel fills next, then blocks its receive

    def _write_some(self, n: int) -> None:
        backlog, w = self._backlog, self._writer
        for _ in range(min(n, len(backlog))):
            item = backlog.popleft()
            if self.error is None:
                try:
                    w.write(*item)
                except Exception as exc:  # disk full, closed file...: keep the process alive
                    self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        self.error = f"{type(exc).__name__}: {exc}"
        log.error("recorder: writing %s failed: %s", self.path, self.error)

    def _run(self) -> None:
        # Polled, not woken per message: a thread woken by each of the ~2700 messages a second of
        # a 16-robot fleet pays a thread switch and a GIL hand-over each. Log times are taken
        # when a sample is pulled, so they lag its receipt by at most the poll interval (or the
        # writing of one batch).
        poll_s = max(0.005, min(0.02, self.flush_interval_s / 4))
        w = self._writer
        listening = True
        while True:
            stop = self._stopping.is_set()  # set after the undeclare
            if listening:
                listening = self._pull()
                if stop and len(self._backlog) < self.queue_size:
                    listening = False  # emptied since the undeclare: nothing more can come
            if self._backlog:
                self._write_some(_BATCH)  # then pull again: Zenoh's channel stays near empty
                continue
            if self.error is None:
                try:
                    w.tick()
                except Exception as exc:
                    self._fail(exc)
            if not listening:
                return
            if not stop:
                time.sleep(poll_s)

    def close(self) -> None:
        """Stop listening, write what is queued, finish the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for handle in (self._token, self._sub):
            if handle is not None:
                try:
                    handle.undeclare()
                except Exception as exc:  # session already closed
                    log.debug("recorder: undeclare: %s", exc)
        self._stopping.set()
        if self._thread is not None:
            self._thread.join()
        if self._writer is not None:
            try:
                self._writer.close(overflow=self.overflow)
            except Exception as exc:
                self.error = self.error or f"{type(exc).__name__}: {exc}"
                log.error("recorder: finishing %s failed: %s", self.path, exc)
