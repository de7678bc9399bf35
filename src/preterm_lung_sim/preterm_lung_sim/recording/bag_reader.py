"""Read rosbag2 MCAP bags (complete or truncated) without ROS.

``open_bag(path)`` accepts a bag directory or an ``.mcap`` file.  Complete
files are described from their summary section; files without a usable
summary/footer (e.g. the recorder was killed) are scanned record by record
and everything up to the first incomplete or corrupt record is recovered
(``Bag.truncated`` is then ``True``).
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import yaml
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Header, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2.decoder import DecoderFactory

from .qos import parse_profiles

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
_MAX_RECORD = 1 << 31


class BagError(RuntimeError):
    """A bag cannot be opened or read (one-line, user-facing message)."""


@dataclass
class _Scan:
    """What a sequential scan of the data section found."""

    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    footer: bool = False


class _Truncated(Exception):
    """Internal: the stream ends (or breaks) inside a record."""


def _read_exact(fp: BinaryIO, size: int) -> bytes:
    data = fp.read(size)
    if len(data) != size:
        raise _Truncated()
    return data


def _records(fp: BinaryIO) -> Iterator[tuple[int, bytes]]:
    """Yield ``(opcode, body)`` of top-level records after the leading magic."""
    while True:
        head = fp.read(9)
        if len(head) == 0:
            raise _Truncated()
        if len(head) != 9:
            raise _Truncated()
        opcode, length = struct.unpack("<BQ", head)
        if length > _MAX_RECORD:
            raise _Truncated()
        yield opcode, _read_exact(fp, length)
        if opcode == Opcode.FOOTER:
            return


def _parse(cls: Any, body: bytes, *extra: Any) -> Any:
    return cls.read(ReadDataStream(io.BytesIO(body)), *extra)


def _chunk_payload(body: bytes) -> bytes:
    """Decompress a chunk record body and verify its CRC."""
    chunk: Chunk = _parse(Chunk, body)
    stream, size = get_chunk_data_stream(chunk, validate_crc=False)
    data = stream.read(size) if size else b""
    if len(data) != chunk.uncompressed_size:
        raise _Truncated()
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise _Truncated()
    return data


def _inner_records(data: bytes) -> Iterator[tuple[int, int, int]]:
    """Yield ``(opcode, start, end)`` of the records inside a chunk payload."""
    pos, size = 0, len(data)
    while pos + 9 <= size:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        start, end = pos + 9, pos + 9 + length
        if end > size:
            raise _Truncated()
        yield opcode, start, end
        pos = end


class Bag:
    """An opened bag.  Use :func:`open_bag` to create one."""

    def __init__(self, mcap_path: Path, bag_dir: Path | None) -> None:
        self.path = mcap_path
        self.bag_dir = bag_dir
        self.truncated = False
        self.profile = ""
        self.library = ""
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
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
        self.profile, self.library = header.profile, header.library
        self._schemas = dict(summary.schemas)
        self._channels = dict(summary.channels)
        self.metadata = metadata
        stats = summary.statistics
        if stats is not None:
            self.message_count = stats.message_count
            if stats.message_count:
                self.start_ns, self.end_ns = stats.message_start_time, stats.message_end_time
        return True

    def _load_scan(self, fp: BinaryIO) -> None:
        """Sequentially collect header, schemas, channels and metadata."""
        scan = _Scan()
        count, start, end = 0, None, None
        for channel_id, log_time, _ in self._iter_raw(fp, scan, wanted=None):
            del channel_id
            count += 1
            start = log_time if start is None else min(start, log_time)
            end = log_time if end is None else max(end, log_time)
        if scan.header is None:
            raise BagError(f"corrupt MCAP header: {self.path}")
        self.profile, self.library = scan.header.profile, scan.header.library
        self._schemas, self._channels = scan.schemas, scan.channels
        self.metadata = scan.metadata
        self.truncated = scan.truncated or not scan.footer
        self.message_count, self.start_ns, self.end_ns = count, start, end

    def _iter_raw(
        self, fp: BinaryIO, scan: _Scan, wanted: set[int] | None
    ) -> Iterator[tuple[int, int, bytes]]:
        """Yield ``(channel_id, log_time, data)`` in file order, filling ``scan``."""
        if fp.read(8) != MAGIC:
            raise BagError(f"not an MCAP file: {self.path}")
        try:
            for opcode, body in _records(fp):
                if opcode == Opcode.FOOTER:
                    scan.footer = True
                    return
                yield from self._top_record(opcode, body, scan, wanted)
                if opcode == Opcode.DATA_END:
                    scan.footer = True  # the data section is complete
                    return
        except BagError:
            raise
        except (_Truncated, McapError, struct.error, ValueError, UnicodeDecodeError, zlib.error):
            scan.truncated = True
            if scan.header is None:
                raise BagError(f"corrupt MCAP header: {self.path}") from None
        except Exception as exc:  # noqa: BLE001  (zstd errors etc. from broken data)
            scan.truncated = True
            if scan.header is None:
                raise BagError(f"corrupt MCAP header: {self.path} ({exc})") from None

    def _top_record(
        self, opcode: int, body: bytes, scan: _Scan, wanted: set[int] | None
    ) -> Iterator[tuple[int, int, bytes]]:
        """Handle one top-level record."""
        if opcode == Opcode.HEADER:
            scan.header = _parse(Header, body)
        elif scan.header is None:
            raise BagError(f"corrupt MCAP header: {self.path}")
        elif opcode == Opcode.CHUNK:
            data = _chunk_payload(body)
            yield from self._chunk_messages(data, scan, wanted)
        elif opcode == Opcode.METADATA:
            meta: Metadata = _parse(Metadata, body)
            scan.metadata[meta.name] = dict(meta.metadata)
        else:
            yield from self._plain_record(opcode, body, scan, wanted)

    def _plain_record(
        self, opcode: int, body: bytes, scan: _Scan, wanted: set[int] | None
    ) -> Iterator[tuple[int, int, bytes]]:
        """Schema/Channel/Message records (inside or outside chunks)."""
        if opcode == Opcode.SCHEMA:
            schema: Schema = _parse(Schema, body)
            scan.schemas[schema.id] = schema
        elif opcode == Opcode.CHANNEL:
            channel: Channel = _parse(Channel, body)
            scan.channels[channel.id] = channel
        elif opcode == Opcode.MESSAGE and len(body) >= 22:
            channel_id, _seq, log_time = struct.unpack_from("<HIQ", body, 0)
            if wanted is None or channel_id in wanted:
                yield channel_id, log_time, body[22:]

    def _chunk_messages(
        self, data: bytes, scan: _Scan, wanted: set[int] | None
    ) -> Iterator[tuple[int, int, bytes]]:
        """Records of a decompressed chunk; messages parsed only for wanted channels."""
        out: list[tuple[int, int, bytes]] = []
        for opcode, start, end in _inner_records(data):
            if opcode == Opcode.MESSAGE:
                channel_id, _seq, log_time = struct.unpack_from("<HIQ", data, start)
                if wanted is None or channel_id in wanted:
                    out.append((channel_id, log_time, data[start + 22 : end]))
            else:
                out.extend(self._plain_record(opcode, data[start:end], scan, wanted))
        yield from out  # a chunk is yielded only once it parsed completely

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
                raise BagError(f"unparsable schema {schema.name} on {channel.topic}: {exc}") from None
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
        for entry in info:
            meta = entry.get("topic_metadata", {})
            out[meta.get("name", "")] = parse_profiles(meta.get("offered_qos_profiles"))
        return out

    def rosbag2_metadata(self) -> dict[str, Any]:
        """The ``rosbag2_bagfile_information`` mapping of metadata.yaml ({} if absent)."""
        if self.bag_dir is None or not (self.bag_dir / "metadata.yaml").is_file():
            return {}
        try:
            data = yaml.safe_load((self.bag_dir / "metadata.yaml").read_text(encoding="utf-8"))
            return data.get("rosbag2_bagfile_information", {}) or {}
        except (yaml.YAMLError, AttributeError, OSError):
            return {}

    def _channel_ids(self, topics: Iterable[str] | None) -> set[int] | None:
        if topics is None:
            return None
        names = {topics} if isinstance(topics, str) else set(topics)
        return {cid for cid, c in self._channels.items() if c.topic in names}

    def raw_messages(
        self, topics: Iterable[str] | None = None
    ) -> Iterator[tuple[str, str, int, bytes]]:
        """Yield ``(topic, msgtype, log_time_ns, cdr_bytes)`` in file order."""
        wanted = self._channel_ids(topics)
        scan = _Scan(schemas=dict(self._schemas), channels=dict(self._channels))
        with open(self.path, "rb") as fp:
            for channel_id, log_time, data in self._iter_raw(fp, scan, wanted):
                channel = scan.channels.get(channel_id) or self._channels.get(channel_id)
                if channel is None:
                    continue
                schema = scan.schemas.get(channel.schema_id) or self._schemas[channel.schema_id]
                yield channel.topic, schema.name, log_time, data

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, Any]]:
        """Yield ``(topic, log_time_ns, decoded_message)`` (mcap_ros2 dynamic objects)."""
        decoders: dict[str, Callable[[bytes], Any]] = {}
        for topic, msgtype, log_time, data in self.raw_messages(topics):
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
    try:
        data = yaml.safe_load((bag_dir / "metadata.yaml").read_text(encoding="utf-8"))
        rel = data["rosbag2_bagfile_information"]["relative_file_paths"]
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return []
    return [bag_dir / p for p in rel if (bag_dir / p).is_file()]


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
