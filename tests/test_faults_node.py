"""The patient node's own faults (issue 8 items 1, 4, 5, 6): real processes, real files.

A recording problem at start is one line and exit 2; a full disk mid-run stops
the recording only (the patient keeps simulating and publishing, the bag that
was written is readable, diagnostics say ERROR with the reason).
"""

from __future__ import annotations

import os
import signal
import subprocess
from pathlib import Path

import pytest
from conftest import ProcessGroup
from test_faults_record import tmpfs
from test_node_support import RosClient, diag_values, executable, start_node

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402
from preterm_lung_sim.recording.bag_reader import open_bag  # noqa: E402

pytestmark = pytest.mark.ros
START = 90.0


def run_node(env: dict[str, str], name: str, *ros_args: str,
             timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(executable(name, env)), "--ros-args", *ros_args],
                          capture_output=True, text=True, env=env, timeout=timeout)


def one_line_exit_2(out: subprocess.CompletedProcess, needle: str) -> None:
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], out.stderr
    assert "Traceback" not in out.stderr


@pytest.mark.parametrize("kind", ["non_empty_bag", "file", "long_path"])
def test_bad_record_path_is_one_line_exit_2(kind: str, ros_env, tmp_path: Path) -> None:
    if kind == "non_empty_bag":
        target = tmp_path / "bag"
        target.mkdir()
        (target / "metadata.yaml").write_text("x")
    elif kind == "file":
        target = tmp_path / "file"
        target.write_text("x")
    else:
        target = tmp_path / ("x" * 5000)
    out = run_node(ros_env, "patient_node", "-p", f"record_path:={target}")
    one_line_exit_2(out, "[patient]")


def test_read_only_record_path_is_one_line_exit_2(ros_env, tmp_path: Path) -> None:
    with tmpfs(tmp_path / "ro", "5m", read_only=True) as mnt:
        out = run_node(ros_env, "patient_node", "-p", f"record_path:={mnt / 'bag'}")
    one_line_exit_2(out, "[patient]")


def test_disk_full_mid_run_keeps_the_patient_running(ros_env, tmp_path: Path) -> None:
    with tmpfs(tmp_path / "mnt", "12m") as mnt:
        bag = mnt / "bag"
        log = tmp_path / "p.log"
        with ProcessGroup(env=ros_env) as pg:
            proc = start_node(pg, "patient_node", [
                "-p", "real_time_factor:=0.0", "-p", f"record_path:={bag}"], log=log)
            client = RosClient("disk_full_client")
            try:
                diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
                breath = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)

                def stopped_recording() -> bool:
                    return any(d.status and d.status[0].level == DiagnosticStatus.ERROR
                               and "recording" in d.status[0].message for d in diag.msgs)

                client.wait_for(stopped_recording, 300, "diagnostics ERROR: recording "
                                "stopped", proc)
                n = len(breath)
                client.wait_for(lambda: len(breath) > n + 20, 60,
                                "breaths after the disk filled", proc)
                values = diag_values(diag.last)
                assert values["failed"] == "False"
            finally:
                client.close()
            proc.send_signal(signal.SIGINT)
            assert proc.wait(timeout=30) == 0, log.read_text()[-3000:]
        text = log.read_text()
        assert "recording to" in text and "the patient keeps running" in text
        assert "Traceback" not in text
        assert not list(bag.glob("*.tmp")) and not list(bag.glob(".*.tmp"))
        reader = open_bag(bag)
        states = sum(1 for _ in reader.messages(["/state"]))
        assert states > 1000


def test_use_sim_time_maybe_is_one_line_exit_2(ros_env) -> None:
    for exe in ("patient_node", "cpap_controller_node"):
        out = run_node(ros_env, exe, "-p", "use_sim_time:=maybe")
        one_line_exit_2(out, "use_sim_time")


def test_unknown_parameter_in_a_file_is_exit_2(ros_env, tmp_path: Path) -> None:
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    chest_wal.d_w_cmh2o: 1.0\n")
    out = run_node(ros_env, "patient_node", "--params-file", str(params))
    one_line_exit_2(out, "unknown parameter 'chest_wal.d_w_cmh2o'")


def test_huge_chunk_buffer_is_refused(ros_env) -> None:
    out = run_node(ros_env, "patient_node", "-p", "publish_rate_hz:=10000.0", "-p",
                   "chunk_s:=60.0")
    one_line_exit_2(out, "samples per chunk")


def test_two_beds_tell_their_diagnostics_apart(ros_env, tmp_path: Path) -> None:
    with ProcessGroup(env=ros_env) as pg:
        procs = [start_node(pg, "patient_node", ["-r", f"__ns:=/bed{i}"]) for i in (1, 2)]
        client = RosClient("diag_client")
        try:
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)

            def both() -> bool:
                names = {d.status[0].name for d in diag.msgs if d.status}
                return {"/bed1/patient: simulation", "/bed2/patient: simulation"} <= names
            client.wait_for(both, START, "diagnostics of both beds", procs[0])
            ids = {d.status[0].hardware_id for d in diag.msgs if d.status}
            assert ids == {"virtual_preterm_patient:/bed1/patient",
                           "virtual_preterm_patient:/bed2/patient"}
        finally:
            client.close()


def test_sigterm_mid_run_finalises(ros_env, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", ["-p", "real_time_factor:=0.0",
                                               "-p", f"record_path:={bag}"])
        client = RosClient("term_client")
        try:
            breath = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            client.wait_for(lambda: len(breath) > 50, START, "breaths", proc)
        finally:
            client.close()
        os.kill(proc.pid, signal.SIGTERM)
        assert proc.wait(timeout=30) == 0
    reader = open_bag(bag)
    assert not reader.truncated and "result" in reader.metadata
