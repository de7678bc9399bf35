"""The lockstep decision period N (``decision_every_breaths``, issue 16) and the executor
helpers of both lockstep ends: the patient holds only after every N-th breath, the
controllers decide and acknowledge only those breaths, the in-process loop calls the
controller on the same breaths (no DDS: the nodes are built in process)."""

from __future__ import annotations

from typing import Any

import pytest
from test_paced import FakeClock, ListSink, runner

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.model.params import ParameterError


def test_the_one_spec_bounds_the_period() -> None:
    spec = c.DECISION_EVERY_BREATHS
    assert c.PATIENT_PARAM_BY_NAME[spec.name] is spec and spec.default == 1
    assert spec.check(4) == 4 and spec.check(4.0) == 4
    for bad, why in ((0, r"outside the allowed range \[1, 1000\]"),
                     (1001, "outside the allowed range"), (2.5, "not an integer"),
                     ("4", "not a number"), (True, "not a number")):
        with pytest.raises(ParameterError, match=why):
            spec.check(bad)


@pytest.mark.parametrize("every", [1, 3])
def test_patient_holds_only_after_each_nth_breath(every: int) -> None:
    clock = FakeClock()
    r = runner("high_cw", ListSink(peers=1), clock=clock, publish_mode="breaths",
               breath_sync=True, breath_sync_timeout_s=2.0, decision_every_breaths=every)
    held_at = []
    for _ in range(4 * every + 8):
        before = r.patient.breath_index
        r.run_once()
        if r.patient.breath_index == before:  # held: ack the breath it waits for
            held_at.append(before - 1)
            r.ack(before - 1)
    assert held_at == [k for k in range(r.patient.breath_index) if k % every == every - 1][
        :len(held_at)]
    assert len(held_at) >= 4
    assert not any("no breath_ack" in m for _, m in r.sink.logs)  # type: ignore[attr-defined]


def test_patient_decision_breath_of_a_step_with_several_breaths() -> None:
    import numpy as np

    r = runner("high_cw", ListSink(peers=1), decision_every_breaths=4)
    rows = np.zeros((5, 3))
    rows[:, 0] = [5, 6, 7, 8, 9]
    assert r._decision_breath(rows) == 7
    assert r._decision_breath(rows[:2]) is None


# ------------------------------------------------------------------ the controllers
@pytest.fixture
def rclpy_context(ros_env: dict[str, str]) -> Any:
    rclpy = pytest.importorskip("rclpy")
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    try:
        yield ctx
    finally:
        ctx.try_shutdown()


def _breath(index: int, f_rec_ei: float) -> Any:
    from preterm_lung_msgs.msg import BreathMetrics

    return BreathMetrics(breath_index=index, f_rec_ei=f_rec_ei)


@pytest.mark.parametrize("every", [1, 4])
def test_controllers_decide_and_ack_only_decision_breaths(rclpy_context: Any,
                                                          every: int) -> None:
    from rclpy.parameter import Parameter

    from preterm_lung_sim.nodes.cpap_controller_node import CpapController
    from preterm_lung_sim.nodes.reference_controllers import PolicyController

    over = [Parameter("decision_every_breaths", value=every)]
    nodes = [PolicyController("threshold", context=rclpy_context, parameter_overrides=over),
             CpapController(context=rclpy_context, parameter_overrides=over)]
    try:
        for node in nodes:
            acks: list[int] = []
            cpap: list[float] = []
            ack_pub = getattr(node, "ack_pub", None) or node.ack
            ack_pub.publish = lambda m, acks=acks: acks.append(m.data)  # type: ignore[method-assign]
            cmd_pub = getattr(node, "cpap_pub", None) or node.pub
            cmd_pub.publish = lambda m, cpap=cpap: cpap.append(m.data)  # type: ignore[method-assign]
            assert node.get_parameter("decision_every_breaths").value == every
            for i in range(12):  # F_rec,EI below the 0.9 trigger from breath 5 on
                (node._on_breath_msg if hasattr(node, "_on_breath_msg")
                 else node._on_breath)(_breath(i, 0.95 if i < 5 else 0.85))
            assert acks == [i for i in range(12) if i % every == every - 1]
            assert cpap == [5.0]  # at breath 5 (every 1) or 7 (every 4): the first decision
    finally:
        for node in nodes:
            node.destroy_node()


