"""A base class for Python CPAP controllers that acknowledges breaths automatically.

Subclass :class:`LockstepController`, override :meth:`on_breath` and call
:meth:`publish_cpap` (or :meth:`publish_larynx_resistance`) from it::

    class MyController(LockstepController):
        def on_breath(self, msg: BreathMetrics) -> None:
            if msg.f_rec_ei < 0.95:
                self.publish_cpap(5.0)

    def main(args=None):
        return run_controller(lambda: MyController("my_controller"), args, "my_controller")

After every ``breath`` message the helper publishes ``breath_ack`` (the breath
index) -- *after* your callback, so any command you sent for that breath
reaches a patient started with ``breath_sync:=true`` before it integrates on.
The loop is then closed at the breath boundary whatever the wall-clock
latency: a trial is reproducible to the bit.  The ack is sent even if your
callback raises (the exception is logged).

Decision period: with ``-p decision_every_breaths:=N`` (the contract's
``DECISION_EVERY_BREATHS``, default 1, in [1, 1000]; start the patient with the
same N) ``on_breath`` and the ack happen only for the breaths with
``breath_index % N == N - 1``; the patient runs the breaths in between without
waiting, so a round trip is paid once per N breaths (docs/trials.md, "ROS arms").

Interfaces (relative names, so ``-r __ns:=/bed1`` works): subscribes
``breath`` (preterm_lung_msgs/BreathMetrics, the patient's profile: reliable,
volatile, depth 100: the contract's ``BREATH_QOS``); publishes ``cpap_pressure`` and
``larynx_resistance`` (std_msgs/Float64, reliable + transient_local depth 1:
latched, accepted by every version of the patient) and ``breath_ack``
(std_msgs/UInt32, reliable, volatile).  The ack publisher is created last:
once it is visible in the graph the node is fully set up (the trial's
readiness check).  ``use_sim_time`` is rclpy's (default false, as every ROS node: no
callback here reads the node's clock); the trial, the launch files and the demo set it
true.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable
from typing import Any

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_msgs.msg import Float64, UInt32

from preterm_lung_msgs.msg import BreathMetrics
from preterm_lung_sim.interface import contract
from preterm_lung_sim.interface.contract import is_decision_breath

from . import _qos
from ._startup import create_node, declare_given, init_rclpy, make_executor, settle


class LockstepController(Node):
    """A controller node: ``on_breath`` per completed breath, then ``breath_ack``."""

    def __init__(self, node_name: str, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.decision_every_breaths = declare_decision_period(self)
        self.breaths_seen = 0
        self.commands_sent = 0
        self.cpap_pub = self.create_publisher(Float64, "cpap_pressure", _qos.COMMAND_QOS)
        self.larynx_pub = self.create_publisher(Float64, "larynx_resistance", _qos.COMMAND_QOS)
        msg_type, topic = self.observation_topic()
        self.create_subscription(msg_type, topic, self._on_breath_msg, _qos.BREATH_QOS)
        self.ack_pub = self.create_publisher(UInt32, "breath_ack", _qos.ACK_QOS)

    # --------------------------------------------------------------- for users
    def observation_topic(self) -> tuple[type[Any], str]:
        """Override: what to read per breath (default ``breath``; the policy node's device
        mode reads ``device_breath``, whose messages also carry ``breath_index``)."""
        return BreathMetrics, "breath"

    def on_breath(self, msg: BreathMetrics) -> None:
        """Override: decide on one completed breath (publish commands from here)."""

    def publish_cpap(self, cmh2o: float) -> None:
        """Command the airway-opening pressure (cmH2O; the patient accepts [0, 30])."""
        self.cpap_pub.publish(Float64(data=float(cmh2o)))
        self.commands_sent += 1

    def publish_larynx_resistance(self, cmh2o_s_l: float) -> None:
        """Command the expiratory upper-airway resistance R_u,m (cmH2O s/L, [1, 5000])."""
        self.larynx_pub.publish(Float64(data=float(cmh2o_s_l)))
        self.commands_sent += 1

    # ---------------------------------------------------------------- internal
    def _on_breath_msg(self, msg: BreathMetrics) -> None:
        self.breaths_seen += 1
        if not is_decision_breath(msg.breath_index, self.decision_every_breaths):
            return  # the patient does not wait for this one
        try:
            self.on_breath(msg)
        except Exception as exc:  # noqa: BLE001 - a user callback must not stop the acks
            self.get_logger().error(f"on_breath failed at breath {msg.breath_index}: {exc!r}")
        finally:
            self.ack_pub.publish(UInt32(data=msg.breath_index))


def declare_decision_period(node: Node) -> int:
    """Declare (or read) ``decision_every_breaths`` (the contract's one spec; read only).

    ParameterError (one line, exit 2 at start) for a value outside [1, 1000]."""
    spec = contract.DECISION_EVERY_BREATHS
    if node.has_parameter(spec.name):  # the patient declares its overrides automatically
        value = node.get_parameter(spec.name).value
    else:
        value = declare_given(node, spec.name, spec.default, spec.description, spec.allowed())
    return int(spec.check(value))


def run_controller(factory: Callable[[], Node], args: list[str] | None, tag: str,
                   user_errors: tuple[type[BaseException], ...] = (ValueError,)) -> int:
    """Init rclpy, build the node, spin until SIGINT/SIGTERM; exit code (2 = bad input)."""
    if not init_rclpy(args, tag):
        return 2
    node: Node | None = None
    executor: Any = None
    stop = threading.Event()
    try:
        node = create_node(factory, tag, extra=user_errors)
        if node is None:
            return 2
        settle()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        executor = make_executor()
        executor.add_node(node)
        while not stop.is_set() and rclpy.ok():
            try:
                executor.spin_once(timeout_sec=0.1)
            except ExternalShutdownException:
                break
        return 0
    finally:
        if node is not None:
            if executor is not None:
                executor.remove_node(node)  # before destroying it (EventsExecutor callbacks)
            node.destroy_node()
        rclpy.try_shutdown()
