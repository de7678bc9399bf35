"""A small, fast MCAP writer (chunked, indexed, with summary) for rosbag2 bags.

The ``mcap`` package's :class:`mcap.writer.Writer` builds a Python record
object per message (about 6 µs each), which is too slow for the patient's
~600 messages per simulated second in batch runs.  This writer produces the
same file structure (MCAP spec v0: header, chunks with schema/channel/message
records, one message-index record per channel after each chunk, data end,
summary with schemas, channels, statistics, chunk and metadata indexes,
summary offsets, footer) with two fast paths:

* :meth:`McapFileWriter.add_message` appends one record to a ``bytearray``
  (about 1 µs);
* :meth:`McapFileWriter.add_block` appends many pre-built message records at
  once (built with numpy by :mod:`.batch`), with their index entries as arrays.

Non-hot records (header, schema, channel, metadata, summary) are written with
the ``mcap`` package's record classes so their layout is the library's.
"""

from __future__ import annotations

import struct
import zlib
from array import array
from collections import defaultdict
from typing import BinaryIO

import lz4.frame
import numpy as np
import zstandard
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

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])

#: Message record prefix: opcode, record length, channel id, sequence, log time, publish time.
MESSAGE_PREFIX = struct.Struct("<BQHIQQ")
MESSAGE_PREFIX_SIZE = MESSAGE_PREFIX.size  # 31
_CHUNK_HEAD = struct.Struct("<BQQQQI")  # opcode, length, start, end, uncompressed size, crc
_MESSAGE_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, records length
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")

COMPRESSIONS = ("zstd", "lz4", "")


def _compressor(compression: str, level: int | None):
    """A ``bytes -> bytes`` compression function for the chunk payloads."""
    if compression == "zstd":
        ctx = zstandard.ZstdCompressor(level=3 if level is None else level)
        return ctx.compress
    if compression == "lz4":
        return lz4.frame.compress
    if compression == "":
        return bytes
    raise ValueError(f"unknown compression {compression!r}")


