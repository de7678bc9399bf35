"""Patient node recordings (record_path): node vs batch, SIGKILL then analyze."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, WS_INSTALL, BackgroundNode, ProcessGroup

from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model.params import load_params, params_from_mapping
from preterm_lung_sim.recording.analysis import analyze_bag, topic_columns
from preterm_lung_sim.recording.bag_reader import BagError, open_bag
from preterm_lung_sim.recording.batch import params_from_bag, record_run
from preterm_lung_sim.runner.engine import run_scenario

PATIENT_NODE = WS_INSTALL / "preterm_lung_sim" / "lib" / "preterm_lung_sim" / "patient_node"
CLI = REPO / ".venv" / "bin" / "preterm-lung"
HIGH_CW = REPO / "config" / "high_cw.yaml"
GAIN = 0.3  # volume-loss gain: high_cw fails after ~2 simulated minutes instead of 18
STATE_FIELDS = ("volume_ml", "v_a_ml", "p_el_cmh2o", "flow_ml_s", "f_rec", "breath_index")

pytestmark = pytest.mark.skipif(not PATIENT_NODE.exists(), reason="workspace not built")


def _wait(condition: Callable[[], bool], timeout: float, what: str,
          proc: subprocess.Popen, log: Path) -> None:
    """Poll ``condition`` until true; fail early if the node died."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        if proc.poll() is not None:
            pytest.fail(f"node exited ({proc.returncode}) waiting for {what}: "
                        f"{log.read_text()[-2000:]}")
        time.sleep(0.1)
    pytest.fail(f"timeout waiting for {what}: {log.read_text()[-2000:]}")


def _live(bag_dir: Path) -> tuple[int, bool]:
    """(breaths, failed) readable so far from a bag that is still being written."""
    try:
        result = analyze_bag(bag_dir)
    except BagError:  # not created yet / header not flushed yet
        return 0, False
    return result.breaths, result.ttf_hours is not None


def _start(pg: ProcessGroup, bag_dir: Path, log: Path, *params: str) -> subprocess.Popen:
    args = [str(PATIENT_NODE), "--ros-args", "--params-file", str(HIGH_CW),
            "-p", f"record_path:={bag_dir}"]
    for p in params:
        args += ["-p", p]
    out = open(log, "w")  # noqa: SIM115  (closed with the process group)
    return pg.start(args, stdout=out, stderr=subprocess.STDOUT)


def test_node_and_batch_recordings_agree(process_group: ProcessGroup, tmp_path: Path) -> None:
    """Round trip node -> MCAP -> analyze, and the batch run of the recorded parameters."""
    node_bag, log = tmp_path / "node", tmp_path / "node.log"
    proc = _start(process_group, node_bag, log, "real_time_factor:=0.0",
                  "stop_on_failure:=true", f"volume_loss.gain:={GAIN}")
    _wait(lambda: _live(node_bag)[1], 90, "failure in the live bag", proc, log)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=20) == 0, log.read_text()[-2000:]

    node = analyze_bag(node_bag)
    assert not node.truncated and node.source == "breath"
    params = params_from_bag(node_bag)  # the recording alone reproduces the run
    assert params == params_from_mapping({"volume_loss.gain": GAIN}, load_params(HIGH_CW))
    ref = run_scenario(Scenario("high_cw", params), max_hours=1.0)
    assert node.ttf_hours == pytest.approx(ref.ttf_s / 3600.0, rel=1e-12)

    batch_bag = tmp_path / "batch"
    record_run(params, batch_bag, max_hours=1.0)
    batch = analyze_bag(batch_bag)
    assert batch.ttf_hours == node.ttf_hours
    n = min(node.breaths, batch.breaths)
    assert n == node.breaths == batch.breaths == ref.breaths
    for key in ("tidal_volume_ml", "eelv_ml", "eilv_ml", "c_l_ml_cmh2o", "t_end_s"):
        np.testing.assert_allclose(node.series[key][:n], batch.series[key][:n], rtol=1e-6,
                                   err_msg=key)

    nb, bb = open_bag(node_bag), open_bag(batch_bag)
    assert nb.topics == bb.topics
    assert nb.qos_profiles == bb.qos_profiles
    assert nb.metadata["parameters"] == bb.metadata["parameters"]
    # Node bags carry the same records as batch bags (Fig 2 curves, result, commands).
    assert set(bb.metadata) <= set(nb.metadata) | {"scenario"}
    assert nb.metadata["static_curves"] == bb.metadata["static_curves"]
    result = nb.metadata["result"]
    assert float(result["failure_time_s"]) == pytest.approx(ref.ttf_s, rel=1e-12)
    t_node, s_node = topic_columns(nb, "/state", STATE_FIELDS)
    t_batch, s_batch = topic_columns(bb, "/state", STATE_FIELDS)
    assert len(t_node) == len(t_batch) > 10_000
    np.testing.assert_array_equal(t_node, t_batch)
    # The node integrates in 0.01 s chunks, the batch in 60 s chunks: the solver's steps
    # differ at the chunk ends, so samples agree to ~1e-10 of each signal's range, not bitwise.
    for key in STATE_FIELDS:
        _close(s_node[key], s_batch[key], key)
    for topic in ("/flow", "/volume", "/alveolar_pressure", "/pleural_pressure"):
        a, b = topic_columns(nb, topic, ("data",)), topic_columns(bb, topic, ("data",))
        np.testing.assert_array_equal(a[0], b[0])
        _close(a[1]["data"], b[1]["data"], topic)


