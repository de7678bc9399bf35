"""Read rosbag2 MCAP bags (complete or truncated) without ROS.

``open_bag(path)`` accepts a bag directory or an ``.mcap`` file.  Complete
files are described from their summary section; files without a usable
summary/footer (e.g. the recorder was killed) are scanned record by record
and everything up to the first incomplete record is recovered
(``Bag.truncated`` is then ``True``).

A corrupt chunk (CRC mismatch, undecodable compressed data, broken record
framing) does not end the bag: it is skipped, the chunks after it are read
(found through the summary's chunk index, or by a forward scan for the next
valid chunk record), and the lost span is recorded in ``Bag.gaps``
(simulated time = log time) as it is met; ``Bag.on_gap`` is called for each.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable, Generator, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import yaml
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, ChunkIndex, Header, Metadata, Schema
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2.decoder import DecoderFactory

from .qos import parse_profiles

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_MAX_RECORD = 1 << 31
_CHUNK_FIXED = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_MSG_DATA = 9 + 22  # record header + channel/sequence/log/publish


class BagError(RuntimeError):
    """A bag cannot be opened or read (one-line, user-facing message)."""


@dataclass
class Gap:
    """A corrupt chunk that was skipped: messages with log times in [start_ns, end_ns] are lost.

    ``exact``: the bounds are the chunk's own first/last message times (from the
    chunk index or its intact header); otherwise they are the last message time
    read before it and the first one read after it (``None`` if unknown, e.g. no
    message before the gap / nothing readable after it).
    """

    offset: int
    start_ns: int | None
    end_ns: int | None
    reason: str
    exact: bool = True

    @property
    def start_s(self) -> float | None:
        """Start of the lost span in simulated seconds."""
        return None if self.start_ns is None else self.start_ns * 1e-9

    @property
    def end_s(self) -> float | None:
        """End of the lost span in simulated seconds."""
        return None if self.end_ns is None else self.end_ns * 1e-9

    def describe(self) -> str:
        """``simulated 1080.00-1140.00 s (0.3000-0.3167 h) lost (corrupt chunk at byte N: ...)``."""

        def fmt(ns: int | None, end: bool) -> str:
            return ("end" if end else "start") if ns is None else f"{ns * 1e-9:.2f}"

        hours = ""
        if self.start_ns is not None and self.end_ns is not None:
            hours = f" ({self.start_ns / 3.6e12:.4f}-{self.end_ns / 3.6e12:.4f} h)"
        return (
            f"simulated {fmt(self.start_ns, False)}-{fmt(self.end_ns, True)} s{hours} lost "
            f"(corrupt chunk at byte {self.offset}: {self.reason})"
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON form (seconds)."""
        return {
            "offset": self.offset,
            "start_s": self.start_s,
            "end_s": self.end_s,
            "exact": self.exact,
            "reason": self.reason,
        }


