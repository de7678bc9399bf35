"""patient_node as a real process over DDS (localhost, the session's domain id).

One patient runs at real_time_factor 1 for the interface checks (topics,
types, QoS, rates, units, /clock, diagnostics, bad commands, run-time
parameter validation, pause, reset, SIGTERM); separate short-lived processes
check bad parameter files and SIGINT with a recording.
"""

from __future__ import annotations

import math
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO, WS_INSTALL, ProcessGroup
from test_node_support import (
    PREFIX,
    RosClient,
    diag_values,
    executable,
    stamp_s,
    start_node,
    write_params,
)

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics, RespiratoryState  # noqa: E402
from preterm_lung_sim.interface import contract  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402

START_TIMEOUT = 90.0  # first start may compile the numba core (~10 s on 2 cores)
HIGH_CW = REPO / "config" / "high_cw.yaml"

EXPECTED_TOPICS = {
    "/alveolar_pressure": "std_msgs/msg/Float64",
    "/pleural_pressure": "std_msgs/msg/Float64",
    "/flow": "std_msgs/msg/Float64",
    "/volume": "std_msgs/msg/Float64",
    "/state": "preterm_lung_msgs/msg/RespiratoryState",
    "/breath": "preterm_lung_msgs/msg/BreathMetrics",
    "/clock": "rosgraph_msgs/msg/Clock",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/cpap_pressure": "std_msgs/msg/Float64",
    "/larynx_resistance": "std_msgs/msg/Float64",
}
COMMAND_TOPICS = ("/cpap_pressure", "/larynx_resistance")


class Live:
    """The running patient of this module plus the client's subscriptions."""

    def __init__(self, proc: subprocess.Popen, client: RosClient, log: Path) -> None:
        self.proc = proc
        self.client = client
        self.log = log
        self.state = client.subscribe("state", RespiratoryState, _qos.STREAM_QOS)
        self.breath = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
        self.volume = client.subscribe("volume", Float64, _qos.STREAM_QOS)
        self.clock = client.subscribe("/clock", Clock, _qos.CLOCK_QOS)
        self.diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)

    def wait(self, predicate: Any, what: str, timeout: float = 30.0) -> None:
        self.client.wait_for(predicate, timeout, what, self.proc)

    def next_diag(self, predicate: Any = None, timeout: float = 10.0) -> Any:
        """The next diagnostics message (satisfying ``predicate``)."""
        start = len(self.diag)

        def ok() -> bool:
            return any(predicate is None or predicate(m) for m in self.diag.msgs[start:])

        self.wait(ok, "diagnostics", timeout)
        return next(m for m in self.diag.msgs[start:] if predicate is None or predicate(m))

    def set_params(self, **values: Any) -> list[Any]:
        """Call the patient's set_parameters service; return the results."""
        assert self.proc.poll() is None
        return self.client.set_params("/patient", **values)


@pytest.fixture(scope="module")
def live(ros_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory) -> Iterator[Live]:
    log = tmp_path_factory.mktemp("patient") / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", ["--params-file", str(HIGH_CW),
                                               "-p", "real_time_factor:=1.0"], log=log)
        client = RosClient("patient_test_client")
        try:
            lv = Live(proc, client, log)
            lv.wait(lambda: len(lv.breath) >= 2, "two breaths", START_TIMEOUT)
            yield lv
        finally:
            client.close()
            if proc.poll() is None:
                print(log.read_text()[-3000:])


# ------------------------------------------------------------------ layout
def test_executable_resolves_like_ros2_run(ros_env: dict[str, str]) -> None:
    exe = executable("patient_node", ros_env)
    assert exe == PREFIX / "lib" / "preterm_lung_sim" / "patient_node"
    assert exe.parent.parent.parent == WS_INSTALL / "preterm_lung_sim"
    assert (PREFIX / "share/ament_index/resource_index/packages/preterm_lung_sim").is_file()
    assert executable("cpap_controller_node", ros_env).is_file()
    shebang = exe.read_text().splitlines()[0]
    assert shebang.startswith("#!") and "python" in shebang


