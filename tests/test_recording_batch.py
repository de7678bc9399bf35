"""Batch recording (record_run) against the in-process Patient, the CDR packing, metadata."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory

from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import params_from_mapping, to_flat_dict
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params
from preterm_lung_sim.recording import cdr
from preterm_lung_sim.recording.analysis import analyze_bag, topic_columns
from preterm_lung_sim.recording.bag_reader import open_bag
from preterm_lung_sim.recording.bag_sink import RECORDED_TOPICS, BagEncoder
from preterm_lung_sim.recording.bag_writer import BagWriter, RecordingError
from preterm_lung_sim.recording.batch import params_from_bag, record_run
from preterm_lung_sim.recording.definitions import (
    BREATH_METRICS,
    FLOAT64,
    RESPIRATORY_STATE,
    TOPIC_TYPES,
)
from preterm_lung_sim.runner.engine import Engine, run_scenario, sampled

S3 = scenario_params(TABLE5["s3"], "constant")
SHORT_S = 72.0  # 0.02 h
STATE_FIELDS = SAMPLE_COLUMNS[2:]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """s3 recorded for 72 s in 25 s chunks, and the reference from one in-process advance."""
    ref = Engine(Scenario("s3", S3), cut=sampled(100.0, SHORT_S), horizon_s=SHORT_S).step()
    bag_dir = tmp_path_factory.mktemp("batch") / "s3"
    result = record_run(S3,
        bag_dir,
        max_hours=SHORT_S / 3600.0,
        chunk_s=25.0,
        metadata={"scenario": {"name": "s3", "variant": "constant"}, "command": "pytest"},
    )
    return {"ref": ref, "dir": bag_dir, "result": result}


def test_breaths_equal_patient(short_run: dict) -> None:
    ref, res = short_run["ref"], short_run["result"]
    analysis = analyze_bag(short_run["dir"])
    assert analysis.source == "breath" and not analysis.truncated
    assert analysis.breaths == len(ref.breaths) == res.breaths == 72
    np.testing.assert_array_equal(analysis.series["tidal_volume_ml"], ref.breaths[:, bl.M_VT])
    np.testing.assert_array_equal(analysis.series["eelv_ml"], ref.breaths[:, bl.M_EELV])
    np.testing.assert_array_equal(analysis.series["eilv_ml"], ref.breaths[:, bl.M_EILV])
    np.testing.assert_array_equal(analysis.series["c_l_ml_cmh2o"], ref.breaths[:, bl.M_CL])
    t_end = ref.breaths[:, bl.M_START] + ref.breaths[:, bl.M_DURATION]
    np.testing.assert_array_equal(analysis.series["t_end_s"], t_end)
    assert analysis.ttf_hours is None
    assert analysis.simulated_hours == pytest.approx(SHORT_S / 3600.0)


def test_state_samples_equal_patient(short_run: dict) -> None:
    """Every /state message, decoded by the dynamic (mcap_ros2) decoder, equals the sample rows."""
    samples = short_run["ref"].samples
    bag = open_bag(short_run["dir"])
    got = list(bag.messages(["/state"]))
    assert len(got) == len(samples) == 7201
    for (_, log_ns, msg), row in zip(got, samples, strict=True):
        assert log_ns == round(row[0] * 1e9)
        assert msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec == log_ns
        assert msg.header.frame_id == ""
        assert msg.breath_index == int(row[1])
        assert [getattr(msg, f) for f in STATE_FIELDS] == row[2:].tolist()
    log_ns, cols = topic_columns(bag, "/volume", ("data",))
    np.testing.assert_array_equal(cols["data"], samples[:, SAMPLE_COLUMNS.index("volume_ml")])
    np.testing.assert_array_equal(log_ns, np.rint(samples[:, 0] * 1e9).astype(np.int64))


def test_topics_counts_and_metadata(short_run: dict) -> None:
    bag_dir, n = short_run["dir"], len(short_run["ref"].samples)
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    counts = {
        t["topic_metadata"]["name"]: t["message_count"] for t in info["topics_with_message_count"]
    }
    assert list(counts) == list(RECORDED_TOPICS) == list(TOPIC_TYPES)
    for topic in (
        "/state",
        "/alveolar_pressure",
        "/pleural_pressure",
        "/flow",
        "/volume",
        "/clock",
    ):
        assert counts[topic] == n, topic
    assert counts["/breath"] == 72
    assert counts["/cpap_pressure"] == counts["/larynx_resistance"] == 0
    assert counts["/diagnostics"] == 4  # at the start and after each of the 3 chunks
    bag = open_bag(bag_dir)
    assert bag.metadata["run"]["recorder"] == "preterm-lung simulate"
    assert bag.metadata["run"]["command"] == "pytest"
    assert bag.metadata["run"]["software_version"]
    assert bag.metadata["scenario"] == {"name": "s3", "variant": "constant"}
    assert bag.metadata["parameters"] == {k: str(v) for k, v in to_flat_dict(S3).items()}
    assert params_from_bag(bag_dir) == S3
    assert "numpy" in bag.metadata["software"]
    assert len(yaml.safe_load(bag.metadata["static_curves"]["v_cw_ml"])) == 241
    assert yaml.safe_load(bag.metadata["result"]["breaths"]) == 72
    assert bag.metadata["command_history"] == {"commands": "[]"}


def test_offered_qos_as_the_node(short_run: dict) -> None:
    """The bag's offered QoS is what the node's rclpy publishers offer."""
    pytest.importorskip("rclpy")
    from preterm_lung_sim.nodes import _qos
    from preterm_lung_sim.recording.ros_types import profile_to_dict

    node_profiles = {"/breath": _qos.BREATH_QOS, "/clock": _qos.CLOCK_QOS,
                     "/diagnostics": _qos.DIAGNOSTICS_QOS}
    node_profiles |= {f"/{t}": _qos.COMMAND_QOS for t in _qos.COMMAND_TOPICS}
    node_profiles |= {f"/{t}": _qos.STREAM_QOS for t in _qos.STREAM_TOPICS}
    qos = open_bag(short_run["dir"]).qos_profiles
    assert set(qos) == set(TOPIC_TYPES) == set(node_profiles)
    keys = ("history", "depth", "reliability", "durability")
    for topic, profile in node_profiles.items():
        offered = profile_to_dict(profile)
        assert [qos[topic][0][k] for k in keys] == [offered[k] for k in keys], topic


def test_independent_mcap_reader(short_run: dict) -> None:
    """The mcap package's own readers: summary, CRCs, and mcap_ros2 decoding."""
    path = short_run["dir"] / "s3_0.mcap"
    ref = short_run["ref"]
    with open(path, "rb") as fp:
        reader = make_reader(fp, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        stats = reader.get_summary().statistics
        assert stats.message_count == 6 * len(ref.samples) + 72 + 4
        vts = [m.tidal_volume_ml for _, _, _, m in reader.iter_decoded_messages(topics=["/breath"])]
        clock = [m.clock for _, _, _, m in reader.iter_decoded_messages(topics=["/clock"])]
    assert vts == ref.breaths[:, bl.M_VT].tolist()
    assert clock[-1].sec == 72 and clock[-1].nanosec == 0
    with open(path, "rb") as fp:  # sequential pass, validating every chunk CRC
        n = sum(1 for _ in NonSeekingReader(fp, validate_crcs=True).iter_messages())
    assert n == stats.message_count
    with open(path, "rb") as fp:  # log-time order across chunks
        times = [m.log_time for _, _, m in make_reader(fp).iter_messages(log_time_order=True)]
    assert times == sorted(times)


def _mask(lay: cdr.Layout) -> np.ndarray:
    """Bytes of a serialised message that carry data (not alignment padding)."""
    mask = np.zeros(4 + lay.size, dtype=bool)
    mask[:4] = True
    for name, fmt, off in lay.fields:
        mask[4 + off : 4 + off + np.dtype(fmt).itemsize] = True
        if name == cdr.FRAME_ID_LEN:
            mask[4 + off + 4] = True  # the NUL of the empty string
    return mask


def test_cdr_packing_equals_rclpy(tmp_path: Path) -> None:
    """Packed bytes equal serialize_message output (padding aside) and deserialise back."""
    pytest.importorskip("rclpy")
    from builtin_interfaces.msg import Time
    from rclpy.serialization import deserialize_message, serialize_message
    from rosgraph_msgs.msg import Clock
    from std_msgs.msg import Float64

    from preterm_lung_msgs.msg import BreathMetrics, RespiratoryState

    rng = np.random.default_rng(7)
    samples = rng.normal(size=(6, len(SAMPLE_COLUMNS))) * 50.0
    samples[:, 0] = 86_399.99 + 0.01 * np.arange(6)  # large stamps, nanosecond rounding
    samples[:, 1] = np.arange(6) + 86_000
    breaths = rng.normal(size=(4, bl.N_MET)) * 10.0
    breaths[:, bl.M_INDEX] = [0, 1, 2, 4_000_000]
    breaths[:, bl.M_START] = np.abs(breaths[:, bl.M_START]) * 100.0
    breaths[:, bl.M_APNEA] = [0, 1, 0, 1]
    breaths[:, bl.M_FAILED] = [1, 0, 0, 1]
    with BagWriter(tmp_path / "b") as writer:
        enc = BagEncoder(writer)
        srows, _ = enc.sample_rows(samples)
        brows, _ = enc.breath_rows(breaths)

    def stamp(t: float) -> Time:
        ns = round(t * 1e9)
        return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def same(packed: bytes, msg: object, msgtype: str, cls: type) -> None:
        ref = serialize_message(msg)
        assert len(packed) == len(ref)
        mask = _mask(cdr.layout(msgtype))
        a, b = np.frombuffer(packed, np.uint8), np.frombuffer(ref, np.uint8)
        np.testing.assert_array_equal(a[mask], b[mask])
        assert deserialize_message(packed, cls) == msg

    for i, row in enumerate(samples.tolist()):
        st = RespiratoryState()
        st.header.stamp = stamp(row[0])
        st.breath_index = int(row[1])
        for name, value in zip(STATE_FIELDS, row[2:], strict=True):
            setattr(st, name, value)
        same(
            cdr.cdr_bytes(srows, "state", RESPIRATORY_STATE, i),
            st,
            RESPIRATORY_STATE,
            RespiratoryState,
        )
        volume = Float64(data=row[SAMPLE_COLUMNS.index("volume_ml")])
        same(cdr.cdr_bytes(srows, "volume", FLOAT64, i), volume, FLOAT64, Float64)
        clock = Clock(clock=stamp(row[0]))
        same(
            cdr.cdr_bytes(srows, "clock", "rosgraph_msgs/msg/Clock", i),
            clock,
            "rosgraph_msgs/msg/Clock",
            Clock,
        )
    for i, row in enumerate(breaths.tolist()):
        msg = BreathMetrics()
        for name, value in zip(bl.METRIC_NAMES, row, strict=True):
            if name == "breath_index":
                msg.breath_index = int(value)
            elif name in ("apnea", "failed"):
                setattr(msg, name, bool(value))
            else:
                setattr(msg, name, value)
        msg.header.stamp = stamp(msg.start_time_s + msg.duration_s)
        same(cdr.cdr_bytes(brows, "breath", BREATH_METRICS, i), msg, BREATH_METRICS, BreathMetrics)


def test_ttf_equals_patient(tmp_path: Path) -> None:
    """A run of s3 to failure: TTF in the result, the analysis and the metadata agree."""
    ref = run_scenario(Scenario("s3", S3), max_hours=1.0)
    assert ref.failed and 0.1 < ref.ttf_s / 3600.0 < 0.4
    seen: list[float] = []
    result = record_run(S3, tmp_path / "fail", max_hours=1.0, progress=seen.append)
    assert result.failed and result.failure_time_s == ref.ttf_s
    assert seen == sorted(seen) and seen[-1] == result.simulated_s
    analysis = analyze_bag(tmp_path / "fail")
    assert analysis.ttf_hours == pytest.approx(ref.ttf_s / 3600.0, rel=1e-12)
    assert analysis.breaths == ref.breaths == result.breaths
    assert analysis.series["failed"][-1] == 1.0 and analysis.series["failed"][:-1].max() == 0.0
    meta = open_bag(tmp_path / "fail").metadata["result"]
    assert float(meta["failure_time_s"]) == ref.ttf_s
    assert analysis.simulated_hours * 3600.0 == pytest.approx(ref.ttf_s, abs=0.02)


def test_path_errors_before_simulating(tmp_path: Path) -> None:
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "x").write_text("x")
    with pytest.raises(RecordingError, match="not empty"):
        record_run(S3, tmp_path / "used", max_hours=0.01)
    with pytest.raises(RecordingError, match="cannot create"):
        record_run(S3, "/proc/no_such_dir/bag", max_hours=0.01)
    with pytest.raises(ValueError):
        record_run(S3, tmp_path / "rate", max_hours=0.01, publish_rate_hz=0.0)