@dataclass
class _Scan:
    """What a sequential scan of the data section found."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    footer: bool = False


@dataclass
class ChunkView:
    """Decompressed records of one chunk and where the wanted messages are.

    ``index`` maps channel id -> int64 array (n, 2) of (log time, offset of the
    message *record* in ``data``), in file order.  The message payload of a
    record at ``off`` is ``data[off + 31 : off + 9 + length]``.
    """

    data: bytes
    index: dict[int, np.ndarray]

    def payload(self, offset: int) -> bytes:
        (length,) = struct.unpack_from("<Q", self.data, offset + 1)
        return self.data[offset + _MSG_DATA : offset + 9 + length]


class _Truncated(Exception):
    """Internal: the stream ends (or breaks) inside a record."""


class _CorruptChunk(Exception):
    """Internal: a chunk record is framed correctly but its data is not (CRC, compression)."""


_OPCODES = frozenset(int(o) for o in Opcode)
_COMPRESSIONS = (b"zstd", b"lz4", b"")
_RESYNC_BLOCK = 1 << 22


def _chunk_frame(body_head: bytes, length: int) -> tuple[int, int] | None:
    """(start, end) log times if ``body_head`` starts a well-formed chunk body of ``length``.

    Checks the framing only: a known compression name and a records length that
    accounts exactly for the record length.  ``body_head`` needs 40 + 4 bytes.
    """
    if len(body_head) < _CHUNK_FIXED.size:
        return None
    start, end, _size, _crc, clen = _CHUNK_FIXED.unpack_from(body_head, 0)
    if clen > 4 or len(body_head) < _CHUNK_FIXED.size + clen + 8:
        return None
    comp = body_head[_CHUNK_FIXED.size : _CHUNK_FIXED.size + clen]
    if comp not in _COMPRESSIONS:
        return None
    (dlen,) = struct.unpack_from("<Q", body_head, _CHUNK_FIXED.size + clen)
    if _CHUNK_FIXED.size + clen + 8 + dlen != length or start > end:
        return None
    return start, end


def _read_exact(fp: BinaryIO, size: int) -> bytes:
    data = fp.read(size)
    if len(data) != size:
        raise _Truncated()
    return data


def _parse(cls: Any, body: bytes, *extra: Any) -> Any:
    return cls.read(ReadDataStream(io.BytesIO(body)), *extra)


def _chunk_payload(body: bytes) -> bytes:
    """Decompress a chunk record body and verify its size and CRC."""
    if len(body) < _CHUNK_FIXED.size:
        raise _Truncated()
    _start, _end, size, crc, clen = _CHUNK_FIXED.unpack_from(body, 0)
    pos = _CHUNK_FIXED.size
    compression = body[pos : pos + clen].decode("ascii", errors="replace")
    pos += clen
    (dlen,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    raw = body[pos : pos + dlen]
    if len(raw) != dlen:
        raise _Truncated()
    if compression == "":
        data = bytes(raw)
    elif compression in ("zstd", "lz4"):
        if size > _MAX_RECORD:
            raise _CorruptChunk(f"implausible uncompressed size {size}")
        try:
            if compression == "zstd":
                data = zstandard.decompress(raw, max_output_size=size)
            else:
                import lz4.frame

                data = lz4.frame.decompress(raw)
        except Exception as exc:  # noqa: BLE001  (zstd / lz4 errors on corrupt data)
            raise _CorruptChunk(f"{compression} decompression failed ({exc})") from None
    else:
        raise _CorruptChunk(f"unknown chunk compression {compression!r}")
    if len(data) != size:
        raise _CorruptChunk(f"decompressed size {len(data)}, expected {size}")
    if crc and zlib.crc32(data) != crc:
        raise _CorruptChunk("CRC mismatch")
    return data


def _scan_chunk(data: bytes) -> tuple[dict[int, np.ndarray], list[tuple[int, bytes]]]:
    """Index every message of a chunk by a record walk; also return its other records."""
    found: dict[int, list[int]] = {}
    other: list[tuple[int, bytes]] = []
    pos, size = 0, len(data)
    while pos + 9 <= size:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        end = pos + 9 + length
        if end > size:
            raise _Truncated()
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise _Truncated()
            channel_id, _seq, log_time = struct.unpack_from("<HIQ", data, pos + 9)
            found.setdefault(channel_id, []).extend((log_time, pos))
        else:
            other.append((opcode, data[pos + 9 : end]))
        pos = end
    if pos != size:
        raise _Truncated()
    index = {cid: np.array(v, dtype=np.int64).reshape(-1, 2) for cid, v in found.items()}
    return index, other


def _check_index(data: bytes, index: dict[int, np.ndarray]) -> bool:
    """True if every indexed offset points at a complete message record of its channel."""
    buf = np.frombuffer(data, dtype=np.uint8)
    for channel_id, rows in index.items():
        offs = rows[:, 1]
        if len(offs) == 0:
            continue
        if offs.min() < 0 or offs.max() + _MSG_DATA > len(buf):
            return False
        if np.any(buf[offs] != Opcode.MESSAGE):
            return False
        lengths = buf[offs[:, None] + 1 + np.arange(8)].copy().view("<u8").ravel()
        if np.any(offs + 9 + lengths.astype(np.int64) > len(buf)) or np.any(lengths < 22):
            return False
        chans = buf[offs[:, None] + 9 + np.arange(2)].copy().view("<u2").ravel()
        if np.any(chans != channel_id):
            return False
    return True


def _index_gaps(data: bytes, index: dict[int, np.ndarray]) -> list[tuple[int, bytes]]:
    """Non-message records of a chunk, found in the gaps between indexed messages."""
    if not index:
        return _scan_chunk(data)[1]
    offs = np.sort(np.concatenate([rows[:, 1] for rows in index.values()]))
    buf = np.frombuffer(data, dtype=np.uint8)
    lengths = buf[offs[:, None] + 1 + np.arange(8)].copy().view("<u8").ravel().astype(np.int64)
    starts = np.concatenate(([0], offs + 9 + lengths))
    stops = np.concatenate((offs, [len(data)]))
    other: list[tuple[int, bytes]] = []
    for a, b in zip(starts.tolist(), stops.tolist(), strict=True):
        if b > a:
            other += _scan_chunk(data[a:b])[1]
    return other


def _message_index(body: bytes) -> tuple[int, np.ndarray]:
    """(channel id, (n, 2) int64 rows) of a MessageIndex record body."""
    channel_id, nbytes = struct.unpack_from("<HI", body, 0)
    if 6 + nbytes > len(body) or nbytes % 16:
        raise _Truncated()
    rows = np.frombuffer(body, dtype="<u8", count=nbytes // 8, offset=6).reshape(-1, 2)
    return channel_id, rows.astype(np.int64)


def _file_order(index: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Index rows per channel sorted by record offset (= file order)."""
    out = {}
    for cid, rows in index.items():
        if len(rows) > 1 and np.any(np.diff(rows[:, 1]) < 0):
            rows = rows[np.argsort(rows[:, 1], kind="stable")]
        out[cid] = rows
    return out