def test_controller_refuses_a_bad_period(rclpy_context: Any) -> None:
    from rclpy.parameter import Parameter

    from preterm_lung_sim.nodes.reference_controllers import PolicyController

    with pytest.raises(ParameterError, match="decision_every_breaths.*outside"):
        PolicyController("none", context=rclpy_context,
                         parameter_overrides=[Parameter("decision_every_breaths", value=0)])


def test_message_info_callback_under_both_executors(rclpy_context: Any) -> None:
    """The patient's command callbacks take the message info; Jazzy's EventsExecutor calls
    such a callback with one (msg, info) tuple, the SingleThreadedExecutor with two."""
    import time

    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import Float64

    from preterm_lung_sim.nodes._startup import make_executor, with_message_info

    for executor in (make_executor(context=rclpy_context),
                     SingleThreadedExecutor(context=rclpy_context)):
        import rclpy

        node = rclpy.create_node("info_test", context=rclpy_context,
                                 start_parameter_services=False, enable_rosout=False)
        got: list[tuple[float, int]] = []
        node.create_subscription(Float64, "x", with_message_info(
            lambda m, i, got=got: got.append((m.data, i["source_timestamp"]))), 10)
        pub = node.create_publisher(Float64, "x", 10)
        executor.add_node(node)
        try:
            end = time.monotonic() + 10.0
            while len(got) < 3 and time.monotonic() < end:
                pub.publish(Float64(data=float(len(got))))
                executor.spin_once(timeout_sec=0.05)
            assert len(got) >= 3 and all(ts > 0 for _, ts in got), type(executor).__name__
        finally:
            executor.remove_node(node)
            node.destroy_node()


# ------------------------------------------------------------------ the in-process loop
class _Recorder:
    """CPAP 5 the first time it sees F_rec,EI < 0.9 (device: breath 101 or later); records
    the breaths it was called on."""

    def __init__(self) -> None:
        self.seen: list[int] = []

    def reset(self, context: Any) -> None:
        self.seen, self.on = [], False

    def decide(self, obs: Any) -> Any:
        self.seen.append(obs["breath_index"])
        due = obs["f_rec_ei"] < 0.9 if "f_rec_ei" in obs else obs["breath_index"] >= 101
        if not self.on and due:
            self.on = True
            return 5.0
        return None


@pytest.mark.parametrize("observation", ["truth", "device"])
def test_run_policy_decides_on_the_same_breaths(observation: str) -> None:
    from preterm_lung_sim.control.loop import run_policy
    from preterm_lung_sim.interface.scenario import load_scenario

    scen = load_scenario("high_cw")
    runs = {n: (_Recorder(), n) for n in (1, 4)}
    horizon_s = 1500.0 if observation == "truth" else 400.0  # (device: 100 Hz samples)
    out = {n: run_policy(ctl, scen, observation, horizon_s=horizon_s, decision_every_breaths=n)
           for n, (ctl, _) in runs.items()}
    for n, (ctl, _) in runs.items():
        assert ctl.seen == [k for k in range(len(out[1].breaths)) if k % n == n - 1][
            :len(ctl.seen)] and len(ctl.seen) >= 300 // n
    on1, on4 = out[1].cpap_commands[0][0], out[4].cpap_commands[0][0]
    assert on1 <= on4 < on1 + 4 * 1.5  # the same trigger, up to N - 1 breaths later
    if observation == "device":  # the device measured every breath either way
        assert out[4].device_truth.keys() == out[1].device_truth.keys()
    with pytest.raises(ParameterError, match="decision_every_breaths"):
        run_policy(_Recorder(), scen, decision_every_breaths=0)


def test_reference_controller_takes_its_parameters(rclpy_context: Any) -> None:
    """Declared, then read: the given values reach the policy; a bad one is one line."""
    from rclpy.parameter import Parameter

    from preterm_lung_sim.control.protocol import PolicyParameterError
    from preterm_lung_sim.nodes.reference_controllers import PolicyController

    over = [Parameter("trigger_frec", value=0.95), Parameter("cpap_pressure_cmh2o", value=6)]
    node = PolicyController("threshold", context=rclpy_context, parameter_overrides=over)
    try:
        assert node.policy.params == {"trigger_frec": 0.95, "cpap_pressure_cmh2o": 6.0}
        assert node.get_parameter("trigger_frec").value == 0.95
    finally:
        node.destroy_node()
    with pytest.raises(PolicyParameterError, match=r"^parameter 'cpap_pressure_cmh2o' = 31"):
        PolicyController("fixed", context=rclpy_context,
                         parameter_overrides=[Parameter("cpap_pressure_cmh2o", value=31.0)])