def test_interrupt_finalises_bag(tmp_path: Path) -> None:
    def stop(_t: float) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        record_run(S3, tmp_path / "int", max_hours=1.0, chunk_s=10.0, progress=stop)
    bag = open_bag(tmp_path / "int")
    assert not bag.truncated
    assert "KeyboardInterrupt" in bag.metadata["result"]["error"]
    assert analyze_bag(tmp_path / "int").breaths == 10


def _peak(bag_dir: Path, hours: float) -> int:
    params = params_from_mapping({"volume_loss.enabled": False}, S3)
    tracemalloc.start()
    record_run(params, bag_dir, max_hours=hours)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def test_batch_memory_bounded(tmp_path: Path) -> None:
    """4x the simulated time must not cost more memory (chunks are written and dropped)."""
    small = _peak(tmp_path / "a", 0.05)
    large = _peak(tmp_path / "b", 0.2)
    assert large < 1.3 * small + 1_000_000, (small, large)
    assert large < 64 * 1024 * 1024


def test_state_only_recording_recomputes_breaths(tmp_path: Path) -> None:
    """Without /breath the analysis recomputes breaths from /state: close to the model's."""
    params = params_from_mapping({"volume_loss.gain": 0.3}, S3)  # fails after ~2 min
    full = record_run(params, tmp_path / "full", max_hours=1.0)
    record_run(params, tmp_path / "state", max_hours=1.0, topics=["/state", "/clock"])
    bag = open_bag(tmp_path / "state")
    assert set(bag.topics) == {"/state", "/clock"}
    a, b = analyze_bag(tmp_path / "full"), analyze_bag(tmp_path / "state")
    assert a.source == "breath" and b.source == "state"
    assert full.failed and a.ttf_hours is not None
    # the run stopped at the end of the failing breath, so the last breath is complete;
    # EI/EE from 10 ms samples differ slightly from the model's own (first breath: transient)
    n = b.breaths
    assert n == a.breaths
    np.testing.assert_array_equal(b.series["breath_index"], a.series["breath_index"])
    np.testing.assert_array_equal(b.series["t_end_s"], a.series["t_end_s"])
    for key, rtol in (("tidal_volume_ml", 0.005), ("eelv_ml", 5e-4), ("f_rec_ei", 0.002),
                      ("c_l_ml_cmh2o", 0.003)):
        np.testing.assert_allclose(b.series[key][1:], a.series[key][1:], rtol=rtol, err_msg=key)
    assert b.ttf_hours == a.ttf_hours
    with pytest.raises(ValueError, match="unknown topics"):
        record_run(params, tmp_path / "bad", max_hours=0.01, topics=["/nope"])
    assert not (tmp_path / "bad").exists()