def _next_chunk(fp: BinaryIO, start: int, file_size: int) -> int | None:
    """Offset of the next valid chunk record at or after ``start`` (forward scan), or None.

    A candidate must be framed as a chunk (:func:`_chunk_frame`) and its data
    must decompress with a matching size and CRC, so a stray 0x06 byte inside
    compressed data is not mistaken for one.
    """
    pos = start
    while pos < file_size:
        fp.seek(pos)
        block = fp.read(_RESYNC_BLOCK + 64)
        if not block:
            return None
        i = block.find(bytes([Opcode.CHUNK]))
        while 0 <= i < min(len(block), _RESYNC_BLOCK):
            q = pos + i
            head = block[i : i + 9 + 64]
            if len(head) < 9 + 64:
                fp.seek(q)
                head = fp.read(9 + 64)
            if len(head) >= 9 + _CHUNK_FIXED.size:
                (length,) = struct.unpack_from("<Q", head, 1)
                if q + 9 + length <= file_size and _chunk_frame(head[9:], length) is not None:
                    fp.seek(q + 9)
                    try:
                        _chunk_payload(fp.read(length))
                        return q
                    except (_CorruptChunk, _Truncated, struct.error, ValueError):
                        pass
            i = block.find(bytes([Opcode.CHUNK]), i + 1)
        pos += _RESYNC_BLOCK
    return None