# -------------------------------------------------------------- interfaces
def test_topics_types_and_qos(live: Live) -> None:
    live.client.publish_float("larynx_resistance", 20.0)  # makes the command topics visible
    live.client.publish_float("cpap_pressure", 0.0)

    node = live.client.node

    def endpoints(topic: str) -> list[Any]:
        infos = (node.get_subscriptions_info_by_topic(topic) if topic in COMMAND_TOPICS
                 else node.get_publishers_info_by_topic(topic))
        return [i for i in infos if i.node_name == "patient"]

    def all_seen() -> bool:  # the patient's own endpoints (the client has some too)
        services = dict(node.get_service_names_and_types())
        return all(endpoints(t) for t in EXPECTED_TOPICS) and {"/reset", "/pause"} <= set(
            services)

    live.wait(all_seen, "all patient endpoints in the graph")
    types = live.client.topic_types()
    for topic, msgtype in EXPECTED_TOPICS.items():
        assert types[topic] == [msgtype], topic
    # every endpoint's QoS is the contract's (interface/contract.py)
    for spec in contract.TOPICS:
        if spec.name in ("breath_waveform",) or spec.direction == "device":
            continue
        topic = spec.recorded_name
        infos = (node.get_subscriptions_info_by_topic(topic) if spec.direction == "in"
                 else node.get_publishers_info_by_topic(topic))
        mine = [i for i in infos if i.node_name == "patient"]
        assert mine, topic
        expected = {(q.reliability, q.durability) for q in
                    ((spec.qos, contract.COMMAND_VOLATILE_QOS) if spec.qos is contract.COMMAND_QOS
                     else (spec.qos,))}
        seen = {(i.qos_profile.reliability.name.lower(), i.qos_profile.durability.name.lower())
                for i in mine}
        assert seen == expected, topic
    services = dict(node.get_service_names_and_types())
    for service in contract.SERVICES:  # the contract's table is what the node offers
        assert services["/" + service.name] == [service.srv_type], service


def test_rate_100hz_sim_and_wall(live: Live) -> None:
    live.state.clear()
    live.clock.clear()
    live.wait(lambda: len(live.state) >= 201, "2 s of state samples")
    stamps = [stamp_s(m) for m in live.state.msgs[:201]]
    periods = [b - a for a, b in zip(stamps, stamps[1:], strict=False)]
    assert all(abs(p - 0.01) < 1e-6 for p in periods), (min(periods), max(periods))
    wall = live.state.wall[200] - live.state.wall[0]
    assert 1.8 < wall < 2.2, f"200 periods at real_time_factor 1 took {wall:.3f} s wall"
    clocks = [stamp_s(m) for m in live.clock.msgs]
    assert clocks and all(b > a for a, b in zip(clocks, clocks[1:], strict=False))
    assert abs(clocks[-1] - stamps[-1]) < 0.5


def test_units_sanity(live: Live) -> None:
    live.state.clear()
    live.volume.clear()
    n_breath = len(live.breath)
    live.wait(lambda: len(live.state) >= 300 and len(live.breath) >= n_breath + 2,
              "3 s of samples and two more breaths")
    s = live.state.msgs
    vol = [m.volume_ml for m in s]
    # a ~1 kg preterm infant: lung volume tens of ml, tidal volume a few ml
    assert 10.0 < min(vol) < max(vol) < 63.0
    assert 2.0 < max(vol) - min(vol) < 15.0
    assert all(m.p_ao_cmh2o == 0.0 for m in s)  # no CPAP given yet
    assert all(-15.0 < m.p_pl_cmh2o < 5.0 for m in s)
    assert all(-5.0 < m.p_a_cmh2o < 5.0 for m in s)
    assert all(m.p_mus_cmh2o <= 1e-9 for m in s)
    flows = [m.flow_ml_s for m in s]
    assert min(flows) < -5.0 and max(flows) > 5.0 and max(map(abs, flows)) < 500.0
    assert all(0.0 < m.f_rec <= 1.0 for m in s)
    for m in s:
        assert math.isclose(m.volume_ml, m.v_a_ml + m.v_c_ml, rel_tol=1e-9, abs_tol=1e-9)
        assert math.isclose(m.p_ldyn_cmh2o, m.p_a_cmh2o - m.p_pl_cmh2o, abs_tol=1e-6)
    # the Float64 stream carries the same numbers as state.volume_ml
    assert set(round(v.data, 9) for v in live.volume.msgs) & set(round(v, 9) for v in vol)
    b = live.breath.last
    assert 2.0 < b.tidal_volume_ml < 15.0 and 10.0 < b.eelv_ml < 63.0
    assert 20.0 < b.rate_br_min < 120.0 and b.p_ao_cmh2o == 0.0
    assert b.larynx_resistance_cmh2o_s_l == pytest.approx(20.0)
    assert math.isclose(b.minute_ventilation_ml_min, b.tidal_volume_ml * b.rate_br_min,
                        rel_tol=0.05)
    d = live.next_diag()
    assert d.status[0].level == DiagnosticStatus.OK
    # several beds are told apart by the node's fully qualified name (issue 8.4)
    assert d.status[0].hardware_id == "virtual_preterm_patient:/patient"
    assert d.status[0].name == "/patient: simulation"