def test_disk_full_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    from preterm_lung_sim.recording import batch as batch_mod
    from preterm_lung_sim.recording.mcap_writer import McapFileWriter

    class Full:
        f_bavail, f_frsize, f_blocks, f_flag = 10, 4096, 1_000_000, 0

    monkeypatch.setattr(batch_mod.os, "statvfs", lambda _p: Full())
    with pytest.raises(RecordingError, match="MB free"):
        record_run(S3, tmp_path / "full", max_hours=0.01)
    assert not (tmp_path / "full").exists()
    monkeypatch.undo()

    calls = {"n": 0}
    original = McapFileWriter._write

    def failing_write(self: McapFileWriter, data: bytes) -> None:
        calls["n"] += 1
        if calls["n"] > 12:  # header and the first chunks go through, then the disk is full
            raise OSError(errno.ENOSPC, "No space left on device")
        original(self, data)

    monkeypatch.setattr(McapFileWriter, "_write", failing_write)
    with pytest.raises(RecordingError, match="No space left on device"):
        record_run(S3, tmp_path / "enospc", max_hours=0.1, chunk_s=5.0)
    # not even the summary fits: the file ends cleanly at the last complete chunk
    from preterm_lung_sim.recording.bag_reader import open_bag

    monkeypatch.undo()
    bag = open_bag(tmp_path / "enospc")
    assert bag.truncated and not bag.gaps
    assert bag.metadata["parameters"]  # what was complete before the disk filled