def _close(actual: np.ndarray, desired: np.ndarray, what: str) -> None:
    scale = float(np.max(np.abs(desired))) or 1.0
    np.testing.assert_allclose(actual, desired, rtol=1e-6, atol=1e-6 * scale, err_msg=what)


class _ClockWatch(BackgroundNode):
    """In-process subscriber remembering the latest /clock (simulated ns)."""

    def __init__(self) -> None:
        from rosgraph_msgs.msg import Clock

        from preterm_lung_sim.recording.ros_types import subscription_qos

        super().__init__("clock_watch")
        self.latest_ns = 0
        self.node.create_subscription(Clock, "/clock", self._on_clock, subscription_qos("/clock"))
        self.start()

    def _on_clock(self, msg: object) -> None:
        clock = msg.clock  # type: ignore[attr-defined]
        self.latest_ns = clock.sec * 1_000_000_000 + clock.nanosec


def test_sigkill_during_recording_then_analyze(process_group: ProcessGroup, tmp_path: Path,
                                               ros_env: dict[str, str]) -> None:
    """kill -9: every completed chunk is recovered, at most ~1 s of wall time is lost."""
    pytest.importorskip("rclpy")
    rtf = 4.0
    bag_dir, log = tmp_path / "killed", tmp_path / "killed.log"
    watch = _ClockWatch()
    try:
        proc = _start(process_group, bag_dir, log, f"real_time_factor:={rtf}")
        _wait(lambda: watch.latest_ns > 8e9, 60, "8 simulated seconds on /clock", proc, log)
        _wait(lambda: _live(bag_dir)[0] >= 3, 30, "3 breaths in the live bag", proc, log)
        seen = _live(bag_dir)[0]
        sim_at_kill = watch.latest_ns * 1e-9
        process_group._signal_group(proc, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        watch.close()
    assert proc.returncode == -signal.SIGKILL

    out = subprocess.run([str(CLI), "analyze", str(bag_dir), "--json"], capture_output=True,
                         text=True, timeout=60, cwd=REPO, env=ros_env)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["truncated"] is True
    assert "truncated" in out.stderr and len(out.stderr.strip().splitlines()) == 1
    assert data["breaths"] >= seen
    assert data["metadata"]["run"]["recorder"] == "patient_node"
    lost_s = sim_at_kill - data["simulated_hours"] * 3600.0
    # chunks are closed + fsync'd every 1 s of wall time (= rtf simulated seconds); allow
    # another second of scheduling slack on a loaded machine
    assert lost_s < rtf * 2.0, (sim_at_kill, data["simulated_hours"] * 3600.0)
    text = subprocess.run([str(CLI), "analyze", str(bag_dir)], capture_output=True, text=True,
                          timeout=60, cwd=REPO, env=ros_env)
    assert text.returncode == 0 and "truncated: yes" in text.stdout
