"""BagWriter / open_bag round trip, metadata.yaml, bounded memory."""

from __future__ import annotations

import math
import tracemalloc
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from preterm_lung_sim.recording.bag_reader import open_bag
from preterm_lung_sim.recording.bag_writer import BagWriter, RecordingError
from preterm_lung_sim.recording.definitions import TOPIC_TYPES, schema_text
from preterm_lung_sim.recording.synthetic import state_dict

NS = 1_000_000_000


def _stamp(ns: int) -> dict:
    return {"stamp": {"sec": ns // NS, "nanosec": ns % NS}, "frame_id": "patient"}


def _write_sample(bag_dir: Path, n: int = 500) -> list[dict]:
    states = []
    with BagWriter(bag_dir, metadata={"scenario": "unit", "parameters": {"gamma": 0.95}}) as w:
        for i in range(n):
            ns = i * 10_000_000
            msg = state_dict(ns / NS, i // 100, 1.0, 0.8, 5.0)
            msg["header"] = _stamp(ns)
            w.write_dict("/state", ns, msg)
            w.write_dict("/flow", ns, {"data": msg["flow_ml_s"]})
            w.write_dict("/clock", ns, {"clock": {"sec": ns // NS, "nanosec": ns % NS}})
            states.append(msg)
        w.write_dict("/cpap_pressure", 0, {"data": 5.0})
        w.write_dict(
            "/diagnostics",
            0,
            {
                "header": _stamp(0),
                "status": [
                    {
                        "level": 1,
                        "name": "patient",
                        "message": "ok",
                        "values": [{"key": "k", "value": "v"}],
                    }
                ],
            },
        )
    return states


def test_schema_text_concatenation() -> None:
    text = schema_text("diagnostic_msgs/msg/DiagnosticArray")
    assert "MSG: diagnostic_msgs/DiagnosticStatus" in text
    assert "MSG: diagnostic_msgs/KeyValue" in text
    assert "MSG: builtin_interfaces/Time" in text
    assert ("=" * 80 + "\nMSG: std_msgs/Header") in text
    state = schema_text(TOPIC_TYPES["/state"])
    assert "float64 r_s_cmh2o_s_l" in state and "MSG: std_msgs/Header" in state


def test_round_trip(tmp_path: Path) -> None:
    bag_dir = tmp_path / "run1"
    states = _write_sample(bag_dir)
    assert (bag_dir / "run1_0.mcap").is_file()
    bag = open_bag(bag_dir)
    assert not bag.truncated
    assert bag.topics["/state"] == "preterm_lung_msgs/msg/RespiratoryState"
    assert bag.metadata["run"] == {"scenario": "unit"}
    assert bag.metadata["parameters"] == {"gamma": "0.95"}
    got = [(t, m) for _, t, m in bag.messages(["/state"])]
    assert len(got) == len(states)
    for (log_ns, msg), ref in zip(got, states, strict=True):
        assert msg.header.stamp.sec * NS + msg.header.stamp.nanosec == log_ns
        assert msg.v_a_ml == pytest.approx(ref["v_a_ml"])
        assert msg.breath_index == ref["breath_index"]
    raw = list(bag.raw_messages(["/flow"]))
    assert raw[0][1] == "std_msgs/msg/Float64" and isinstance(raw[0][3], bytes)
    qos = bag.qos_profiles
    assert qos["/cpap_pressure"][0]["durability"] == "transient_local"
    assert qos["/clock"][0]["reliability"] == "best_effort"
    assert qos["/state"][0]["depth"] == 100


def test_independent_mcap_decoder(tmp_path: Path) -> None:
    states = _write_sample(tmp_path / "b")
    with open(tmp_path / "b" / "b_0.mcap", "rb") as fp:
        reader = make_reader(fp, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        values = [m.v_a_ml for _, ch, _, m in reader.iter_decoded_messages(topics=["/state"])]
        diag = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/diagnostics"])]
    assert values == pytest.approx([s["v_a_ml"] for s in states])
    assert diag[0].status[0].values[0].key == "k"


def test_metadata_yaml(tmp_path: Path) -> None:
    _write_sample(tmp_path / "b", n=300)
    info = yaml.safe_load((tmp_path / "b" / "metadata.yaml").read_text())[
        "rosbag2_bagfile_information"
    ]
    assert info["version"] == 9 and info["storage_identifier"] == "mcap"
    counts = {
        t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]
    }
    assert counts == {
        "/state": 300,
        "/flow": 300,
        "/clock": 300,
        "/cpap_pressure": 1,
        "/diagnostics": 1,
    }
    assert info["message_count"] == sum(counts.values())
    assert info["relative_file_paths"] == ["b_0.mcap"]
    assert info["files"][0]["message_count"] == info["message_count"]
    assert info["duration"]["nanoseconds"] == 299 * 10_000_000
    assert info["starting_time"]["nanoseconds_since_epoch"] == 0
    profile = info["topics_with_message_count"][0]["topic_metadata"]["offered_qos_profiles"][0]
    assert set(profile) == {
        "history",
        "depth",
        "reliability",
        "durability",
        "deadline",
        "lifespan",
        "liveliness",
        "liveliness_lease_duration",
        "avoid_ros_namespace_conventions",
    }


def test_construction_errors(tmp_path: Path) -> None:
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(RecordingError, match="not empty"):
        BagWriter(tmp_path / "full")
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecordingError):
        BagWriter(tmp_path / "file" / "bag")
    with pytest.raises(RecordingError, match="cannot create"):
        BagWriter("/proc/no_such_dir/bag")


def test_close_idempotent(tmp_path: Path) -> None:
    w = BagWriter(tmp_path / "b")
    w.write_dict("/flow", 1, {"data": 1.0})
    w.close()
    w.close()
    with pytest.raises(RecordingError):
        w.write_dict("/flow", 2, {"data": 1.0})


def _peak_bytes(bag_dir: Path, n: int) -> int:
    w = BagWriter(bag_dir, flush_interval_s=3600.0)
    msg = state_dict(0.0, 0, 1.0, 0.8, 5.0)
    msg["header"] = _stamp(0)
    data = w.encode("/state", msg)
    tracemalloc.start()
    for i in range(n):
        w.write_serialized("/state", i * 10_000_000, data)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    w.close()
    return peak


def test_bounded_memory(tmp_path: Path) -> None:
    small = _peak_bytes(tmp_path / "a", 50_000)
    large = _peak_bytes(tmp_path / "b", 200_000)
    # 4x the messages must not cost anywhere near 4x the memory
    assert large < 1.5 * small + 512 * 1024, (small, large)
    assert large < 8 * 1024 * 1024


def test_sinusoid_values_exact(tmp_path: Path) -> None:
    with BagWriter(tmp_path / "s") as w:
        for i in range(100):
            w.write_dict("/volume", i, {"data": math.sin(i)})
    values = [m.data for _, _, m in open_bag(tmp_path / "s" / "s_0.mcap").messages()]
    assert values == [math.sin(i) for i in range(100)]


def _metadata_counts(bag_dir: Path) -> dict[str, int]:
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: t["message_count"]
            for t in info["topics_with_message_count"]}


def test_metadata_yaml_refreshed_only_when_due(tmp_path: Path) -> None:
    """Flushes rewrite metadata.yaml at the start, for a new topic, every
    metadata_interval_s and at the end, not at every flush (a YAML dump of every
    topic's QoS is ~5-20 ms, once a wall second it was up to 15% of a fast node)."""
    bag_dir = tmp_path / "b"
    w = BagWriter(bag_dir, metadata_interval_s=3600.0, background_flush=False)
    w.add_topic("/flow", TOPIC_TYPES["/flow"])
    w.flush()  # a new topic: written
    assert _metadata_counts(bag_dir) == {"/flow": 0}
    for i in range(10):
        w.write_dict("/flow", i, {"data": float(i)})
        w.flush()
    assert _metadata_counts(bag_dir) == {"/flow": 0}  # not due: the counts of the start
    w.metadata_interval_s = 0.0
    w.flush()
    assert _metadata_counts(bag_dir) == {"/flow": 10}
    w.metadata_interval_s = 3600.0
    w.write_dict("/flow", 10, {"data": 1.0})
    w.close()  # the end: always
    assert _metadata_counts(bag_dir) == {"/flow": 11}


def test_metadata_yaml_text_is_safe_dump(tmp_path: Path) -> None:
    """The fast emitter (libyaml when present) writes exactly yaml.safe_dump's text."""
    from preterm_lung_sim.recording.bag_writer import metadata_yaml_text

    _write_sample(tmp_path / "b", n=20)
    text = (tmp_path / "b" / "metadata.yaml").read_text()
    data = yaml.safe_load(text)
    assert metadata_yaml_text(data) == text
    assert text == yaml.safe_dump(data, default_flow_style=False, sort_keys=False)


def test_a_write_leaves_the_fsync_to_the_background_thread(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """A write that finds the flush due writes the chunk to the file at once (a killed
    recorder keeps it) and leaves its fsync (10-30 ms here) to the background thread,
    outside the lock, so the simulation loop does not wait for the disk."""
    import os
    import threading
    import time

    import preterm_lung_sim.recording.bag_writer as bw

    synced: list[str] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:
        synced.append(threading.current_thread().name)
        real_fsync(fd)

    monkeypatch.setattr(bw.os, "fsync", fsync)
    w = BagWriter(tmp_path / "b", flush_interval_s=0.05)
    try:
        w.add_topic("/flow", TOPIC_TYPES["/flow"])
        synced.clear()
        time.sleep(0.1)  # the flush is due at the next write
        w.write_dict("/flow", 0, {"data": 1.0})
        assert threading.current_thread().name not in synced
        assert [m.data for _, _, m in open_bag(tmp_path / "b").messages()] == [1.0]
        deadline = time.monotonic() + 10
        while "bag-flush" not in synced and time.monotonic() < deadline:
            time.sleep(0.01)
        assert "bag-flush" in synced
    finally:
        w.close()
