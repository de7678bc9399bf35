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
    assert enc.writer is None and not enc._pending


def test_cdr_struct_of_clock() -> None:
    packer, names = m.cdr_struct(c.CLOCK)
    assert packer.size == 12 and names == ["clock.sec", "clock.nanosec"]