@pytest.mark.parametrize("topic,value", [
    ("cpap_pressure", math.nan), ("cpap_pressure", math.inf), ("cpap_pressure", -2.0),
    ("cpap_pressure", 1e6), ("larynx_resistance", math.nan), ("larynx_resistance", -20.0),
    ("larynx_resistance", 0.0), ("larynx_resistance", 1e9),
])
def test_bad_command_rejected_node_alive(live: Live, topic: str, value: float) -> None:
    before = len(live.diag)
    live.client.publish_float(topic, value)

    def warned(m: Any) -> bool:
        return m.status[0].level == DiagnosticStatus.WARN and topic in m.status[0].message

    d = live.next_diag(warned)
    assert "rejected" in d.status[0].message
    assert len(live.diag) > before
    values = diag_values(d)
    assert values["cpap_pressure_cmh2o"] == "0"
    assert values["larynx_resistance_cmh2o_s_l"] == "20"
    n = len(live.state)
    live.wait(lambda: len(live.state) > n + 10, "state samples after the bad command")
    assert live.proc.poll() is None
    assert live.state.last.p_ao_cmh2o == 0.0


def test_rejected_commands_logged_throttled(live: Live) -> None:
    rejected0 = int(diag_values(live.next_diag())["commands_rejected"])
    log0 = len(live.log.read_text())
    for _ in range(20):
        live.client.publish_float("cpap_pressure", math.nan)
        live.client.spin_for(0.01)
    d = live.next_diag(lambda m: int(diag_values(m)["commands_rejected"]) >= rejected0 + 10,
                       timeout=15)
    assert d.status[0].level == DiagnosticStatus.WARN
    live.client.publish_float("cpap_pressure", 0.0)  # back to a valid latched value
    text = live.log.read_text()
    assert "rejected cpap_pressure command: cpap_pressure = nan" in text
    # >= 10 rejections within ~0.3 s, at most 2 warnings (2 s throttle)
    assert text[log0:].count("rejected") <= 2


def test_runtime_parameter_validation(live: Live) -> None:
    results = live.set_params(real_time_factor=-1.0)
    assert not results[0].successful and "real_time_factor" in results[0].reason
    results = live.set_params(**{"chest_wall.d_w_cmh2o": -0.5})
    assert not results[0].successful
    assert "chest_wall.d_w_cmh2o" in results[0].reason and "range" in results[0].reason
    results = live.set_params(**{"lung.beta": 1e3})  # relation beta < gamma
    assert not results[0].successful and "lung.beta" in results[0].reason
    results = live.set_params(record_path="/tmp/x")
    assert not results[0].successful
    results = live.set_params(**{"breathing.rate_mode": "sometimes"})
    assert not results[0].successful and "rate_mode" in results[0].reason
    results = live.set_params(real_time_factor=1)  # an integer is fine
    assert results[0].successful, results[0].reason
    assert live.proc.poll() is None
    n = len(live.state)
    live.wait(lambda: len(live.state) > n + 10, "state samples after parameter calls")


