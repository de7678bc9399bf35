"""The patient publishes serialized CDR bytes (issue 15 item 7): the same bytes as rclpy.

``nodes._messages.SampleEncoder`` packs every sample message with a struct
built from :func:`preterm_lung_sim.recording.cdr.layout` and publishes the
bytes; a recording writes the same bytes in blocks.  Compared here with
``rclpy.serialization.serialize_message`` byte for byte, except the CDR
padding bytes, which rclpy leaves uninitialised (they hold whatever was in
its buffer; ours are zero, and no reader looks at them).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("rclpy")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from preterm_lung_msgs.msg import RespiratoryState  # noqa: E402
from preterm_lung_sim.interface import contract as c  # noqa: E402
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS  # noqa: E402
from preterm_lung_sim.nodes import _messages as m  # noqa: E402
from preterm_lung_sim.recording import cdr  # noqa: E402
from preterm_lung_sim.recording.bag_reader import open_bag  # noqa: E402
from preterm_lung_sim.recording.bag_writer import BagWriter  # noqa: E402


def data_bytes(msgtype: str) -> np.ndarray:
    """Mask of the bytes that carry data (encapsulation, fields, frame_id's NUL)."""
    lay = cdr.layout(msgtype)
    mask = np.zeros(4 + lay.size, dtype=bool)
    mask[:4] = True
    for name, fmt, offset in lay.fields:
        size = np.dtype(fmt).itemsize + (1 if name == cdr.FRAME_ID_LEN else 0)
        mask[4 + offset: 4 + offset + size] = True
    return mask


def same_cdr(ours: bytes, theirs: bytes, msgtype: str) -> bool:
    mask = data_bytes(msgtype)
    a, b = np.frombuffer(ours, np.uint8), np.frombuffer(theirs, np.uint8)
    return len(a) == len(b) == len(mask) and bool(np.all(a[mask] == b[mask])) \
        and not a[~mask].any()


def samples(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    rows = rng.normal(size=(n, len(SAMPLE_COLUMNS)))
    rows[:, 0] = 1.0 + 0.01 * np.arange(n) + 1e-10 * rng.random(n)  # ns rounding
    rows[:, 1] = np.arange(n) // 50
    return rows


def rclpy_messages(row: np.ndarray, offset_s: float) -> dict[str, Any]:
    """What the node published before: rclpy messages, per topic."""
    state = RespiratoryState(breath_index=int(row[1]))
    state.header.stamp = m.stamp(offset_s + row[0])
    for name in c.STATE_FIELDS:
        setattr(state, name, float(row[m.COLUMN[name]]))
    out: dict[str, Any] = {name: Float64(data=float(row[m.COLUMN[col]]))
                           for name, col in c.FLOAT_STREAMS.items()}
    out["state"] = state
    out["clock"] = Clock(clock=m.stamp(offset_s + row[0]))
    return out


class FakePublisher:
    def __init__(self, topic: str) -> None:
        self.topic_name, self.sent = topic, []

    def publish(self, data: bytes) -> None:
        assert isinstance(data, bytes)
        self.sent.append(data)


def publishers(ns: str = "/bed1") -> dict[str, FakePublisher]:
    names = [*c.FLOAT_STREAMS, "state"]
    pubs = {n: FakePublisher(f"{ns}/{n}") for n in names}
    pubs["clock"] = FakePublisher(f"{ns}/clock")
    return pubs


def test_structs_pack_what_rclpy_serializes() -> None:
    offset = 12.345
    pubs = publishers()
    enc = m.SampleEncoder(pubs)
    rows = samples(20)
    enc.publish(rows, offset, clock=True)
    types_ = {**dict.fromkeys(c.FLOAT_STREAMS, c.FLOAT64), "state": c.RESPIRATORY_STATE,
              "clock": c.CLOCK}
    msg_classes = {c.FLOAT64: Float64, c.RESPIRATORY_STATE: RespiratoryState, c.CLOCK: Clock}
    for i, row in enumerate(rows):
        for name, msg in rclpy_messages(row, offset).items():
            ours = pubs[name].sent[i]
            assert same_cdr(ours, serialize_message(msg), types_[name]), (name, i)
            assert deserialize_message(ours, msg_classes[types_[name]]) == msg, (name, i)


def test_recording_writes_the_published_bytes_in_time_order(tmp_path: Path) -> None:
    pubs = publishers()
    writer = BagWriter(tmp_path / "bag")
    for spec in c.TOPICS:
        if spec.direction == "out" and spec.name in (*c.FLOAT_STREAMS, "state", "clock"):
            writer.add_topic(pubs[spec.name].topic_name, spec.msg_type)
    writer.add_topic("/bed1/breath", c.BREATH_METRICS)
    enc = m.SampleEncoder(pubs, writer)
    rows = samples(700)
    chunks = [(rows[i:i + 7], 3.0, i % 21 == 0) for i in range(0, 700, 7)]
    for k, (chunk, offset, clock) in enumerate(chunks):
        enc.publish(chunk, offset, clock)
        if k == 40:  # another record in between: the kept samples go first
            enc.flush()
            writer.write_serialized("/bed1/breath", round((offset + chunk[-1, 0]) * 1e9),
                                    b"\x00\x01\x00\x00")
    enc.flush()
    writer.close()
    bag = open_bag(tmp_path / "bag")
    got: dict[str, list[bytes]] = {}
    times = []
    for topic, _type, log_ns, data in bag.raw_messages():
        got.setdefault(topic.rsplit("/", 1)[-1], []).append(data)
        times.append(log_ns)
    assert times == sorted(times)  # file order = time order
    for name, pub in pubs.items():
        assert got[name] == pub.sent, name
    assert len(got["clock"]) == sum(len(ch) for ch, _, ck in chunks if ck)
    assert len(got["breath"]) == 1


def test_publish_without_recording_keeps_nothing() -> None:
    enc = m.SampleEncoder(publishers())
    enc.publish(samples(3), 0.0, clock=False)
    enc.flush()
    assert enc.writer is None and not enc.pending


def test_cdr_struct_of_clock() -> None:
    packer, names = m.cdr_struct(c.CLOCK)
    assert packer.size == 12 and names == ["clock.sec", "clock.nanosec"]


def test_clock_mask_spreads_the_allowed_clocks_and_ends_with_the_last_row() -> None:
    assert m.clock_mask(4, False).tolist() == [False] * 4
    assert m.clock_mask(4, True).tolist() == [True] * 4
    assert m.clock_mask(4, True, 9).tolist() == [True] * 4
    assert m.clock_mask(4, True, 1).tolist() == [False, False, False, True]
    assert np.flatnonzero(m.clock_mask(100, True, 5)).tolist() == [19, 39, 59, 79, 99]
    assert m.clock_mask(0, True, 1).tolist() == []


def test_a_step_of_many_rows_publishes_clocks_at_the_capped_rate() -> None:
    """clock_max_rate_hz caps clocks per wall second also when a step carries many rows
    (lockstep at r = 0: a whole breath, ~100 rows): before, every row of such a step
    published its clock; at r = 0 a step now carries one."""
    import time
    from types import SimpleNamespace

    from preterm_lung_sim.nodes.patient_node import PatientNode

    node = SimpleNamespace(runner=SimpleNamespace(settings=SimpleNamespace(
        clock_max_rate_hz=500.0, real_time_factor=1.0)), _clock_wall=-np.inf)
    rows = PatientNode._clock_rows  # a plain method: no ROS node needed
    assert rows(node, 100, True) is None  # the first clock: every row
    node._clock_wall = time.monotonic() - 0.01  # 10 ms ago at 500 Hz: 5 clocks
    allowed = rows(node, 100, True)
    assert allowed is not None and 5 <= allowed < 100
    node._clock_wall = time.monotonic()
    assert rows(node, 100, True) == 1  # at least the step's last row
    assert rows(node, 1, True) is None and rows(node, 100, False) is None
    node._clock_wall = -np.inf
    node.runner.settings.real_time_factor = 0.0  # a step goes out at once: one clock
    assert rows(node, 100, True) == 1
    node.runner.settings.clock_max_rate_hz = 0.0  # 0: one per sample
    assert rows(node, 100, True) is None


def _check_message_indexes(mcap_path: Path) -> int:
    """Every MessageIndex entry points at a Message record of its channel and log time in
    its chunk (readers seek by them); returns the number of entries checked."""
    import struct

    import zstandard
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader

    checked = 0
    chunk = b""
    with open(mcap_path, "rb") as f:
        for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(record, Chunk):
                chunk = (zstandard.ZstdDecompressor().decompress(
                    record.data, max_output_size=record.uncompressed_size)
                    if record.compression == "zstd" else record.data)
            elif isinstance(record, MessageIndex):
                for log_ns, offset in record.records:
                    op, _length, channel_id, _seq, log_time = struct.unpack_from(
                        "<BQHIQ", chunk, offset)
                    assert (op, channel_id, log_time) == (5, record.channel_id, log_ns)
                    checked += 1
    return checked


def test_kept_records_go_between_the_samples_in_publish_order(tmp_path: Path) -> None:
    """Breaths, diagnostics and commands are kept in the samples' block (no block per
    breath): file order = publish order, sequences consecutive, message indexes exact."""
    pubs = publishers()
    writer = BagWriter(tmp_path / "bag", background_flush=False)
    for spec in c.TOPICS:
        if spec.direction == "out" and spec.name in (*c.FLOAT_STREAMS, "state", "clock"):
            writer.add_topic(pubs[spec.name].topic_name, spec.msg_type)
    writer.add_topic("/bed1/breath", c.BREATH_METRICS)
    writer.add_topic("/bed1/cpap_pressure", c.FLOAT64)
    enc = m.SampleEncoder(pubs, writer)
    rows = samples(600)
    expected: list[tuple[str, bytes]] = []
    start = 0
    for k, n in enumerate([1, 7, 100, 3, 60, 29, 200, 200]):
        chunk = rows[start:start + n]
        start += n
        before = {name: len(p.sent) for name, p in pubs.items()}
        enc.publish(chunk, 0.0, True, None if k % 2 else 2)
        sent = {name: p.sent[before[name]:] for name, p in pubs.items()}
        clocks = iter(sent["clock"])
        mask = m.clock_mask(len(chunk), True, None if k % 2 else 2)
        for i in range(len(chunk)):
            expected += [(name, sent[name][i]) for name in (*c.FLOAT_STREAMS, "state")]
            if mask[i]:
                expected.append(("clock", next(clocks)))
        end_ns = round(chunk[-1, 0] * 1e9)
        for topic in (["/bed1/breath"] if k % 3 else ["/bed1/breath", "/bed1/cpap_pressure"]):
            data = b"\x00\x01\x00\x00" + bytes([k]) * 8
            enc.keep(topic, end_ns, data)
            expected.append((topic.rsplit("/", 1)[-1], data))
    enc.flush()
    writer.close()
    got = [(topic.rsplit("/", 1)[-1], data)
           for topic, _type, _ns, data in open_bag(tmp_path / "bag").raw_messages()]
    assert got == expected
    with open(tmp_path / "bag" / "bag_0.mcap", "rb") as f:
        from mcap.reader import make_reader
        seqs: dict[str, list[int]] = {}
        for _schema, channel, message in make_reader(f).iter_messages(log_time_order=False):
            seqs.setdefault(channel.topic, []).append(message.sequence)
    assert all(s == list(range(len(s))) for s in seqs.values()), seqs
    assert _check_message_indexes(tmp_path / "bag" / "bag_0.mcap") == len(expected)
