"""Patient node 2.0 over DDS: what ROS users do (issue 7 items 1-3, 5, 7).

Real processes, started as ``ros2 run`` resolves them; the test client
stands in for ``ros2 topic pub`` (a default-QoS rclpy publisher) and
``ros2 param dump`` (the node's list/get parameter services).
"""

from __future__ import annotations

import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml
from conftest import REPO, ProcessGroup
from test_node_support import RosClient, diag_values, start_node, write_params

rclpy = pytest.importorskip("rclpy")

from rcl_interfaces.srv import DescribeParameters, GetParameters, ListParameters  # noqa: E402
from rclpy.parameter import parameter_value_to_python  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics, BreathWaveform  # noqa: E402
from preterm_lung_sim.interface import contract  # noqa: E402
from preterm_lung_sim.model.scenarios import preset_params  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402

pytestmark = pytest.mark.ros
START = 90.0
FAST = ["-p", "real_time_factor:=50.0"]


def dump_parameters(client: RosClient, node: str, proc: Any) -> dict[str, Any]:
    """What ``ros2 param dump`` writes: every parameter from list + get, nested by '.'."""
    names = client.call(ListParameters, f"{node}/list_parameters",
                        ListParameters.Request(), proc=proc).result.names
    values = client.call(GetParameters, f"{node}/get_parameters",
                         GetParameters.Request(names=list(names)), proc=proc).values
    nested: dict[str, Any] = {}
    for name, value in zip(names, values, strict=True):
        *groups, key = name.split(".")
        cur = nested
        for g in groups:
            cur = cur.setdefault(g, {})
        cur[key] = parameter_value_to_python(value)
    return {node: {"ros__parameters": nested}}


def test_default_qos_command_publisher_reaches_the_patient(ros_env, tmp_path: Path) -> None:
    """Item 1: ``create_publisher(Float64, "cpap_pressure", 10)`` (= ``ros2 topic pub``)."""
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", FAST, log=tmp_path / "p.log")
        client = RosClient("default_qos_client")
        try:
            breath = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            pub = client.node.create_publisher(Float64, "cpap_pressure", 10)  # default QoS
            client.wait_for(lambda: pub.get_subscription_count() >= 1, START,
                            "the patient's command reader to match a default-QoS publisher",
                            proc)
            client.wait_for(lambda: len(breath) >= 1, START, "a breath", proc)
            pub.publish(Float64(data=5.0))
            client.wait_for(lambda: breath.last.p_ao_cmh2o == 5.0, 30, "CPAP 5 in breath", proc)
            # a latched publisher works as well, and its sample is applied once
            client.publish("larynx_resistance", Float64(data=200.0), _qos.COMMAND_QOS)
            client.wait_for(lambda: breath.last.larynx_resistance_cmh2o_s_l == 200.0, 30,
                            "larynx 200 in breath", proc)
        finally:
            client.close()
    log = (tmp_path / "p.log").read_text()
    assert log.count("cpap_pressure = 5 from") == 1, log
    assert log.count("larynx_resistance = 200 from") == 1, log


def test_param_dump_round_trip_node_and_cli(ros_env, tmp_path: Path) -> None:
    """Item 2: dump -> restart with it -> same parameters; the CLI reads it too."""
    dump = tmp_path / "p.yaml"
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", [*FAST, "-p", "preset:=high_cw",
                                               "-p", "breath_sync:=true"])
        client = RosClient("dump_client")
        try:
            first = dump_parameters(client, "/patient", proc)
        finally:
            client.close()
    params = first["/patient"]["ros__parameters"]
    assert "start_type_description_service" in params and "use_sim_time" in params
    dump.write_text(yaml.safe_dump(first))
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", ["--params-file", str(dump)],
                          log=tmp_path / "restart.log")
        client = RosClient("dump_client2")
        try:
            second = dump_parameters(client, "/patient", proc)
        finally:
            client.close()
        assert proc.poll() is None, (tmp_path / "restart.log").read_text()
    assert second == first
    cli = subprocess.run([str(REPO / ".venv/bin/preterm-lung"), "steady-state", str(dump),
                          "--json"], capture_output=True, text=True, env=ros_env, timeout=300)
    assert cli.returncode == 0, cli.stderr
    assert '"eelv_ml"' in cli.stdout or "frc" in cli.stdout.lower()


def test_two_beds_never_share_a_clock(ros_env, tmp_path: Path) -> None:
    """Item 3: /bed1 and /bed2 publish <ns>/clock; a use_sim_time node's time never goes back."""
    with ProcessGroup(env=ros_env) as pg:
        procs = [start_node(pg, "patient_node", ["-r", f"__ns:=/bed{i}", "-p",
                                                 f"real_time_factor:={rtf}"])
                 for i, rtf in ((1, 20.0), (2, 5.0))]
        client = RosClient("clock_client")
        try:
            sim = rclpy.create_node(
                "sim_time_listener", context=client.ctx,
                cli_args=["--ros-args", "-r", "/clock:=/bed1/clock"],
                parameter_overrides=[rclpy.parameter.Parameter("use_sim_time", value=True)])
            client.executor.add_node(sim)
            root = client.subscribe("/clock", Clock, _qos.CLOCK_QOS)
            bed2 = client.subscribe("/bed2/clock", Clock, _qos.CLOCK_QOS)
            times: list[int] = []

            def sample() -> bool:
                times.append(sim.get_clock().now().nanoseconds)
                return times[-1] > 5e9 and len(bed2) > 10

            client.wait_for(sample, START, "5 s of /bed1 simulated time", procs[0])
            client.spin_for(1.0)
            sample()
        finally:
            client.close()
    assert all(b >= a for a, b in zip(times, times[1:], strict=False)), "time went back"
    assert len(root) == 0  # nobody publishes the global /clock