def test_pause_and_resume(live: Live) -> None:
    resp = live.client.pause(True, live.proc)
    assert resp.message.startswith("paused")
    t_pause = float(resp.message.split("sim_time_s=")[1].split()[0])
    d1 = live.next_diag(lambda m: diag_values(m)["paused"] == "True")
    d2 = live.next_diag()
    assert diag_values(d1)["sim_time_s"] == diag_values(d2)["sim_time_s"]
    assert float(diag_values(d2)["sim_time_s"]) == pytest.approx(t_pause, abs=1e-6)
    assert stamp_s(live.state.last) <= t_pause + 1e-6
    live.state.clear()
    resp = live.client.pause(False, live.proc)
    assert resp.message.startswith("running")
    live.wait(lambda: len(live.state) >= 50, "samples after resume")
    first = stamp_s(live.state.msgs[0])
    assert first == pytest.approx(t_pause + 0.01, abs=1e-6)  # no gap, no repeat
    wall = live.state.wall[49] - live.state.wall[0]
    assert 0.4 < wall < 0.6  # back at real time, no burst to "catch up"


def test_reset(live: Live) -> None:
    live.wait(lambda: live.breath.last.breath_index >= 3, "breath 3")
    t_before = stamp_s(live.state.last)
    resp = live.client.call(Trigger, "reset", Trigger.Request(), proc=live.proc)
    assert resp.success, resp.message
    live.state.clear()
    n = len(live.breath)
    live.wait(lambda: len(live.breath) > n + 1, "two breaths after reset")
    after = live.breath.msgs[n:]
    assert after[0].breath_index == 0 and after[0].start_time_s == pytest.approx(0.0)
    assert after[1].breath_index == 1
    assert stamp_s(after[0]) > t_before  # published time keeps increasing
    idx = [m.breath_index for m in live.state.msgs]
    assert idx[0] in (0, 1) and min(idx) == 0


def test_sigterm_exits_cleanly(live: Live) -> None:
    live.proc.send_signal(signal.SIGTERM)
    assert live.proc.wait(timeout=15) == 0
    assert "stopping at t =" in live.log.read_text()


