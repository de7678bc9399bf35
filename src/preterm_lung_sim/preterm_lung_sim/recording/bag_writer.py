"""rosbag2-compatible MCAP bag writer that works without a ROS installation.

A bag is a directory ``<bag_dir>/`` holding ``<basename>_0.mcap`` (MCAP,
profile ``ros2``, schemas ``ros2msg``, messages ``cdr``) and
``metadata.yaml`` (rosbag2 metadata version 9, storage ``mcap``).

Memory is bounded: messages go into one open chunk (at most ``chunk_size``
bytes plus its message index, see :mod:`.mcap_writer`); only small per-chunk
index entries accumulate.  Every ``flush_interval_s`` of wall time the open
chunk is closed and written (``fsync``'d by the background thread, or at
once without it), so a killed recorder loses at most that interval.
``metadata.yaml`` is written at the start, whenever a topic is added, at
most every ``metadata_interval_s`` with the counts so far, and at the end:
readers take counts and times from the MCAP file itself (its summary, or its
chunks when a killed recorder left none), so a stale count in a killed bag's
metadata.yaml loses nothing.

A full disk (``ENOSPC``, ``EDQUOT``, ``EFBIG``) stops the recording but does
not leave a broken file: the MCAP file is cut back to the last complete
chunk, its summary and footer are written into the space that frees, and
:class:`RecordingError` says so (if even that does not fit, the file ends
cleanly at the last complete chunk, readable as a truncated bag).
"""

from __future__ import annotations

import errno
import functools
import json
import os
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Self

import numpy as np
import yaml
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_ros2._dynamic import serialize_dynamic

from .definitions import TOPIC_TYPES, normalize_type, schema_text
from .mcap_writer import McapFileWriter
from .qos import default_qos, dump_profiles, parse_profiles

ROSBAG2_METADATA_VERSION = 9
_SPACE_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
_COMPRESSION = {"zstd": "zstd", "lz4": "lz4", "none": "", "": ""}


class RecordingError(RuntimeError):
    """A bag cannot be created or written (one-line, user-facing message)."""


def _library_id() -> str:
    """Library string stored in the MCAP header."""
    try:
        from preterm_lung_sim import __version__
    except ImportError:  # pragma: no cover
        __version__ = "unknown"
    return f"preterm_lung_sim/{__version__} (mcap-python)"


#: libyaml's emitter when PyYAML has it (same text as ``yaml.safe_dump``, ~5x faster)
_YAML_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)


def metadata_yaml_text(data: dict[str, Any]) -> str:
    """The text of a metadata.yaml (block style, keys in order)."""
    return yaml.dump(data, Dumper=_YAML_DUMPER, default_flow_style=False, sort_keys=False)


def to_metadata_record(data: dict[str, Any]) -> dict[str, str]:
    """Coerce a mapping to MCAP metadata (str values; structures as JSON)."""
    out: dict[str, str] = {}
    for key, value in data.items():
        out[str(key)] = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return out


def _locked(method: Callable[..., Any]) -> Callable[..., Any]:
    """Serialise calls on one writer (nodes write from more than one thread)."""

    @functools.wraps(method)
    def wrapper(self: BagWriter, *args: Any, **kwargs: Any) -> Any:
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


class _TopicInfo:
    """Book-keeping of one recorded topic."""

    __slots__ = ("channel_id", "count", "encoder", "msgtype", "name", "profiles")

    def __init__(self, name: str, msgtype: str, channel_id: int, profiles: list) -> None:
        self.name = name
        self.msgtype = msgtype
        self.channel_id = channel_id
        self.profiles = profiles
        self.count = 0
        self.encoder: Callable[[Any], bytes] | None = None


