"""``cpap_controller`` node: the example CPAP controller and reference client.

Subscribes to ``breath`` (BreathMetrics) and, the first time the recruited
fraction at end-inspiration ``f_rec_ei`` falls below ``trigger_frec``,
publishes ``cpap_pressure`` = ``cpap_pressure_cmh2o`` (std_msgs/Float64, cmH2O) once.
The command is latched (reliable, transient_local, depth 1: the patient's
command QoS), so a patient that starts or restarts later still gets it.  This
is the paper's Table 5 intervention (simulations 9-14: 5 cmH2O CPAP once
F_rec,EI < 0.9 / 0.95 / 0.97).

Parameters (:data:`..interface.contract.CONTROLLER_PARAMETERS`): ``trigger_frec``
(default 0.9, in (0, 1]), ``cpap_pressure_cmh2o`` (default 5.0, in [0, 30]),
``decision_every_breaths`` (:data:`..interface.contract.DECISION_EVERY_BREATHS`:
decide and acknowledge only every N-th breath, as the patient's same parameter);
``use_sim_time`` is rclpy's (default false, as every ROS node; the launch
files and ``preterm-lung trial`` set it true so log stamps are simulated time).
Invalid values stop the node at start (exit code 2) and are rejected at run
time.  After handling each breath (and after publishing CPAP, if this breath
triggered it) the node publishes ``breath_ack`` (std_msgs/UInt32, the breath
index), which a patient started with ``breath_sync:=true`` waits for, so the
loop is closed at the breath boundary whatever the wall-clock latency.  A
``breath`` message with ``failed`` set is logged once.
"""

from __future__ import annotations

from . import _interrupt  # noqa: F401  (first: Ctrl-C during the imports below exits quietly)

# isort: split
import sys
from typing import Any

from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64, UInt32

from preterm_lung_msgs.msg import BreathMetrics
from preterm_lung_sim.interface import contract
from preterm_lung_sim.interface.contract import is_decision_breath
from preterm_lung_sim.model.params import ParameterError

from . import _qos
from ._startup import declare_given
from .lockstep import declare_decision_period, run_controller

SPECS = {spec.name: spec for spec in contract.CONTROLLER_PARAMETERS}


class CpapController(Node):
    """Apply CPAP once F_rec at end-inspiration drops below the trigger."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(contract.CONTROLLER_NODE_NAME, **kwargs)
        # overrides are applied by rclpy, then checked here
        values = {n: s.check(declare_given(self, n, s.default, s.description, s.allowed(),
                                           read_only=False)) for n, s in SPECS.items()}
        self.trigger_frec = values["trigger_frec"]
        self.cpap_pressure_cmh2o = values["cpap_pressure_cmh2o"]
        self.decision_every_breaths = declare_decision_period(self)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.triggered_at: float | None = None
        self.failure_logged = False
        self.breaths = 0
        self.pub = self.create_publisher(Float64, "cpap_pressure", _qos.COMMAND_QOS)
        self.ack = self.create_publisher(UInt32, "breath_ack", _qos.ACK_QOS)
        self.create_subscription(BreathMetrics, "breath", self._on_breath, _qos.BREATH_QOS)
        self.get_logger().info(
            f"waiting for F_rec,EI < {self.trigger_frec:g} on {self.resolve_topic_name('breath')}"
            f" to apply {self.cpap_pressure_cmh2o:g} cmH2O on {self.pub.topic_name} "
            f"(use_sim_time {self.get_parameter('use_sim_time').value})")

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        values: dict[str, float] = {}
        try:
            for prm in params:
                if prm.name in SPECS:
                    values[prm.name] = SPECS[prm.name].check(prm.value)
        except ParameterError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.trigger_frec = values.get("trigger_frec", self.trigger_frec)
        self.cpap_pressure_cmh2o = values.get("cpap_pressure_cmh2o", self.cpap_pressure_cmh2o)
        return SetParametersResult(successful=True)

    def _on_breath(self, msg: BreathMetrics) -> None:
        if not is_decision_breath(msg.breath_index, self.decision_every_breaths):
            return  # decision period N > 1: the patient does not wait for this one
        try:
            self._decide(msg)
        finally:
            # after any command: a patient in lockstep (breath_sync) goes on now
            self.ack.publish(UInt32(data=msg.breath_index))

    def _decide(self, msg: BreathMetrics) -> None:
        self.breaths += 1
        if msg.failed and not self.failure_logged:
            self.failure_logged = True
            self.get_logger().warning(
                f"patient failure reported at breath {msg.breath_index} "
                f"(t = {msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9:.1f} s)")
        if self.triggered_at is not None or not msg.f_rec_ei < self.trigger_frec:
            return
        self.pub.publish(Float64(data=self.cpap_pressure_cmh2o))
        t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        self.triggered_at = t
        self.get_logger().info(
            f"F_rec,EI = {msg.f_rec_ei:.4f} < {self.trigger_frec:g} at breath "
            f"{msg.breath_index} (t = {t:.2f} s = {t / 3600:.4f} h): applying CPAP "
            f"{self.cpap_pressure_cmh2o:g} cmH2O")


def main(args: list[str] | None = None) -> int:
    """Entry point ``cpap_controller_node``: init, spin, clean shutdown (exit 2 = bad input)."""
    return run_controller(CpapController, args, "cpap_controller", ())


if __name__ == "__main__":
    sys.exit(main())