# ------------------------------------------------------- start-up failures
@pytest.mark.parametrize("params,name", [
    ({"chest_wall.d_w_cmh2o": -1.0}, "chest_wall.d_w_cmh2o"),
    ({"lung.no_such_thing": 1.0}, "lung.no_such_thing"),
    ({"breathing.rate_mode": "fast"}, "breathing.rate_mode"),
    ({"real_time_factor": -3.0}, "real_time_factor"),
    ({"volumes.rv_ml": 70.0}, "volumes.rv_ml"),
])
def test_bad_params_file_exits_naming_parameter(ros_env: dict[str, str], tmp_path: Path,
                                                params: dict[str, Any], name: str) -> None:
    path = write_params(tmp_path / "bad.yaml", params)
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start([str(executable("patient_node", ros_env)), "--ros-args",
                         "--params-file", str(path)],
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert name in err and "invalid parameter" in err, err


@pytest.mark.parametrize("exe,args,expect", [
    ("patient_node", ["--params-file", "@BROKEN@"], "params file"),
    ("cpap_controller_node", ["-p", "trigger_frec:=1.5"], "trigger_frec"),
    ("cpap_controller_node", ["-p", "cpap_pressure_cmh2o:=-5.0"], "cpap_pressure_cmh2o"),
])
def test_bad_start_arguments_exit_2(ros_env: dict[str, str], tmp_path: Path, exe: str,
                                    args: list[str], expect: str) -> None:
    broken = tmp_path / "broken.yaml"
    broken.write_text("foo: [\n")
    args = [str(broken) if a == "@BROKEN@" else a for a in args]
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start([str(executable(exe, ros_env)), "--ros-args", *args],
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 2, (out, err)
    assert expect in err and "Traceback" not in err, err


def test_sigint_finalises_recording(ros_env: dict[str, str], tmp_path: Path) -> None:
    from preterm_lung_sim.recording.bag_reader import open_bag

    bag_dir = tmp_path / "rec"
    log = tmp_path / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        # Own namespace: the module's `live` client still holds latched commands
        # (transient local) on the default-namespace command topics.
        proc = start_node(pg, "patient_node", [
            "-r", "__ns:=/rec", "--params-file", str(HIGH_CW), "-p", "real_time_factor:=20.0",
            "-p", f"record_path:={bag_dir}"], log=log)
        client = RosClient("record_test_client", namespace="/rec")
        try:
            breath = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            client.wait_for(lambda: len(breath) >= 3, START_TIMEOUT, "three breaths", proc)
            client.publish_float("cpap_pressure", 4.0)
            client.wait_for(lambda: breath.last.p_ao_cmh2o == 4.0, 30, "CPAP in breath", proc)
        finally:
            client.close()
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0, log.read_text()[-2000:]
        assert time.monotonic() - t0 < 10
    assert (bag_dir / "metadata.yaml").is_file()
    bag = open_bag(bag_dir)
    assert not bag.truncated
    topics = bag.topics
    for topic in ("/rec/state", "/rec/breath", "/rec/volume", "/rec/clock", "/diagnostics",
                  "/rec/cpap_pressure"):
        assert topic in topics, topics
    cpap = [(t, m.data) for _, t, m in bag.messages(["/rec/cpap_pressure"])]
    assert cpap and [v for _, v in cpap] == [4.0]
    states = [m for _, _, m in bag.messages(["/rec/state"])]
    assert len(states) > 300
    assert any(m.p_ao_cmh2o == 4.0 for m in states) and states[0].p_ao_cmh2o == 0.0


def test_namespaced_patient_and_larynx_command(ros_env: dict[str, str], tmp_path: Path) -> None:
    """Relative names: a patient in /bed1 uses /bed1/... topics, its clock is /bed1/clock."""
    log = tmp_path / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", [
            "-r", "__ns:=/bed1", "--params-file", str(HIGH_CW),
            "-p", "real_time_factor:=20.0"], log=log)
        client = RosClient("ns_test_client")
        try:
            breath = client.subscribe("/bed1/breath", BreathMetrics, _qos.BREATH_QOS)
            client.wait_for(lambda: len(breath) >= 2, START_TIMEOUT, "/bed1/breath", proc)
            client.publish_float("/bed1/larynx_resistance", 200.0)
            client.publish_float("/bed1/cpap_pressure", 3.0)

            node = client.node

            def patient_ns(topic: str) -> list[str]:
                return [i.node_namespace for i in node.get_publishers_info_by_topic(topic)
                        if i.node_name == "patient"]

            def seen() -> bool:
                services = dict(node.get_service_names_and_types())
                return (all(patient_ns(t) == ["/bed1"] for t in (
                    "/bed1/state", "/bed1/breath", "/bed1/clock", "/diagnostics"))
                    and {"/bed1/reset", "/bed1/pause"} <= set(services)
                    and "/bed1" in [i.node_namespace for i in
                                    node.get_subscriptions_info_by_topic(
                                        "/bed1/larynx_resistance")])

            client.wait_for(seen, 30, "namespaced endpoints", proc)
            for topic in ("/state", "/breath", "/clock"):  # (other clients may subscribe here)
                assert not [i for i in node.get_publishers_info_by_topic(topic)
                            if i.node_namespace == "/bed1"], topic

            def braked() -> bool:
                b = breath.last
                return b.larynx_resistance_cmh2o_s_l == 200.0 and b.p_ao_cmh2o == 3.0

            client.wait_for(braked, 30, "larynx 200 and CPAP 3 in /bed1/breath", proc)
            n0 = len(breath)
            client.wait_for(lambda: len(breath) >= n0 + 5, 30, "5 more breaths", proc)
        finally:
            client.close()
    before = [b for b in breath.msgs if b.larynx_resistance_cmh2o_s_l == 20.0]
    assert before and breath.last.eelv_ml > before[-1].eelv_ml + 1.0  # braking + CPAP keep volume
