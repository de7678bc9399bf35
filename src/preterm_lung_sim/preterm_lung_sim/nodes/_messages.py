"""ROS messages of the patient's output rows (sample rows, breath rows, reports).

Field orders come from the model (``SAMPLE_COLUMNS``, ``METRIC_NAMES``) and
the contract (``STATE_FIELDS``, ``FLOAT_STREAMS``); stamps are simulated time.
"""

from __future__ import annotations

import struct
import time
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from mcap.opcode import Opcode

from preterm_lung_msgs.msg import BreathMetrics, BreathWaveform
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.model.breath_loop import METRIC_NAMES
from preterm_lung_sim.recording import cdr
from preterm_lung_sim.recording.mcap_writer import MESSAGE_PREFIX
from preterm_lung_sim.runner.paced import ERROR, OK, WARN, DiagnosticReport

LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR}
COLUMN = {name: i for i, name in enumerate(("t_s", "breath_index", *c.STATE_FIELDS))}
WAVE_FIELDS = [f for f in BreathWaveform.get_fields_and_field_types()
               if f not in ("header", "breath_index", "sample_period_s", "t_s")]
_BOOL_METRICS = frozenset({"apnea", "failed"})


def stamp(t_s: float) -> Time:
    """Simulated seconds -> builtin_interfaces/Time."""
    ns = round(t_s * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def cdr_struct(msgtype: str) -> tuple[struct.Struct, list[str]]:
    """A ``struct.Struct`` packing one message as CDR (encapsulation + body), and its fields.

    Built from :func:`..recording.cdr.layout` (the byte layout the recorder and
    the batch writer use): each field at its aligned offset, padding (and the
    empty ``frame_id``'s NUL) as zero bytes.  Arguments: the encapsulation
    (``CDR_LE``), then the fields in order.
    """
    lay = cdr.layout(msgtype)
    fmt, pos = "<I", 0
    for _name, np_fmt, offset in lay.fields:
        if offset > pos:
            fmt += f"{offset - pos}x"
        dt = np.dtype(np_fmt)
        fmt += dt.char
        pos = offset + dt.itemsize
    if lay.size > pos:
        fmt += f"{lay.size - pos}x"
    packer = struct.Struct(fmt)
    assert packer.size == 4 + lay.size, (msgtype, packer.size, lay.size)
    return packer, lay.names()


NS = 1_000_000_000
#: Sample rows buffered for the recording before they are written as one block.
RECORD_BLOCK_ROWS = 256
#: ... or this much wall time after the first of them (a slow run loses little on a kill).
RECORD_BLOCK_WALL_S = 0.25


def raw_publish(pub: Any) -> Any:
    """The fastest way to publish serialized ``bytes`` on an rclpy publisher.

    ``Publisher.publish`` checks the message's type and enters the handle's
    context for every call (about 2 us, as long as the publish itself); its
    handle's ``publish_raw`` is the same call without them.  The node publishes
    on its own publishers from the simulation thread and destroys them only
    after that loop has ended, so the guard is not needed there.  Anything else
    (a test's fake publisher) keeps its ``publish``.
    """
    raw = getattr(getattr(pub, "handle", None), "publish_raw", None)
    return raw if callable(raw) else pub.publish


def clock_mask(n_rows: int, clock: bool, clock_rows: int | None = None) -> np.ndarray:
    """Which of ``n_rows`` sample rows also publish the clock: none, all (``clock_rows``
    None or >= ``n_rows``), or ``clock_rows`` spread evenly, the last row always."""
    mask = np.zeros(n_rows, dtype=bool)
    if not clock or n_rows == 0:
        return mask
    if clock_rows is None or clock_rows >= n_rows:
        mask[:] = True
        return mask
    k = max(1, int(clock_rows))
    mask[(np.arange(1, k + 1) * n_rows) // k - 1] = True
    return mask


class SampleEncoder:
    """Publishes sample rows as serialized CDR: the Float64 streams, ``state``, ``clock``.

    The hot path.  Each message is packed by a :func:`cdr_struct` and handed to
    the publisher as ``bytes`` (:func:`raw_publish`: rclpy publishes the
    serialized message as is: no Python message object, no conversion, no
    serialisation).
    With a recording the rows are kept and written in blocks of pre-built MCAP
    records (:meth:`flush`, numpy over the block, :mod:`..recording.cdr`), the
    same bytes as published; call :meth:`flush` before writing anything else to
    the recording, so the file stays in time order.
    """

    def __init__(self, pubs: dict[str, Any], writer: Any | None = None) -> None:
        self._streams = [(raw_publish(pubs[n]), COLUMN[col])
                         for n, col in c.FLOAT_STREAMS.items()]
        self._state = raw_publish(pubs["state"])
        self._clock = raw_publish(pubs["clock"])
        self.float_struct, names = cdr_struct(c.FLOAT64)
        if names != ["data"]:
            raise ValueError(f"{c.FLOAT64} fields {names}")
        self.state_struct, names = cdr_struct(c.RESPIRATORY_STATE)
        if names != ["header.stamp.sec", "header.stamp.nanosec", cdr.FRAME_ID_LEN,
                     "breath_index", *c.STATE_FIELDS]:
            raise ValueError(f"{c.RESPIRATORY_STATE} fields {names} are not the sample "
                             "columns in order")
        self.clock_struct, names = cdr_struct(c.CLOCK)
        if names != ["clock.sec", "clock.nanosec"]:
            raise ValueError(f"{c.CLOCK} fields {names}")
        self.writer = writer
        #: (key, topic, msgtype) of the records of one sample row, in publish order
        self.records = (*((f"s{i}", pubs[n].topic_name, c.FLOAT64)
                          for i, n in enumerate(c.FLOAT_STREAMS)),
                        ("state", pubs["state"].topic_name, c.RESPIRATORY_STATE),
                        ("clock", pubs["clock"].topic_name, c.CLOCK))
        # kept for the recording: the rows in one buffer (with each row's time offset and
        # clock flag), single messages as (rows kept before it, topic, log ns, bytes)
        self._rows = np.empty((0, 0))
        self._offsets = np.empty(0)
        self._clocks = np.zeros(0, dtype=bool)
        self._n = 0
        self._singles: list[tuple[int, str, int, bytes]] = []
        self._pending_since = 0.0

    def publish(self, rows: np.ndarray, offset_s: float, clock: bool,
                clock_rows: int | None = None) -> None:
        """Publish the rows (and keep them for the recording, if any).

        ``clock``: also publish the clock, with every row, or with ``clock_rows``
        of them spread evenly and ending with the last row (the wall-rate cap
        ``clock_max_rate_hz`` holds when one step carries a whole breath).
        """
        fpack, spack, cpack = (self.float_struct.pack, self.state_struct.pack,
                               self.clock_struct.pack)
        streams, state, clock_pub = self._streams, self._state, self._clock
        every = clock and (clock_rows is None or clock_rows >= len(rows))
        some = clock_mask(len(rows), True, clock_rows).tolist() if clock and not every \
            else None
        for i, row in enumerate(rows.tolist()):
            sec, nsec = divmod(round((offset_s + row[0]) * 1e9), NS)
            for pub, col in streams:
                pub(fpack(cdr.CDR_LE, row[col]))
            state(spack(cdr.CDR_LE, sec, nsec, 1, int(row[1]), *row[2:]))
            if every or (some is not None and some[i]):
                clock_pub(cpack(cdr.CDR_LE, sec, nsec))
        if self.writer is not None:
            k = len(rows)
            self._reserve(k, rows.shape[1])
            if not self.pending:
                self._pending_since = time.monotonic()
            n = self._n
            self._rows[n:n + k] = rows
            self._offsets[n:n + k] = offset_s
            self._clocks[n:n + k] = every if some is None else some
            self._n = n + k
            self._flush_if_due()

    @property
    def pending(self) -> int:
        """Rows and single messages kept for the recording, not yet written."""
        return self._n + len(self._singles)

    def _reserve(self, k: int, columns: int) -> None:
        """Room for ``k`` more rows in the buffer (what it holds is written first)."""
        if self._n + k <= len(self._rows) and self._rows.shape[1] == columns:
            return
        self.flush()
        if k > len(self._rows) or self._rows.shape[1] != columns:
            size = max(2 * RECORD_BLOCK_ROWS, k)
            self._rows = np.empty((size, columns))
            self._offsets = np.empty(size)
            self._clocks = np.zeros(size, dtype=bool)

    def keep(self, topic: str, log_time_ns: int, data: bytes) -> None:
        """Record one serialized message after the rows published so far (publish order).

        Breaths, waveforms, diagnostics and applied commands go into the same
        block as the samples around them, so a breath does not cost a block.
        """
        if self.writer is None:
            return
        if not self.pending:
            self._pending_since = time.monotonic()
        self._singles.append((self._n, topic, int(log_time_ns), data))
        self._flush_if_due()

    def _flush_if_due(self) -> None:
        if self._n >= RECORD_BLOCK_ROWS or len(self._singles) >= RECORD_BLOCK_ROWS \
                or time.monotonic() - self._pending_since >= RECORD_BLOCK_WALL_S:
            self.flush()

    def flush(self) -> None:
        """Write what is kept as one block of MCAP records (RecordingError/OSError raise)."""
        if not self.pending:
            return
        n, singles = self._n, self._singles
        self._n, self._singles = 0, []
        if self.writer is None:
            return
        records, entries = self.block(self._rows[:n], self._offsets[:n], self._clocks[:n],
                                      singles)
        self.writer.write_block(records, entries)

    def block(self, samples: np.ndarray, offsets: np.ndarray, with_clock: np.ndarray,
              singles: list[tuple[int, str, int, bytes]]
              ) -> tuple[bytes, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """MCAP message records in publish order, and their index (topic -> log times ns,
        byte offsets), for ``BagWriter.write_block``.

        ``samples`` (rows, with each row's time offset and whether it published a clock):
        each row's six records built with numpy; ``singles`` (rows kept before it, topic,
        log ns, CDR bytes, from :meth:`keep`) placed after the rows kept before them.
        """
        assert self.writer is not None, "records are built only when recording"
        if len(samples):
            data, entries, row_start, rows_of = self._sample_block(samples, offsets,
                                                                   with_clock)
        else:
            data, entries, row_start, rows_of = b"", {}, np.zeros(0, dtype=np.int64), {}
        if not singles:
            return data, entries
        parts: list[bytes] = []
        shift = np.zeros(len(row_start), dtype=np.int64)  # bytes inserted before each row
        done, inserted = 0, 0
        extra: dict[str, tuple[list[int], list[int]]] = {}
        seqs: dict[str, tuple[int, int]] = {}
        for position, topic, log_ns, payload in singles:
            cut = int(row_start[position]) if position < len(row_start) else len(data)
            parts.append(data[done:cut])
            done = cut
            if topic not in seqs:
                seqs[topic] = self.writer.channel(topic)
            channel_id, seq = seqs[topic]
            seqs[topic] = (channel_id, seq + 1)
            record = MESSAGE_PREFIX.pack(Opcode.MESSAGE, 22 + len(payload), channel_id,
                                         seq, log_ns, log_ns) + payload
            rec_times, rec_offsets = extra.setdefault(topic, ([], []))
            rec_times.append(log_ns)
            rec_offsets.append(cut + inserted)
            parts.append(record)
            inserted += len(record)
            shift[position:] += len(record)
        parts.append(data[done:])
        for topic, (times_ns, offsets_b) in list(entries.items()):
            entries[topic] = (times_ns, offsets_b + shift[rows_of[topic]])
        for topic, (rec_times, rec_offsets) in extra.items():
            entries[topic] = (np.asarray(rec_times, dtype=np.int64),
                              np.asarray(rec_offsets, dtype=np.int64))
        return b"".join(parts), entries

    def _sample_block(self, samples: np.ndarray, offsets: np.ndarray, with_clock: np.ndarray
                      ) -> tuple[bytes, dict[str, tuple[np.ndarray, np.ndarray]],
                                 np.ndarray, dict[str, Any]]:
        """The six records of every kept row (numpy over the block), their index, each
        row's byte offset and, per topic, the rows that carry its records."""
        assert self.writer is not None
        ns = np.rint((samples[:, 0] + offsets) * 1e9).astype(np.int64)  # = publish()'s round
        dtype, starts = cdr.row_dtype_cached(tuple((k, t) for k, _, t in self.records))
        rows = np.zeros(len(samples), dtype=dtype)
        first: dict[str, int] = {}
        for key, topic, msgtype in self.records:
            channel_id, first[key] = self.writer.channel(topic)
            cdr.fill_prefix(rows, key, msgtype, channel_id, first[key], ns)
        # clock records exist only in the rows that published a clock: their own sequence
        seq = np.zeros(len(rows), dtype=np.int64)
        seq[with_clock] = np.arange(first["clock"], first["clock"] + int(with_clock.sum()))
        rows["clock:seq"] = seq.astype(np.uint32)
        for i, (_, col) in enumerate(self._streams):
            rows[f"s{i}:data"] = samples[:, col]
        cdr.fill_stamp(rows, "state", "header.stamp", ns)
        rows["state:breath_index"] = samples[:, 1].astype(np.uint32)
        for name in c.STATE_FIELDS:
            rows[f"state:{name}"] = samples[:, COLUMN[name]]
        cdr.fill_stamp(rows, "clock", "clock", ns)
        size = dtype.itemsize
        clock_size = size - starts["clock"]
        if with_clock.all():
            data = rows.tobytes()
        else:
            keep = np.ones((len(rows), size), dtype=bool)
            keep[~with_clock, starts["clock"]:] = False  # no clock record in those rows
            data = rows.view(np.uint8).reshape(len(rows), size)[keep].tobytes()
        row_len = np.where(with_clock, size, size - clock_size)
        row_start = np.concatenate(([0], np.cumsum(row_len)[:-1])).astype(np.int64)
        entries = {topic: (ns, row_start + starts[key])
                   for key, topic, _ in self.records if key != "clock"}
        rows_of: dict[str, Any] = {topic: slice(None) for _, topic, _ in self.records}
        if with_clock.any():
            clock_topic = self.records[-1][1]
            entries[clock_topic] = (ns[with_clock], row_start[with_clock] + starts["clock"])
            rows_of[clock_topic] = with_clock
        return data, entries, row_start, rows_of


def breath_message(row: list[float], offset_s: float) -> tuple[BreathMetrics, float]:
    """One breath row -> BreathMetrics stamped at the end of the breath, and that time."""
    msg = BreathMetrics()
    for field, value in zip(METRIC_NAMES, row, strict=True):
        setattr(msg, field, int(value) if field == "breath_index" else
                bool(value) if field in _BOOL_METRICS else value)
    t_end = offset_s + msg.start_time_s + msg.duration_s
    msg.header.stamp = stamp(t_end)
    return msg, t_end


def waveform_message(breath: BreathMetrics, rows: np.ndarray, offset_s: float,
                     sample_period_s: float) -> BreathWaveform:
    """That breath's sample rows as one BreathWaveform."""
    wave = BreathWaveform(breath_index=breath.breath_index, sample_period_s=sample_period_s)
    wave.header.stamp = breath.header.stamp
    wave.t_s = (rows[:, 0] + offset_s).tolist()
    for field in WAVE_FIELDS:
        setattr(wave, field, rows[:, COLUMN[field]].tolist())
    return wave


def diagnostic_array(report: DiagnosticReport, node_name: str) -> DiagnosticArray:
    """The runner's report, named by the node's fully qualified name (beds apart)."""
    status = DiagnosticStatus(
        level=LEVELS[report.level], name=f"{node_name}: simulation", message=report.message,
        hardware_id=f"virtual_preterm_patient:{node_name}",
        values=[KeyValue(key=k, value=v) for k, v in report.values.items()])
    arr = DiagnosticArray(status=[status])
    arr.header.stamp = stamp(report.sim_time_s)
    return arr