class BagWriter:
    """Write a rosbag2 MCAP bag directory.

    :param bag_dir: bag directory to create (must not exist or be empty).
    :param metadata: MCAP metadata written immediately.  A ``dict`` value
        becomes a metadata record of that name; ``str`` values are grouped in
        a record named ``"run"`` and also go to ``custom_data`` of metadata.yaml.
    :param compression: ``"zstd"``, ``"lz4"`` or ``"none"`` (MCAP chunk compression).
    :param chunk_size: uncompressed chunk size threshold in bytes.
    :param flush_interval_s: wall-time interval of forced chunk close + fsync.
    :param metadata_interval_s: wall-time interval of metadata.yaml refreshes while
        recording (each is a YAML dump of every topic's QoS, ~5-20 ms).
    :param compression_level: zstd level (default 3).
    :param background_flush: a daemon thread flushes buffered messages once
        ``flush_interval_s`` has passed even when no further message arrives
        (a paused or stopped publisher); writes also flush when it is due.
    """

    def __init__(
        self,
        bag_dir: str | os.PathLike,
        metadata: dict[str, str | dict] | None = None,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        flush_interval_s: float = 1.0,
        compression_level: int | None = None,
        background_flush: bool = True,
        metadata_interval_s: float = 10.0,
    ) -> None:
        if compression not in _COMPRESSION:
            raise RecordingError(f"unknown compression {compression!r} (zstd, lz4, none)")
        self.bag_dir = Path(bag_dir)
        self.compression = "" if compression == "none" else compression
        self.flush_interval_s = float(flush_interval_s)
        self.metadata_interval_s = float(metadata_interval_s)
        self._metadata_due = True  # metadata.yaml at the next flush (start, new topic)
        self._metadata_written = -float("inf")
        self.mcap_path = self.bag_dir / f"{self.bag_dir.name or 'bag'}_0.mcap"
        self._topics: dict[str, _TopicInfo] = {}
        self._schemas: dict[str, int] = {}
        self._custom_data: dict[str, str] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._count = 0
        self._closed = False
        self._closing = False
        self._lock = threading.RLock()
        self._dirty = False
        self._flush_error: RecordingError | None = None
        self._stop_flusher = threading.Event()
        self._checkpoint: tuple | None = None  # state after the last complete chunk
        self._checkpoint_chunks = 0
        self.salvaged: str | None = None  # set when a full disk stopped the recording
        self._stream = self._create_file()
        self._writer = McapFileWriter(
            self._stream,
            compression=_COMPRESSION[compression],
            chunk_size=chunk_size,
            level=compression_level,
        )
        self._guard(lambda: self._writer.start(profile="ros2", library=_library_id()))
        self._last_flush = time.monotonic()
        for name, value in (metadata or {}).items():
            if isinstance(value, dict):
                self.add_metadata(name, value)
            else:
                self._custom_data[str(name)] = str(value)
        if self._custom_data:
            self.add_metadata("run", dict(self._custom_data))
        self._background = background_flush
        self._sync_due = False  # a flush by a write left its fsync to the background thread
        self.flush()
        if background_flush:
            threading.Thread(target=self._flush_loop, name="bag-flush", daemon=True).start()

    def _flush_loop(self) -> None:
        """Background: flush buffered data that has waited ``flush_interval_s``."""
        while not self._stop_flusher.wait(max(0.01, self.flush_interval_s / 4)):
            fd = -1
            with self._lock:
                if self._closed or self._closing:
                    return
                try:
                    if self._dirty and \
                            time.monotonic() - self._last_flush >= self.flush_interval_s:
                        self.flush(sync=False)
                    if self._sync_due:  # the fsync of the last flush, outside the lock
                        self._sync_due = False
                        fd = self._guard(lambda: os.dup(self._stream.fileno()))
                except RecordingError as exc:  # reported by the next write
                    self._flush_error = exc
                    return
            if fd >= 0:
                try:
                    os.fsync(fd)
                except OSError as exc:
                    with self._lock:  # as a failed flush: reported by the next write
                        if not (self._closed or self._closing):
                            self._flush_error = self._io_error(exc)
                    return
                finally:
                    os.close(fd)

    # ------------------------------------------------------------------ setup
    def _create_file(self):
        """Create the bag directory and the MCAP file, failing early and clearly."""
        try:
            if self.bag_dir.exists():
                if not self.bag_dir.is_dir():
                    raise RecordingError(f"bag path exists and is not a directory: {self.bag_dir}")
                if any(self.bag_dir.iterdir()):
                    raise RecordingError(
                        f"bag directory already exists and is not empty: {self.bag_dir}"
                    )
            self.bag_dir.mkdir(parents=True, exist_ok=True)
            return open(self.mcap_path, "xb")
        except RecordingError:
            raise
        except OSError as exc:
            raise RecordingError(
                f"cannot create bag {self.bag_dir}: {exc.strerror or exc}"
            ) from None

    def _guard(self, action: Callable[[], Any]) -> Any:
        """Run a write action, turning I/O failures (e.g. disk full) into RecordingError."""
        try:
            return action()
        except OSError as exc:
            raise self._io_error(exc) from None

    def _io_error(self, exc: OSError) -> RecordingError:
        """The RecordingError for a failed write; on a full disk, finalise what was written."""
        text = f"cannot write bag {self.mcap_path}: {exc.strerror or exc}"
        if exc.errno in _SPACE_ERRORS and self._checkpoint is not None and not self._closed:
            text += "; " + self._salvage()
        return RecordingError(text)

    def _take_checkpoint(self) -> None:
        """Remember the state after a complete chunk (everything before it is in the file)."""
        self._checkpoint = (
            self._writer.checkpoint(),
            {name: info.count for name, info in self._topics.items()},
            self._count,
            self._start_ns,
            self._end_ns,
        )
        self._checkpoint_chunks = self._writer.chunk_count

    def _after_write(self) -> None:
        """A chunk was closed by this write: push it to the file and checkpoint there."""
        if self._writer.chunk_count != self._checkpoint_chunks:
            self._guard(self._stream.flush)
            self._take_checkpoint()

    def _salvage(self) -> str:
        """Disk full: cut the file back to the last complete chunk and finish it there."""
        writer_state, counts, count, start_ns, end_ns = self._checkpoint  # type: ignore[misc]
        good = writer_state[0]
        self._closed = True
        self._stop_flusher.set()
        old = self._stream
        try:
            fd = os.open(self.mcap_path, os.O_WRONLY)
        except OSError:
            return "recording stopped (the bag keeps what was written)"
        try:  # the old stream's buffer must never reach the file again
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, old.fileno())
            os.close(devnull)
            old.close()
        except (OSError, ValueError):
            pass
        stream = os.fdopen(fd, "wb")
        self._stream = stream
        for info in self._topics.values():
            info.count = counts.get(info.name, 0)
        self._count, self._start_ns, self._end_ns = count, start_ns, end_ns
        kept = "" if end_ns is None else f" up to {end_ns * 1e-9:.1f} s simulated time"
        try:
            os.ftruncate(fd, good)
            stream.seek(good)
            self._writer.restore(writer_state)
            self._writer.replace_stream(stream)
            self._writer.finish()
            stream.flush()
            os.fsync(fd)
            result = f"recording stopped; the bag was finalised with the data{kept}"
        except OSError:
            try:  # not even the summary fits: end cleanly at the last complete chunk
                stream.flush()
            except OSError:
                pass
            try:
                os.ftruncate(fd, good)
                os.fsync(fd)
            except OSError:
                pass
            result = f"recording stopped; the bag keeps the data{kept} (no summary: truncated)"
        finally:
            try:
                stream.close()
            except OSError:
                pass
        self.salvaged = result
        try:
            self._write_metadata_yaml()
        except RecordingError:
            pass  # the previous metadata.yaml stays
        return result

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ----------------------------------------------------------------- topics
    @property
    def topics(self) -> dict[str, str]:
        """Registered topics: name -> type."""
        return {name: info.msgtype for name, info in self._topics.items()}

    def _schema_id(self, msgtype: str) -> int:
        """Register (once) the ros2msg schema of ``msgtype``."""
        if msgtype not in self._schemas:
            text = schema_text(msgtype).encode()
            self._schemas[msgtype] = self._guard(
                lambda: self._writer.register_schema(msgtype, SchemaEncoding.ROS2, text)
            )
        return self._schemas[msgtype]

    @_locked
    def add_topic(self, topic: str, msgtype: str, qos_profile: str | list | None = None) -> None:
        """Register a topic.  ``qos_profile``: offered profiles (YAML string or list).

        ``None`` uses the patient's publisher defaults (see :mod:`.qos`).
        Registering the same topic again with the same type is a no-op.
        """
        self._check_open()
        msgtype = normalize_type(msgtype)
        if topic in self._topics:
            if self._topics[topic].msgtype != msgtype:
                raise RecordingError(
                    f"topic {topic} already registered as {self._topics[topic].msgtype}"
                )
            return
        profiles = parse_profiles(qos_profile) if qos_profile else default_qos(topic)
        schema_id = self._schema_id(msgtype)
        meta = {"offered_qos_profiles": dump_profiles(profiles)}
        channel_id = self._guard(
            lambda: self._writer.register_channel(topic, MessageEncoding.CDR, schema_id, meta)
        )
        self._topics[topic] = _TopicInfo(topic, msgtype, channel_id, profiles)
        self._metadata_due = True

    def _info(self, topic: str) -> _TopicInfo:
        """Topic info, auto-registering well-known patient topics."""
        info = self._topics.get(topic)
        if info is None:
            if topic not in TOPIC_TYPES:
                raise RecordingError(f"topic {topic} was not registered with add_topic()")
            self.add_topic(topic, TOPIC_TYPES[topic])
            info = self._topics[topic]
        return info

    # --------------------------------------------------------------- messages
    def write_serialized(
        self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int | None = None
    ) -> None:
        """Write one CDR-serialised message (log time = simulated time, ns)."""
        log_time_ns = int(log_time_ns)
        publish = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        with self._lock:
            self._check_open()
            info = self._topics.get(topic) or self._info(topic)
            self._dirty = True
            try:
                self._writer.add_message(info.channel_id, info.count, log_time_ns, publish, data)
            except OSError as exc:
                raise self._io_error(exc) from None
            info.count += 1
            self._count += 1
            if self._start_ns is None or log_time_ns < self._start_ns:
                self._start_ns = log_time_ns
            if self._end_ns is None or log_time_ns > self._end_ns:
                self._end_ns = log_time_ns
            self._after_write()
            if time.monotonic() - self._last_flush >= self.flush_interval_s:
                self.flush(sync=not self._background)

    @_locked
    def channel(self, topic: str) -> tuple[int, int]:
        """``(channel_id, next_sequence)`` of a topic (for pre-built records, see :mod:`.batch`)."""
        self._check_open()
        info = self._info(topic)
        return info.channel_id, info.count

    @_locked
    def write_block(
        self, records: bytes | memoryview, entries: dict[str, tuple[np.ndarray, np.ndarray]]
    ) -> None:
        """Write pre-built MCAP message records (see :meth:`McapFileWriter.add_block`).

        ``entries`` maps topic -> (log times ns, byte offsets within ``records``).
        The records must use :meth:`channel` ids and consecutive sequence numbers
        starting at its ``next_sequence``.
        """
        self._check_open()
        self._dirty = True
        index = {}
        for topic, (times, offsets) in entries.items():
            info = self._info(topic)
            index[info.channel_id] = (times, offsets)
            n = len(times)
            if n:
                info.count += n
                self._count += n
                lo, hi = int(np.min(times)), int(np.max(times))
                self._start_ns = lo if self._start_ns is None else min(self._start_ns, lo)
                self._end_ns = hi if self._end_ns is None else max(self._end_ns, hi)
        self._guard(lambda: self._writer.add_block(records, index))
        self._after_write()
        if time.monotonic() - self._last_flush >= self.flush_interval_s:
            self.flush(sync=not self._background)

    def encode(self, topic: str, msg: Any) -> bytes:
        """CDR-encode a dict (or attribute object) for ``topic`` with its schema."""
        info = self._info(topic)
        if info.encoder is None:
            encoders = serialize_dynamic(info.msgtype, schema_text(info.msgtype))
            info.encoder = encoders[info.msgtype]
        return info.encoder(msg)

    def write_dict(
        self, topic: str, log_time_ns: int, msg: dict, publish_time_ns: int | None = None
    ) -> None:
        """Encode ``msg`` (a dict of fields, nested dicts allowed) to CDR and write it."""
        self.write_serialized(topic, log_time_ns, self.encode(topic, msg), publish_time_ns)

    @_locked
    def add_metadata(self, name: str, data: dict[str, Any]) -> None:
        """Write an MCAP metadata record (values coerced to str, structures as JSON)."""
        self._check_open()
        self._dirty = True
        record = to_metadata_record(data)
        self._guard(lambda: self._writer.add_metadata(name, record))

    # -------------------------------------------------------------- lifecycle
    def _check_open(self) -> None:
        if self._flush_error is not None:
            raise self._flush_error
        if self._closed or self._closing:
            raise RecordingError(f"bag {self.bag_dir} is closed")

    @_locked
    def flush(self, sync: bool = True) -> None:
        """Close the open chunk, flush and fsync the file, refresh metadata.yaml when due.

        ``sync=False`` (a write that found the flush due, with the background
        thread running): the data goes to the operating system now (all a killed
        recorder needs) and the background thread fsyncs it, outside the lock
        (an fsync here takes 10-30 ms, which the simulation loop would wait).
        """
        if self._closed:
            return
        self._guard(self._writer.close_chunk)
        self._guard(self._stream.flush)
        if sync:
            self._guard(lambda: os.fsync(self._stream.fileno()))
            self._sync_due = False
        else:
            self._sync_due = True
        self._take_checkpoint()
        now = time.monotonic()
        if self._metadata_due or now - self._metadata_written >= self.metadata_interval_s:
            self._write_metadata_yaml()
        self._last_flush = now
        self._dirty = False

    @_locked
    def close(self) -> None:
        """Finish the MCAP file (summary + footer) and write metadata.yaml.

        Idempotent; safe to call from a ``finally`` after a signal.
        """
        if self._closed or self._closing:
            return
        self._closing = True
        self._stop_flusher.set()
        try:
            self._guard(self._writer.finish)
            self._guard(self._stream.flush)
            self._guard(lambda: os.fsync(self._stream.fileno()))
        finally:
            self._closed = True
            try:
                self._stream.close()
            except OSError:
                pass
            if self.salvaged is None:  # (a salvaged bag has written its metadata.yaml)
                self._write_metadata_yaml()

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    @property
    def message_count(self) -> int:
        """Messages written so far."""
        return self._count

    # --------------------------------------------------------- metadata.yaml
    def metadata_dict(self) -> dict[str, Any]:
        """The rosbag2 ``metadata.yaml`` content (version 9)."""
        start = self._start_ns or 0
        duration = (self._end_ns - start) if self._end_ns is not None else 0
        topics = [
            {
                "topic_metadata": {
                    "name": info.name,
                    "type": info.msgtype,
                    "serialization_format": "cdr",
                    "offered_qos_profiles": info.profiles,
                    "type_description_hash": "",
                },
                "message_count": info.count,
            }
            for info in self._topics.values()
        ]
        return {
            "rosbag2_bagfile_information": {
                "version": ROSBAG2_METADATA_VERSION,
                "storage_identifier": "mcap",
                "duration": {"nanoseconds": duration},
                "starting_time": {"nanoseconds_since_epoch": start},
                "message_count": self._count,
                "topics_with_message_count": topics,
                "compression_format": "",
                "compression_mode": "",
                "relative_file_paths": [self.mcap_path.name],
                "files": [
                    {
                        "path": self.mcap_path.name,
                        "starting_time": {"nanoseconds_since_epoch": start},
                        "duration": {"nanoseconds": duration},
                        "message_count": self._count,
                    }
                ],
                "custom_data": dict(self._custom_data) or None,
                "ros_distro": os.environ.get("ROS_DISTRO", "jazzy"),
            }
        }

    def _write_metadata_yaml(self) -> None:
        """Atomically (re)write metadata.yaml."""
        target = self.bag_dir / "metadata.yaml"
        tmp = self.bag_dir / ".metadata.yaml.tmp"
        text = metadata_yaml_text(self.metadata_dict())
        try:
            tmp.write_text(text, encoding="utf-8")
            os.replace(tmp, target)
            self._metadata_due = False
            self._metadata_written = time.monotonic()
        except OSError as exc:
            try:
                tmp.unlink(missing_ok=True)  # no half-written temporary left behind (disk full)
            except OSError:
                pass
            raise RecordingError(f"cannot write {target}: {exc.strerror or exc}") from None