def test_disk_full_salvage_finishes_the_file(tmp_path: Path,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """ENOSPC in the middle of a chunk: cut back to the last chunk and write the summary."""
    import errno

    from preterm_lung_sim.recording.bag_reader import open_bag
    from preterm_lung_sim.recording.mcap_writer import McapFileWriter

    original = McapFileWriter.close_chunk
    calls = {"n": 0}

    def failing_close(self: McapFileWriter) -> None:
        if self._chunk_messages:
            calls["n"] += 1
            if calls["n"] == 6:  # the sixth chunk hits a full disk half-way through
                self._stream.write(b"\x06partial chunk bytes")
                raise OSError(errno.ENOSPC, "No space left on device")
        original(self)

    monkeypatch.setattr(McapFileWriter, "close_chunk", failing_close)
    with pytest.raises(RecordingError, match="the bag was finalised with the data up to"):
        record_run(S3, tmp_path / "full", max_hours=0.1, chunk_s=5.0)
    monkeypatch.undo()
    bag = open_bag(tmp_path / "full")
    assert not bag.truncated and not bag.gaps  # a complete file with summary and footer
    times = [t for _, _, t, _ in bag.raw_messages(["/breath"])]
    assert times and times == sorted(times)
    assert not (tmp_path / "full" / ".metadata.yaml.tmp").exists()