def test_scenario_and_preset_parameters(ros_env, tmp_path: Path) -> None:
    """Item 5: ``preset: high_cw`` in a params file and ``scenario:=FILE`` with events."""
    scen = tmp_path / "braking.yaml"
    scen.write_text(yaml.safe_dump({"preset": "high_cw", "events": [
        {"at_s": 5.0, "larynx_resistance_cmh2o_s_l": 200.0}]}))
    params = write_params(tmp_path / "preset.yaml", {"preset": "high_cw"})
    high = preset_params("high_cw")
    with ProcessGroup(env=ros_env) as pg:
        p1 = start_node(pg, "patient_node", ["-r", "__ns:=/a", "--params-file", str(params),
                                             *FAST], log=tmp_path / "a.log")
        p2 = start_node(pg, "patient_node", ["-r", "__ns:=/b", "-p", f"scenario:={scen}",
                                             "-p", "publish_mode:=breaths",
                                             "-p", "breath_waveforms:=true",
                                             "-p", "start_paused:=true", *FAST],
                        log=tmp_path / "b.log")
        client = RosClient("scenario_client")
        try:
            values = client.call(GetParameters, "/a/patient/get_parameters",
                                 GetParameters.Request(names=["chest_wall.d_w_cmh2o"]),
                                 timeout=START, proc=p1).values
            assert parameter_value_to_python(values[0]) == high.chest_wall.d_w_cmh2o
            breath = client.subscribe("/b/breath", BreathMetrics, _qos.BREATH_QOS)
            wave = client.subscribe("/b/breath_waveform", BreathWaveform, _qos.WAVEFORM_QOS)
            client.wait_for(lambda: client.node.count_publishers("/b/breath") >= 1
                            and client.node.count_publishers("/b/breath_waveform") >= 1,
                            START, "the /b patient's publishers", p2)
            client.pause(False, p2, service="/b/pause")  # breaths are volatile: then resume
            client.wait_for(lambda: len(breath) and breath.last.larynx_resistance_cmh2o_s_l
                            == 200.0, START, "the scenario's braking event", p2)
            client.wait_for(lambda: len(wave) >= 2, 30, "breath waveforms", p2)
        finally:
            client.close()
    before = [b for b in breath.msgs if b.start_time_s + b.duration_s <= 5.0]
    assert before and all(b.larynx_resistance_cmh2o_s_l == 20.0 for b in before)
    w = wave.last
    assert len(w.t_s) == len(w.volume_ml) > 20 and w.sample_period_s == pytest.approx(0.01)
    # an unknown preset is one line and exit 2
    bad = subprocess.run([str(start_node.__globals__["executable"]("patient_node", ros_env)),
                          "--ros-args", "-p", "preset:=nope"], capture_output=True, text=True,
                         env=ros_env, timeout=120)
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1, bad.stderr
    assert "unknown scenario 'nope'" in bad.stderr


def test_parameter_types_ranges_and_messages(ros_env, tmp_path: Path) -> None:
    """Item 7: ints and '5e1' for doubles, the project's range message, (0, 1], logs."""
    log = tmp_path / "p.log"
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", ["-p", "real_time_factor:=5e1"], log=log)
        ctrl = start_node(pg, "cpap_controller_node", [])
        client = RosClient("param_client")
        try:
            got = client.call(GetParameters, "/patient/get_parameters",
                              GetParameters.Request(names=["real_time_factor"]),
                              timeout=START, proc=proc).values[0]
            assert parameter_value_to_python(got) == 50.0 and isinstance(
                parameter_value_to_python(got), float)
            (ok,) = client.set_params("/patient", real_time_factor=2)  # an integer
            assert ok.successful, ok.reason
            got = client.call(GetParameters, "/patient/get_parameters",
                              GetParameters.Request(names=["real_time_factor"])).values[0]
            assert parameter_value_to_python(got) == 2.0
            (bad,) = client.set_params("/patient", real_time_factor=2e6)
            spec = contract.PATIENT_PARAM_BY_NAME["real_time_factor"]
            assert not bad.successful and bad.reason == (
                f"parameter 'real_time_factor' = 2000000.0 is outside the allowed range "
                f"{spec.allowed()}")
            (flag,) = client.set_params("/patient", stop_on_failure=1)
            assert not flag.successful and "true or false" in flag.reason
            desc = client.call(DescribeParameters, "/cpap_controller/describe_parameters",
                               DescribeParameters.Request(names=["trigger_frec"]),
                               timeout=START, proc=ctrl).descriptors[0]
            assert "(0, 1]" in desc.additional_constraints + desc.description
            (zero,) = client.set_params("/cpap_controller", trigger_frec=0.0)
            assert not zero.successful and "(0, 1]" in zero.reason
            client.pause(True, proc)
            client.pause(False, proc)
            diag = client.subscribe("/diagnostics", __import__(
                "diagnostic_msgs.msg", fromlist=["DiagnosticArray"]).DiagnosticArray,
                _qos.DIAGNOSTICS_QOS)
            client.wait_for(lambda: len(diag) > 0, 10, "diagnostics", proc)
            assert diag_values(diag.last)["scenario"] == "default"
        finally:
            client.close()
    text = log.read_text()
    assert "paused at sim_time_s=" in text and "running at sim_time_s=" in text