class Bag:
    """An opened bag.  Use :func:`open_bag` to create one."""

    def __init__(self, mcap_path: Path, bag_dir: Path | None) -> None:
        self.path = mcap_path
        self.bag_dir = bag_dir
        self.truncated = False
        self.problem: str | None = None
        #: corrupt chunks skipped so far (filled while iterating; see :class:`Gap`)
        self.gaps: list[Gap] = []
        #: called with each :class:`Gap` when iteration meets it (e.g. replay's warning)
        self.on_gap: Callable[[Gap], None] | None = None
        self.profile = ""
        self.library = ""
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.message_count: int | None = None
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._load()
        self._validate()

    # ------------------------------------------------------------ loading
    def _load(self) -> None:
        """Read header + summary, or scan the whole file if there is no usable summary."""
        with open(self.path, "rb") as fp:
            if not self._load_summary(fp):
                fp.seek(0)
                self._load_scan(fp)

    def _load_summary(self, fp: BinaryIO) -> bool:
        """Use the summary section; False if the file has none (truncated or unindexed)."""
        try:
            reader = make_reader(fp)
            header = reader.get_header()
            summary = reader.get_summary()
            if summary is None:
                return False
            metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except Exception:  # noqa: BLE001  (no footer / summary: fall back to a sequential scan)
            return False
        stats = summary.statistics
        if stats is not None and stats.message_count and not summary.chunk_indexes:
            return False  # unchunked file: messages are found by a scan
        self.profile, self.library = header.profile, header.library
        self._schemas = dict(summary.schemas)
        self._channels = dict(summary.channels)
        self._chunk_indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self.metadata = metadata
        if stats is not None:
            self.message_count = stats.message_count
            if stats.message_count:
                self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        return True

    def _load_scan(self, fp: BinaryIO) -> None:
        """Sequentially collect header, schemas, channels, metadata and message statistics."""
        scan = _Scan()
        count, start, end = 0, None, None
        for view in self._scan_chunks(fp, scan, wanted=None):
            for rows in view.index.values():
                if len(rows):
                    count += len(rows)
                    lo, hi = int(rows[:, 0].min()), int(rows[:, 0].max())
                    start = lo if start is None else min(start, lo)
                    end = hi if end is None else max(end, hi)
        if scan.header is None:
            raise BagError(f"corrupt MCAP header: {self.path}")
        self.profile, self.library = scan.header.profile, scan.header.library
        self._schemas, self._channels = scan.schemas, scan.channels
        self.metadata = scan.metadata
        self.truncated = scan.truncated or not scan.footer
        self.message_count, self.start_ns, self.end_ns = count, start, end

    # ---------------------------------------------------------- iteration
    def _add_gap(self, gap: Gap, report: bool = True) -> Gap:
        """Record a skipped chunk (once per file offset); report it to ``on_gap``."""
        known = next((g for g in self.gaps if g.offset == gap.offset), None)
        if known is None:
            self.gaps.append(gap)
            self.gaps.sort(key=lambda g: g.offset)
            known = gap
        elif known.end_ns is None and gap.end_ns is not None:
            known.end_ns = gap.end_ns
        if report and self.on_gap is not None:
            self.on_gap(known)
        return known

    def _scan_chunks(
        self, fp: BinaryIO, scan: _Scan, wanted: set[int] | None
    ) -> Iterator[ChunkView]:
        """Sequential pass: yield every readable chunk (and loose message) in file order.

        A corrupt chunk is skipped (a :class:`Gap`); after a record whose
        framing is broken the scan resynchronises at the next valid chunk
        record; the file counts as truncated only when nothing valid follows.
        """
        if fp.read(8) != MAGIC:
            raise BagError(f"not an MCAP file: {self.path}")
        fp.seek(0, io.SEEK_END)
        file_size = fp.tell()
        pending: list[Any] = []  # [chunk data, {channel: rows}, offset] awaiting its indexes
        last_ns: list[int | None] = [None]
        open_gaps: list[Gap] = []  # lost spans whose end is the next message read

        def track(index: dict[int, np.ndarray]) -> None:
            times = [rows[:, 0] for rows in index.values() if len(rows)]
            if not times:
                return
            lo = min(int(t.min()) for t in times)
            hi = max(int(t.max()) for t in times)
            for gap in open_gaps:
                self._add_gap(Gap(gap.offset, gap.start_ns, lo, gap.reason, exact=False))
            open_gaps.clear()
            last_ns[0] = hi if last_ns[0] is None else max(last_ns[0], hi)

        def lost(offset: int, reason: str, frame: tuple[int, int] | None = None) -> None:
            if frame is not None and (last_ns[0] is None or frame[0] >= last_ns[0]):
                self._add_gap(Gap(offset, frame[0], frame[1], reason, exact=True))
            else:
                open_gaps.append(Gap(offset, last_ns[0], None, reason, exact=False))

        def finish_pending(indexes_complete: bool) -> Iterator[ChunkView]:
            if not pending:
                return
            data, index, offset = pending
            pending.clear()
            try:
                if not (indexes_complete and index and _check_index(data, index)):
                    index, other = _scan_chunk(data)
                else:
                    other = _index_gaps(data, index) if wanted is None else []
            except _Truncated:  # a chunk without CRC whose records do not parse
                lost(offset, "corrupt records")
                return
            for opcode, body in other:
                self._plain_record(opcode, body, scan)
            track(index)
            keep = {c: r for c, r in index.items() if wanted is None or c in wanted}
            yield ChunkView(data, _file_order(keep))

        pos = 8
        while True:
            fp.seek(pos)
            head = fp.read(9)
            broken: str | None = None
            if len(head) < 9:
                broken = "end of file inside a record header" if head else ""
            else:
                opcode, length = struct.unpack("<BQ", head)
                if opcode not in _OPCODES:
                    broken = f"unknown record opcode 0x{opcode:02x}"
                elif pos + 9 + length > file_size:
                    broken = "record runs past the end of the file"
            if broken is None:
                body = fp.read(length)
                if opcode == Opcode.MESSAGE_INDEX and pending:
                    try:
                        channel_id, rows = _message_index(body)
                        pending[1][channel_id] = rows
                    except (_Truncated, struct.error, ValueError):
                        pending[1].clear()  # re-indexed by a scan of the chunk
                    pos += 9 + length
                    continue
                yield from finish_pending(True)
                broken = yield from self._scan_record(opcode, body, pos, scan, wanted, pending,
                                                      lost, track)
                if broken is None:
                    if opcode in (Opcode.FOOTER, Opcode.DATA_END):
                        scan.footer = True  # the data section is complete
                        break
                    pos += 9 + length
                    continue
            # the record at ``pos`` is broken or incomplete
            yield from self._finish_after_break(finish_pending)
            if scan.header is None:
                extra = f" ({broken})" if broken else ""
                raise BagError(f"corrupt MCAP header: {self.path}{extra}")
            nxt = _next_chunk(fp, pos + 1, file_size) if broken else None
            if nxt is None:
                scan.truncated = True
                break
            lost(pos, broken)
            pos = nxt
        yield from self._finish_after_break(finish_pending)
        for gap in open_gaps:  # nothing readable after it
            self._add_gap(gap)

    def _scan_record(
        self,
        opcode: int,
        body: bytes,
        pos: int,
        scan: _Scan,
        wanted: set[int] | None,
        pending: list[Any],
        lost: Callable[..., None],
        track: Callable[[dict[int, np.ndarray]], None],
    ) -> Generator[ChunkView, None, str | None]:
        """Handle one top-level record; return (as the generator's value) why it is broken."""
        try:
            if opcode == Opcode.HEADER:
                scan.header = _parse(Header, body)
            elif scan.header is None:
                return "the file does not start with a header record"
            elif opcode == Opcode.CHUNK:
                frame = _chunk_frame(body[:64], len(body))
                if frame is None:
                    return "malformed chunk record"
                try:
                    pending[:] = [_chunk_payload(body), {}, pos]
                except _CorruptChunk as exc:
                    lost(pos, str(exc), frame)
            elif opcode == Opcode.METADATA:
                meta: Metadata = _parse(Metadata, body)
                scan.metadata[meta.name] = dict(meta.metadata)
            elif opcode == Opcode.MESSAGE:
                if len(body) < 22:
                    return "malformed message record"
                record = struct.pack("<BQ", opcode, len(body)) + body
                channel_id, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
                rows = np.array([[log_time, 0]], dtype=np.int64)
                track({channel_id: rows})
                if wanted is None or channel_id in wanted:
                    yield ChunkView(record, {channel_id: rows})
            elif opcode not in (Opcode.FOOTER, Opcode.DATA_END):
                self._plain_record(opcode, body, scan)
        except (_Truncated, McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
            return f"malformed {Opcode(opcode).name.lower()} record ({exc or 'bad data'})"
        return None

    @staticmethod
    def _finish_after_break(finish_pending: Any) -> Iterator[ChunkView]:
        """The last complete chunk before a break, re-indexed (its indexes may be partial)."""
        try:
            yield from finish_pending(False)
        except (_Truncated, struct.error, ValueError):
            pass

    def _plain_record(self, opcode: int, body: bytes, scan: _Scan) -> None:
        """Schema/Channel records (inside or outside chunks); others are ignored."""
        if opcode == Opcode.SCHEMA:
            schema: Schema = _parse(Schema, body)
            scan.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel: Channel = _parse(Channel, body)
            scan.channels[channel.id] = channel

    def _indexed_chunks(self, fp: BinaryIO, wanted: set[int] | None) -> Iterator[ChunkView]:
        """Complete file: chunks via the summary's chunk indexes (+ message indexes).

        A chunk that cannot be read is skipped as a :class:`Gap` with the chunk
        index's message time range; the following chunks are still read.
        """
        for ci in self._chunk_indexes:
            try:
                fp.seek(ci.chunk_start_offset)
                head = _read_exact(fp, 9)
                opcode, length = struct.unpack("<BQ", head)
                if opcode != Opcode.CHUNK:
                    raise _CorruptChunk("no chunk record at the indexed offset")
                if length > _MAX_RECORD:
                    raise _CorruptChunk("implausible chunk record length")
                body = _read_exact(fp, length)
                if _chunk_frame(body[:64], length) is None:
                    raise _CorruptChunk("malformed chunk record")
                data = _chunk_payload(body)
            except (_Truncated, _CorruptChunk, McapError, struct.error, ValueError) as exc:
                reason = str(exc) or "chunk record incomplete"
                self._add_gap(
                    Gap(ci.chunk_start_offset, ci.message_start_time, ci.message_end_time, reason)
                )
                continue
            index: dict[int, np.ndarray] | None = {}
            channels = [c for c in ci.message_index_offsets if wanted is None or c in wanted]
            try:
                for channel_id in channels:
                    fp.seek(ci.message_index_offsets[channel_id])
                    op, mlen = struct.unpack("<BQ", _read_exact(fp, 9))
                    if op != Opcode.MESSAGE_INDEX or mlen > _MAX_RECORD:
                        raise _Truncated()
                    cid, rows = _message_index(_read_exact(fp, mlen))
                    index[cid] = rows  # type: ignore[index]
            except (_Truncated, struct.error, ValueError):
                index = None  # a damaged message index: find the messages by a record walk
            if index is None or not ci.message_index_offsets or not _check_index(data, index):
                try:
                    index = _scan_chunk(data)[0]
                except _Truncated:
                    self._add_gap(
                        Gap(
                            ci.chunk_start_offset,
                            ci.message_start_time,
                            ci.message_end_time,
                            "corrupt records",
                        )
                    )
                    continue
            keep = {c: r for c, r in index.items() if wanted is None or c in wanted}
            yield ChunkView(data, _file_order(keep))

    def iter_chunks(self, topics: Iterable[str] | None = None) -> Iterator[ChunkView]:
        """Chunks (in file order) with the index of the messages of ``topics`` (all if None)."""
        wanted = self._channel_ids(topics)
        with open(self.path, "rb") as fp:
            if self._chunk_indexes:
                yield from self._indexed_chunks(fp, wanted)
            else:
                scan = _Scan(schemas=dict(self._schemas), channels=dict(self._channels))
                yield from self._scan_chunks(fp, scan, wanted)
                self._schemas.update(scan.schemas)
                self._channels.update(scan.channels)

    # --------------------------------------------------------- validation
    def _validate(self) -> None:
        """Reject files that are not ROS 2 (profile ros2, ros2msg schemas, cdr)."""
        if self.profile != "ros2":
            raise BagError(f"foreign MCAP profile {self.profile!r} (expected 'ros2'): {self.path}")
        factory = DecoderFactory()
        for channel in self._channels.values():
            schema = self._schemas.get(channel.schema_id)
            if (
                schema is None
                or schema.encoding != SchemaEncoding.ROS2
                or channel.message_encoding != MessageEncoding.CDR
            ):
                raise BagError(f"foreign schema on topic {channel.topic}: {self.path}")
            try:
                factory.decoder_for(channel.message_encoding, schema)
            except Exception as exc:  # noqa: BLE001  (parser raises assorted types)
                raise BagError(
                    f"unparsable schema {schema.name} on {channel.topic}: {exc}"
                ) from None
        self._factory = factory

    # ------------------------------------------------------------- public
    @property
    def topics(self) -> dict[str, str]:
        """Recorded topics: name -> ROS type (``pkg/msg/Type``)."""
        return {c.topic: self._schemas[c.schema_id].name for c in self._channels.values()}

    @property
    def qos_profiles(self) -> dict[str, list[dict[str, Any]]]:
        """Offered QoS profiles per topic (from channel metadata, else metadata.yaml)."""
        result = {
            c.topic: parse_profiles(c.metadata.get("offered_qos_profiles"))
            for c in self._channels.values()
        }
        for topic, profiles in self._yaml_qos().items():
            if not result.get(topic):
                result[topic] = profiles
        return result

    def _yaml_qos(self) -> dict[str, list[dict[str, Any]]]:
        info = self.rosbag2_metadata().get("topics_with_message_count", [])
        out = {}
        try:
            for entry in info:
                meta = entry.get("topic_metadata", {})
                out[meta.get("name", "")] = parse_profiles(meta.get("offered_qos_profiles"))
        except (AttributeError, TypeError, ValueError, yaml.YAMLError):
            return {}  # a malformed metadata.yaml: the channels' own QoS metadata is used
        return out

    def rosbag2_metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping of metadata.yaml ({} if absent)."""
        if self.bag_dir is None or not (self.bag_dir / "metadata.yaml").is_file():
            return {}
        try:
            data = yaml.safe_load((self.bag_dir / "metadata.yaml").read_text(encoding="utf-8"))
            info = data.get("rosbag2_bagfile_information", {}) or {}
            return info if isinstance(info, dict) else {}
        except (yaml.YAMLError, AttributeError, OSError, UnicodeDecodeError, RecursionError):
            return {}  # only a QoS fallback: the MCAP file itself carries everything

    def _channel_ids(self, topics: Iterable[str] | None) -> set[int] | None:
        if topics is None:
            return None
        names = {topics} if isinstance(topics, str) else set(topics)
        return {cid for cid, c in self._channels.items() if c.topic in names}

    def channel_ids(self, topic: str) -> list[int]:
        """Channel ids recorded for ``topic``."""
        return [cid for cid, c in self._channels.items() if c.topic == topic]

    def schema_of(self, topic: str) -> Schema | None:
        """The schema of ``topic`` (first channel), or None."""
        for channel in self._channels.values():
            if channel.topic == topic:
                return self._schemas.get(channel.schema_id)
        return None

    def raw_messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[str, str, int, bytes]]:
        """Yield ``(topic, msgtype, log_time_ns, cdr_bytes)`` in file order."""
        for view in self.iter_chunks(topics):
            if not view.index:
                continue
            cids = np.concatenate(
                [np.full(len(rows), cid, dtype=np.int64) for cid, rows in view.index.items()]
            )
            rows = np.concatenate(list(view.index.values()))
            if len(view.index) > 1:
                order = np.argsort(rows[:, 1], kind="stable")  # file order across channels
                rows, cids = rows[order], cids[order]
            entries = zip(rows[:, 0].tolist(), rows[:, 1].tolist(), cids.tolist(), strict=True)
            names: dict[int, tuple[str, str]] = {}
            for log_time, offset, cid in entries:
                info = names.get(cid)
                if info is None:
                    channel = self._channels.get(cid)
                    if channel is None:
                        continue
                    schema = self._schemas.get(channel.schema_id)
                    info = names[cid] = (channel.topic, schema.name if schema else "")
                yield info[0], info[1], log_time, view.payload(offset)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Yield ``(topic, log_time_ns, decoded_message)`` (mcap_ros2 dynamic objects)."""
        decoders: dict[str, Callable[[bytes], Any]] = {}
        for topic, _msgtype, log_time, data in self.raw_messages(topics):
            decoder = decoders.get(topic)
            if decoder is None:
                decoder = self._decoder(topic)
                decoders[topic] = decoder
            yield topic, log_time, decoder(data)

    def _decoder(self, topic: str) -> Callable[[bytes], Any]:
        for channel in self._channels.values():
            if channel.topic == topic:
                schema = self._schemas[channel.schema_id]
                decoder = self._factory.decoder_for(channel.message_encoding, schema)
                if decoder is not None:
                    return decoder
        raise BagError(f"no decoder for topic {topic}")

    def __repr__(self) -> str:
        return f"Bag({str(self.path)!r}, topics={len(self.topics)}, truncated={self.truncated})"


def _resolve(path: Path) -> tuple[Path, Path | None]:
    """Map a bag dir or .mcap path to ``(mcap_file, bag_dir_or_None)``."""
    if not path.exists():
        raise BagError(f"no such bag: {path}")
    if path.is_dir():
        files = _files_from_metadata(path) or sorted(path.glob("*.mcap"))
        if not files:
            raise BagError(f"no .mcap file in bag directory: {path}")
        return files[0], path
    parent = path.parent
    return path, parent if (parent / "metadata.yaml").is_file() else None


def _files_from_metadata(bag_dir: Path) -> list[Path]:
    """The bag's files listed in its metadata.yaml ([] if absent or not a rosbag2 mapping).

    A metadata.yaml that is not text at all is an error: it is not a rosbag2
    bag directory (give the ``.mcap`` file itself to read it anyway).
    """
    meta = bag_dir / "metadata.yaml"
    try:
        data = yaml.safe_load(meta.read_text(encoding="utf-8"))
        rel = data["rosbag2_bagfile_information"]["relative_file_paths"]
        files = [bag_dir / str(p) for p in rel]
    except UnicodeDecodeError as exc:
        raise BagError(
            f"{meta} is not a text file (byte {exc.start}); not a rosbag2 bag directory "
            "(give the .mcap file itself to read it anyway)"
        ) from None
    except (OSError, yaml.YAMLError, KeyError, TypeError, RecursionError):
        return []
    return [f for f in files if f.suffix == ".mcap" and f.is_file()]


def open_bag(path: str | Path) -> Bag:
    """Open a bag directory or ``.mcap`` file; raise :class:`BagError` if unusable."""
    mcap_path, bag_dir = _resolve(Path(path))
    try:
        size = mcap_path.stat().st_size
        if size == 0:
            raise BagError(f"empty file: {mcap_path}")
        with open(mcap_path, "rb") as fp:
            if fp.read(8) != MAGIC:
                raise BagError(f"not an MCAP file: {mcap_path}")
    except OSError as exc:
        raise BagError(f"cannot read {mcap_path}: {exc.strerror or exc}") from None
    return Bag(mcap_path, bag_dir)
