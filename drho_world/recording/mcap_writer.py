"""A streaming MCAP writer for the recorder: one chunk in memory, as bytes, never as objects.

The ``mcap`` library's ``Writer`` builds a ``Message`` dataclass, a ``BytesIO`` write per field and
a message-index tuple per message, and a new zstd context per chunk: about half the recorder's
writing cost at 16 robots. Here a message record is one ``struct.pack`` appended to the open
chunk's ``bytearray``; a full chunk is compressed with one reused zstd context, written and
flushed, and only its ``ChunkIndex`` (a few integers) is kept for the summary. Memory is bounded by
one chunk plus the file's channels, schemas and chunk indexes.

Layout written (what ``mcap.Writer`` writes with ``IndexType.ALL & ~IndexType.MESSAGE``): magic,
header, metadata records between chunks, schemas and channels inside the chunk that first uses
them, zstd chunks without message indexes; at ``finish`` a data end, a summary (schemas,
channels, statistics, chunk indexes, metadata indexes, summary offsets), the footer with its CRC
and the closing magic. Readers that read sequentially (``protocol.runfile``) need no summary.
"""

from __future__ import annotations

import struct
import zlib
from typing import BinaryIO

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
# opcode, record length, channel id, sequence, log time, publish time (then the payload)
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 2 + 4 + 8 + 8
# opcode, record length, start, end, uncompressed size, uncompressed crc, "zstd", records length
_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 4 + 8


class ChunkedWriter:
    """Writes an MCAP file to ``stream`` chunk by chunk (``add_message`` from one thread only).

    ``chunk_size``: uncompressed bytes after which ``add_message`` cuts the chunk itself.
    ``level``: zstd level (1: the recorder's payloads compress about as well as at 3, for less
    CPU).
    """

    def __init__(self, stream: BinaryIO, *, chunk_size: int = 256 * 1024, level: int = 1) -> None:
        import zstandard

        self._stream = stream
        self.chunk_size = int(chunk_size)
        self._zstd = zstandard.ZstdCompressor(level=level)
        self._rb = RecordBuilder()
        self._buf = bytearray()  # the open chunk's records, uncompressed
        self._n_in_chunk = 0
        self._t_start = 0
        self._t_end = 0
        self._offset = 0  # bytes written to the stream so far
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._per_channel: dict[int, int] = {}
        self.message_count = 0
        self.metadata_count = 0
        self._t_first = 0
        self._t_last = 0
        self._finished = False

    # -- records outside chunks

    def _emit(self, data: bytes | bytearray | memoryview) -> None:
        self._stream.write(data)
        self._offset += len(data)

    def _emit_records(self) -> None:
        self._emit(self._rb.end())

    def start(self, profile: str = "", library: str = "") -> None:
        self._emit(MCAP_MAGIC)
        Header(profile=profile, library=library).write(self._rb)
        self._emit_records()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record, between chunks (the open chunk is cut first)."""
        self._cut()
        offset = self._offset
        Metadata(name=name, metadata=dict(data)).write(self._rb)
        length = self._rb.count
        self._emit_records()
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))
        self.metadata_count += 1

    # -- records inside chunks

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._put_record(schema)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(
            id=len(self._channels) + 1,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata={},
        )
        self._channels.append(channel)
        self._put_record(channel)
        return channel.id

    def _put_record(self, record) -> None:
        # Into the open chunk, so a truncated file never holds a message before its channel.
        record.write(self._rb)
        self._buf += self._rb.end()

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        if self._n_in_chunk == 0:
            self._t_start = self._t_end = log_time
        elif log_time < self._t_start:
            self._t_start = log_time
        elif log_time > self._t_end:
            self._t_end = log_time
        buf = self._buf
        buf += _MESSAGE.pack(
            Opcode.MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time, publish_time
        )
        buf += data
        self._n_in_chunk += 1
        self._per_channel[channel_id] = self._per_channel.get(channel_id, 0) + 1
        if len(buf) >= self.chunk_size:
            self.flush()

    @property
    def buffered_messages(self) -> int:
        """Messages in the open chunk, not yet written."""
        return self._n_in_chunk

    @property
    def buffered_bytes(self) -> int:
        """Uncompressed bytes of the open chunk (what the writer holds besides its indexes)."""
        return len(self._buf)

    def _cut(self, force: bool = False) -> None:
        """Compress and write the open chunk (schemas and channels alone wait for a message,
        unless ``force``)."""
        if not self._n_in_chunk and not (force and self._buf):
            return
        raw = self._buf
        t0, t1 = (self._t_start, self._t_end) if self._n_in_chunk else (0, 0)
        packed = self._zstd.compress(raw)
        offset = self._offset
        head = _CHUNK_HEAD.pack(
            Opcode.CHUNK,
            _CHUNK_FIXED + len(packed),
            t0,
            t1,
            len(raw),
            zlib.crc32(raw),
            4,
            b"zstd",
            len(packed),
        )
        self._emit(head)
        self._emit(packed)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t0,
                message_end_time=t1,
                chunk_start_offset=offset,
                chunk_length=len(head) + len(packed),
                message_index_offsets={},
                message_index_length=0,
                compression="zstd",
                compressed_size=len(packed),
                uncompressed_size=len(raw),
            )
        )
        if not self._n_in_chunk:
            pass
        elif self.message_count == 0:
            self._t_first, self._t_last = t0, t1
        else:
            self._t_first = min(self._t_first, t0)
            self._t_last = max(self._t_last, t1)
        self.message_count += self._n_in_chunk
        self._n_in_chunk = 0
        self._buf = bytearray()

    def flush(self) -> None:
        """End the open chunk and hand everything written to the OS."""
        self._cut()
        self._stream.flush()

    def finish(self) -> None:
        """Cut the last chunk, write the summary and the footer (does not close the stream)."""
        if self._finished:
            return
        self._finished = True
        self._cut(force=True)  # channels registered after the last message stay in the data
        DataEnd(data_section_crc=0).write(self._rb)
        self._emit_records()

        summary_start = self._offset
        sb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            start = sb.count
            for r in records:
                r.write(sb)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + start,
                    group_length=sb.count - start,
                )
            )

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        stats = Statistics(
            message_count=self.message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=self.metadata_count,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_first,
            message_end_time=self._t_last,
            channel_message_counts=dict(self._per_channel),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + sb.count
        for o in offsets:
            o.write(sb)
        summary = sb.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        self._emit(summary)
        Footer(
            summary_start=summary_start,
            summary_offset_start=summary_offset_start,
            summary_crc=crc,
        ).write(self._rb)
        self._emit_records()
        self._emit(MCAP_MAGIC)
        self._stream.flush()