class McapFileWriter:
    """Write an MCAP file to a binary stream (see the module docstring).

    :param stream: binary output (the caller flushes/fsyncs and closes it).
    :param compression: ``"zstd"``, ``"lz4"`` or ``""``.
    :param chunk_size: a chunk is closed once its uncompressed records exceed this.
    :param level: zstd compression level (default 3, as the ``mcap`` package).
    """

    def __init__(
        self,
        stream: BinaryIO,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        level: int | None = None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"unknown compression {compression!r}")
        self._stream = stream
        self._compression = compression
        self._compress = _compressor(compression, level)
        self._chunk_size = int(chunk_size)
        self._pos = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = defaultdict(int)
        self._message_count = 0
        self._start: int | None = None
        self._end: int | None = None
        self._metadata_count = 0
        self._finished = False
        self._reset_chunk()

    # ----------------------------------------------------------- low level
    def _write(self, data: bytes | bytearray | memoryview) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _reset_chunk(self) -> None:
        self._buf = bytearray()
        self._small: dict[int, array] = defaultdict(lambda: array("Q"))
        self._blocks: dict[int, list[np.ndarray]] = defaultdict(list)
        self._chunk_messages = 0
        self._chunk_start = 0xFFFF_FFFF_FFFF_FFFF
        self._chunk_end = 0

    @staticmethod
    def _record_bytes(record: object) -> bytes:
        builder = RecordBuilder()
        record.write(builder)  # type: ignore[attr-defined]
        return builder.end()

    # ------------------------------------------------------------- records
    def start(self, profile: str, library: str) -> None:
        """Magic + header record."""
        self._write(MAGIC)
        self._write(self._record_bytes(Header(profile=profile, library=library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        """Add a schema (written into the current chunk, repeated in the summary).

        The record is also written once outside the chunks (allowed by the MCAP
        spec), so a reader without a summary still knows it when the chunk that
        carries it is corrupt.
        """
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas[schema_id] = schema
        record = self._record_bytes(schema)
        self._write_outside_chunk(record)
        self._buf += record
        return schema_id

    def register_channel(
        self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]
    ) -> int:
        """Add a channel (written into the current chunk, repeated in the summary)."""
        channel_id = len(self._channels) + 1
        channel = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata=dict(metadata),
        )
        self._channels[channel_id] = channel
        record = self._record_bytes(channel)
        self._write_outside_chunk(record)
        self._buf += record
        return channel_id

    def _write_outside_chunk(self, record: bytes) -> None:
        """A top-level copy of a schema/channel record, between chunks."""
        self._write(record)

    def add_message(
        self, channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes
    ) -> None:
        """Append one message record to the current chunk."""
        buf = self._buf
        offset = len(buf)
        buf += MESSAGE_PREFIX.pack(
            Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time
        )
        buf += data
        self._small[channel_id].extend((log_time, offset))
        self._chunk_messages += 1
        if log_time < self._chunk_start:
            self._chunk_start = log_time
        if log_time > self._chunk_end:
            self._chunk_end = log_time
        if len(buf) >= self._chunk_size:
            self.close_chunk()

    def add_block(
        self, records: bytes | memoryview, index: dict[int, tuple[np.ndarray, np.ndarray]]
    ) -> None:
        """Append pre-built message records.

        ``index`` maps channel id -> (log times, byte offsets of the records
        within ``records``), both integer arrays of equal length.
        """
        base = len(self._buf)
        self._buf += records
        for channel_id, (times, offsets) in index.items():
            n = len(times)
            if n == 0:
                continue
            entry = np.empty((n, 2), dtype="<u8")
            entry[:, 0] = times
            entry[:, 1] = np.asarray(offsets, dtype=np.int64) + base
            self._blocks[channel_id].append(entry)
            self._chunk_messages += n
            self._chunk_start = min(self._chunk_start, int(np.min(times)))
            self._chunk_end = max(self._chunk_end, int(np.max(times)))
        if len(self._buf) >= self._chunk_size:
            self.close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A metadata record in the data section (closes the open chunk first)."""
        self.close_chunk()
        offset = self._pos
        record = self._record_bytes(Metadata(name=name, metadata=data))
        self._write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))
        self._metadata_count += 1

    # -------------------------------------------------------------- chunks
    def _channel_index(self) -> dict[int, np.ndarray]:
        """Per channel: (log_time, offset) rows sorted by time, then offset."""
        out: dict[int, np.ndarray] = {}
        for channel_id in sorted(set(self._small) | set(self._blocks)):
            parts = list(self._blocks.get(channel_id, ()))
            small = self._small.get(channel_id)
            if small:
                parts.append(np.frombuffer(small, dtype=np.uint64).reshape(-1, 2).astype("<u8"))
            rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
            if len(rows) > 1 and np.any(np.diff(rows[:, 0].astype(np.int64)) < 0):
                rows = rows[np.lexsort((rows[:, 1], rows[:, 0]))]
            out[channel_id] = rows
        return out

    def close_chunk(self) -> None:
        """Compress and write the open chunk and its message indexes (if it has messages)."""
        if self._chunk_messages == 0:
            return  # schema/channel records stay for the next chunk (as the mcap package)
        data = bytes(self._buf)
        compressed = self._compress(data)
        comp = self._compression.encode()
        chunk_start = self._pos
        body_len = 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(compressed)
        self._write(
            _CHUNK_HEAD.pack(
                Opcode.CHUNK,
                body_len,
                self._chunk_start,
                self._chunk_end,
                len(data),
                zlib.crc32(data),
            )
            + _U32.pack(len(comp))
            + comp
            + _U64.pack(len(compressed))
        )
        self._write(compressed)
        chunk_length = self._pos - chunk_start
        index_start = self._pos
        offsets: dict[int, int] = {}
        for channel_id, rows in self._channel_index().items():
            offsets[channel_id] = self._pos
            payload = rows.tobytes()
            self._write(
                _MESSAGE_INDEX_HEAD.pack(
                    Opcode.MESSAGE_INDEX, 2 + 4 + len(payload), channel_id, len(payload)
                )
            )
            self._write(payload)
            self._channel_counts[channel_id] += len(rows)
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=self._chunk_start,
                message_end_time=self._chunk_end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=self._pos - index_start,
                compression=self._compression,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._message_count += self._chunk_messages
        self._start = (
            self._chunk_start if self._start is None else min(self._start, self._chunk_start)
        )
        self._end = self._chunk_end if self._end is None else max(self._end, self._chunk_end)
        self._reset_chunk()

    # ---------------------------------------------------------- checkpoints
    def checkpoint(self) -> tuple:
        """State after the last complete chunk (call right after :meth:`close_chunk`).

        With :meth:`restore` a writer whose stream failed mid-chunk (disk full)
        can return to this point, and the caller can truncate the file to
        ``checkpoint()[0]`` and still :meth:`finish` a valid file.
        """
        return (
            self._pos,
            len(self._chunk_indexes),
            len(self._metadata_indexes),
            self._metadata_count,
            dict(self._channel_counts),
            self._message_count,
            self._start,
            self._end,
        )

    def restore(self, state: tuple) -> None:
        """Return to a :meth:`checkpoint`; the open chunk is dropped."""
        pos, n_chunks, n_meta, meta_count, counts, messages, start, end = state
        self._pos = pos
        del self._chunk_indexes[n_chunks:]
        del self._metadata_indexes[n_meta:]
        self._metadata_count = meta_count
        self._channel_counts = defaultdict(int, counts)
        self._message_count = messages
        self._start, self._end = start, end
        self._finished = False
        self._reset_chunk()

    def replace_stream(self, stream: BinaryIO) -> None:
        """Continue on another stream (positioned at the current offset)."""
        self._stream = stream

    @property
    def chunk_count(self) -> int:
        """Chunks written so far."""
        return len(self._chunk_indexes)

    @property
    def buffered_bytes(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return len(self._buf)

    # -------------------------------------------------------------- finish
    def finish(self) -> None:
        """Close the open chunk, write data end, summary, summary offsets, footer, magic."""
        if self._finished:
            return
        self.close_chunk()
        if self._buf:  # schemas/channels never followed by a message: keep them readable
            self._write(self._buf)
            self._buf = bytearray()
        self._write(self._record_bytes(DataEnd(data_section_crc=0)))
        summary_start = self._pos
        builder = RecordBuilder()
        groups: list[SummaryOffset] = []

        def group(opcode: int, records: list) -> None:
            if not records:
                return
            start = builder.count
            for record in records:
                record.write(builder)
            groups.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + start,
                    group_length=builder.count - start,
                )
            )

        stats = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=self._metadata_count,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start or 0,
            message_end_time=self._end or 0,
            channel_message_counts=dict(self._channel_counts),
        )
        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for offset in groups:
            offset.write(builder)
        summary = builder.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc
        )
        self._write(summary)
        self._write(
            self._record_bytes(
                Footer(
                    summary_start=summary_start,
                    summary_offset_start=summary_offset_start,
                    summary_crc=crc,
                )
            )
        )
        self._write(MAGIC)
        self._finished = True
