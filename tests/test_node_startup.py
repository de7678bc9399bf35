"""Start-up of the node executables (issue 15 item 6).

* a text value for a number parameter is reported as "not a number", at
  start (one line, exit 2) and at run time;
* a run configured by a parameter file is named by that file (log,
  diagnostics, recording), not ``scenario default``;
* Ctrl-C while a node is still importing/starting exits quietly (code 0, as
  SIGINT of a running node), without a KeyboardInterrupt traceback.
"""

from __future__ import annotations

import os
import signal
import subprocess
import threading
from pathlib import Path

import pytest
from conftest import REPO, ProcessGroup
from test_node_support import RosClient, diag_values, executable, start_node

pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from preterm_lung_sim.interface import contract as c  # noqa: E402
from preterm_lung_sim.model.params import ParameterError  # noqa: E402
from preterm_lung_sim.nodes import _interrupt, _qos  # noqa: E402
from preterm_lung_sim.nodes._parameters import NodeParameters  # noqa: E402
from preterm_lung_sim.nodes._startup import scenario_label  # noqa: E402


# --------------------------------------------------------------- "not a number"
def test_text_for_a_number_is_not_a_number() -> None:
    with pytest.raises(ParameterError, match=r"^parameter 'real_time_factor' = 'abc' is not a "
                                             r"number; must be a number in \[0, 1e\+06\]$"):
        NodeParameters.from_values({"real_time_factor": "abc"})
    params = NodeParameters.from_values({})
    with pytest.raises(ParameterError, match="'chunk_s' = 'fast' is not a number"):
        params.check_changes([("chunk_s", "fast")], {})
    with pytest.raises(ParameterError, match="is outside the allowed range"):
        NodeParameters.from_values({"real_time_factor": "2e6"})  # a number, out of range


def test_text_for_a_number_at_start_is_one_line_exit_2(ros_env: dict[str, str]) -> None:
    run = subprocess.run([str(executable("patient_node", ros_env)), "--ros-args", "-p",
                          "real_time_factor:=abc"], capture_output=True, text=True,
                         env=ros_env, timeout=120)
    assert run.returncode == 2 and run.stderr.count("\n") == 1, run.stderr
    assert "parameter 'real_time_factor' = 'abc' is not a number" in run.stderr


# -------------------------------------------------------- a params_file run's name
def test_scenario_named_by_its_parameter_file(tmp_path: Path) -> None:
    model = tmp_path / "low.yaml"
    model.write_text("/**:\n  ros__parameters:\n    chest_wall:\n      d_w_cmh2o: 0.1\n")
    only_node = tmp_path / "launch_params_x"
    only_node.write_text("/bed1/patient:\n  ros__parameters:\n    real_time_factor: 2.0\n"
                         "    use_sim_time: false\n")
    other = tmp_path / "other.yaml"
    other.write_text("/bed2/patient:\n  ros__parameters:\n    chest_wall:\n      d_w_cmh2o: 1\n")
    args = ["patient_node", "--ros-args", "--params-file", str(model), "--params-file",
            str(only_node), "--params-file", str(other)]
    names = c.PATIENT_PARAM_BY_NAME
    assert scenario_label("default", args, "/bed1/patient", names) == str(model)
    assert scenario_label("high_cw", args, "/bed1/patient", names) == "high_cw"
    assert scenario_label("default", args[:2] + args[4:6], "/bed1/patient", names) == "default"


def test_params_file_run_logs_and_reports_the_file(ros_env: dict[str, str],
                                                   tmp_path: Path) -> None:
    config = str(REPO / "config/low_cw.yaml")
    log = tmp_path / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        client = RosClient("scenario_name_client")
        try:
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            proc = start_node(pg, "patient_node", ["--params-file", config], log=log)
            client.wait_for(lambda: bool(diag.msgs), 90, "diagnostics", proc)
            assert diag_values(diag.last)["scenario"] == config
        finally:
            client.close()
    assert f"patient running: scenario {config}," in log.read_text()


# ------------------------------------------------------------ Ctrl-C at start-up
def test_interrupt_hook_only_for_node_executables() -> None:
    before = signal.getsignal(signal.SIGINT)
    try:
        assert not _interrupt.install("/usr/bin/pytest")
        assert signal.getsignal(signal.SIGINT) is before
        assert _interrupt.install("/x/lib/preterm_lung_sim/patient_node")
        assert signal.getsignal(signal.SIGINT) is not before
    finally:
        signal.signal(signal.SIGINT, before)


@pytest.mark.parametrize("exe", ["patient_node", "cpap_controller_node"])
def test_ctrl_c_while_starting_is_quiet(ros_env: dict[str, str], exe: str) -> None:
    """SIGINT while the executable is still importing: no traceback, exit 0."""
    env = dict(ros_env, PYTHONPROFILEIMPORTTIME="1")  # one stderr line per finished import
    proc = subprocess.Popen([str(executable(exe, env)), "--ros-args"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)
    lines: list[str] = []
    importing = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("import time:") and line.rsplit("|", 1)[-1].strip() == "rclpy":
                # rclpy imported (after _interrupt), the project's own modules are next
                importing.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert importing.wait(60), "".join(lines[-20:])
        os.kill(proc.pid, signal.SIGINT)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    reader.join(timeout=5)
    out = "".join(line for line in lines if not line.startswith("import time:"))
    assert "Traceback" not in out and "KeyboardInterrupt" not in out, out
    assert code == 0, out
