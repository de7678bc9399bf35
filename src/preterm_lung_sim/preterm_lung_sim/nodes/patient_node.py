"""``patient`` node: the virtual preterm infant as a ROS 2 node (the rclpy adapter).

What the patient does over time (pacing, lockstep, commands, events, reset,
pause, diagnostics) is :class:`~preterm_lung_sim.runner.paced.PatientRunner`;
its topics, QoS and parameters are :mod:`preterm_lung_sim.interface.contract`
(docs/ros.md lists them).  This module only declares parameters
(on-set validates, post-set applies), owns the publishers, subscriptions
and services, records what it publishes, and runs the executor in a thread
while the main thread runs the simulation loop.
"""

from __future__ import annotations

from . import _interrupt  # noqa: F401  (first: Ctrl-C during the imports below exits quietly)

# isort: split
import dataclasses
import math
import os
import signal
import sys
import threading
import time
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy, qos_policy_name_from_kind
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, UInt32
from std_srvs.srv import SetBool, Trigger

from preterm_lung_msgs.msg import BreathMetrics, BreathWaveform, RespiratoryState
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.recording.bag_writer import RecordingError
from preterm_lung_sim.recording.node_recorder import NodeRecorder
from preterm_lung_sim.runner.paced import OK, WARN, DiagnosticReport, PatientRunner

from . import _messages as m
from . import _qos
from ._parameters import NodeParameters
from ._startup import (
    create_node,
    init_rclpy,
    make_executor,
    parameter_file_warnings,
    scenario_label,
    settle,
    spin_in_thread,
    with_message_info,
)

GIL_SWITCH_S = 0.0005  # let the executor thread in quickly when r = 0


class PatientNode(Node):
    """The virtual patient node (see the module docstring)."""

    def __init__(self, argv: list[str] | None = None, **kwargs: Any) -> None:
        super().__init__(c.PATIENT_NODE_NAME,
                         automatically_declare_parameters_from_overrides=True, **kwargs)
        self.parameters = NodeParameters.from_node(self)  # ParameterError: exit 2 in main()
        self.argv = list(argv if argv is not None else sys.argv)
        scenario = self.parameters.scenario
        label = scenario_label(scenario.name, self.argv, self.get_fully_qualified_name(),
                               c.PATIENT_PARAM_BY_NAME)
        if label != scenario.name:  # e.g. --params-file config/low_cw.yaml, not "default"
            self.parameters.scenario = dataclasses.replace(scenario, name=label)
        for name, (value, descriptor) in self.parameters.declarations().items():
            if self.has_parameter(name):
                self.undeclare_parameter(name)
            self.declare_parameter(name, value, descriptor, ignore_override=True)
        self._staged: tuple[dict[str, Any], dict[str, Any]] = ({}, {})
        self.add_pre_set_parameters_callback(self.parameters.coerce)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.add_post_set_parameters_callback(self._after_set_parameters)
        self.clock_topic = c.clock_topic(self.get_namespace())
        self.recorder = NodeRecorder.open(self.parameters, self.get_fully_qualified_name(),
                                          self.resolve_topic_name, self.clock_topic)
        self.runner = PatientRunner(self.parameters.scenario, self.parameters.settings, self)
        self._make_interfaces()

    # ------------------------------------------------------------ parameters
    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate run-time changes (executor thread); the project's message on refusal."""
        try:
            self._staged = self.parameters.check_changes(
                [(p.name, p.value) for p in params], self.runner.pending_model_parameters())
        except ParameterError as exc:
            self.get_logger().warning(f"rejected parameter change: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _after_set_parameters(self, _params: list[Parameter]) -> None:
        """Apply what :meth:`_on_set_parameters` accepted."""
        node, model = self._staged
        if model:
            self.runner.stage_model_parameters(model)
            self.get_logger().info(f"model parameters {sorted(model)} apply at the next reset")
        if node:
            self.runner.set_settings(node)

    # ------------------------------------------------------------ interfaces
    def _make_interfaces(self) -> None:
        types = {c.FLOAT64: Float64, c.RESPIRATORY_STATE: RespiratoryState,
                 c.BREATH_METRICS: BreathMetrics, c.BREATH_WAVEFORM: BreathWaveform,
                 c.CLOCK: Clock, c.DIAGNOSTIC_ARRAY: DiagnosticArray}
        self._pubs = {t.name: self.create_publisher(
            types[t.msg_type], self.clock_topic if t.name == "clock" else t.name,
            _qos.profile(t.qos)) for t in c.TOPICS if t.direction == "out"}
        self._encoder = m.SampleEncoder(
            self._pubs, self.recorder.writer if self.recorder is not None else None)
        self._seen: dict[tuple[str, int], None] = {}
        self._clock_wall = -math.inf  # wall time of the last step that published a clock
        for name in c.COMMAND_TOPICS:  # latched and default-QoS publishers alike
            latched = SubscriptionEventCallbacks(incompatible_qos=self._volatile_commander(name))
            self.create_subscription(Float64, name, self._command_cb(name), _qos.COMMAND_QOS,
                                     event_callbacks=latched)
            self.create_subscription(Float64, name, self._command_cb(name),
                                     _qos.COMMAND_VOLATILE_QOS)
        # after the command subscriptions: a command and the ack sent after it,
        # taken in one executor pass, are handled command first
        self.create_subscription(UInt32, "breath_ack", self._on_ack, _qos.ACK_QOS)
        self._ack_topic = self.resolve_topic_name("breath_ack")
        self._ack_cache = (0, 0.0)
        self.create_service(Trigger, c.RESET_SERVICE.name, self._on_reset)
        self.create_service(SetBool, c.PAUSE_SERVICE.name, self._on_pause)

    def _command_cb(self, name: str) -> Any:
        @with_message_info  # any executor (make_executor)
        def callback(msg: Float64, info: Any) -> None:
            # a latched publisher reaches both readers: take each sample once
            key = (name, int(info.get("source_timestamp", 0)) if isinstance(info, dict) else 0)
            if key[1] and key in self._seen:
                return
            self._seen[key] = None
            if len(self._seen) > 256:
                self._seen.pop(next(iter(self._seen)))
            self.runner.command(name, float(msg.data))
        return callback

    def _volatile_commander(self, name: str) -> Any:
        """The latched command reader's incompatible-QoS event: say what really happens.

        A default-QoS (volatile) publisher cannot match the transient_local
        reader; rclpy's default message ("No messages will be received from
        it") would be false, since the volatile reader takes its commands.  A
        reliable volatile publisher is reported at info level; any other
        mismatch (best effort) is left to the volatile reader's own warning,
        which is true for it.
        """
        def callback(event: Any) -> None:
            if qos_policy_name_from_kind(event.last_policy_kind) != "DURABILITY":
                return
            topic = self.resolve_topic_name(name)
            volatile = [i for i in self.get_publishers_info_by_topic(topic)
                        if i.qos_profile.durability == DurabilityPolicy.VOLATILE]
            if volatile and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                                for i in volatile):
                names = {i.node_name for i in volatile} - {"", "_NODE_NAME_UNKNOWN_"}
                who = ", ".join(sorted(names)) or "its node is not discovered yet"
                self.get_logger().info(
                    f"volatile (default QoS) publisher on {topic} ({who}): its commands are "
                    "taken by the patient's volatile command reader (the latched reader "
                    "serves transient_local publishers only)")
        return callback

    def _on_ack(self, msg: UInt32) -> None:
        self.runner.ack(int(msg.data))

    def _on_reset(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        resp.success, resp.message = self.runner.post_and_wait(self.runner.reset)
        return resp

    def _on_pause(self, req: SetBool.Request, resp: SetBool.Response) -> SetBool.Response:
        paused = bool(req.data)
        resp.success, resp.message = self.runner.post_and_wait(lambda: self.runner.pause(paused))
        return resp

    # ------------------------------------------------------- sink (sim thread)
    def _emit(self, pub: Any, msg: Any, t_s: float) -> None:
        if self.recorder is None:
            pub.publish(msg)
            return
        data = serialize_message(msg)
        pub.publish(data)
        self._record(pub.topic_name, t_s, data)

    def _record(self, topic: str, t_s: float, data: bytes) -> None:
        if self.recorder is None:
            return
        try:  # after the samples kept so far: the bag stays in publish (= time) order
            self._encoder.keep(topic, round(t_s * 1e9), data)
        except (RecordingError, OSError) as exc:
            self._recording_failed(exc)

    def _recording_failed(self, exc: Exception) -> None:
        """Disk full (or any write error): stop recording, keep the patient running."""
        recorder, self.recorder = self.recorder, None
        self._encoder.writer = None  # samples are no longer kept for the recording
        if recorder is None:
            return
        recorder.problem = f"recording to {recorder.path} stopped: {exc}"
        self.runner.fault = recorder.problem
        self.get_logger().error(f"{recorder.problem}; the patient keeps running")
        recorder.close(self.runner)

    def samples(self, rows: np.ndarray, offset_s: float, clock: bool) -> None:
        try:  # publishes serialized CDR; a recording writes the same bytes in blocks
            self._encoder.publish(rows, offset_s, clock, self._clock_rows(len(rows), clock))
        except (RecordingError, OSError) as exc:
            self._recording_failed(exc)

    def _clock_rows(self, n_rows: int, clock: bool) -> int | None:
        """How many of a step's rows carry a clock (None: all).

        The runner allows a clock per step at most ``clock_max_rate_hz`` per wall
        second.  A step of many rows (lockstep at real-time factor 0 takes a whole
        breath, ~100 rows) carries one, with its last row, at real-time factor 0
        (the rows go out at one instant: a clock per row tells a clock reader
        nothing more, and each costs a DDS write to every ``use_sim_time`` node),
        and at r > 0 as many as that rate allows since the last clock, spread over
        the step and ending with its last row.  ``clock_max_rate_hz`` 0: every row.
        """
        s = self.runner.settings
        rate = s.clock_max_rate_hz
        if not clock or n_rows <= 1 or rate <= 0.0:
            return None
        if s.real_time_factor == 0.0:
            return 1
        now = time.monotonic()
        allowed = (now - self._clock_wall) * rate  # inf before the first clock
        self._clock_wall = now
        return None if allowed >= n_rows else max(1, int(allowed))

    def breaths(self, rows: np.ndarray, offset_s: float,
                waveforms: list[np.ndarray] | None) -> None:
        for i, row in enumerate(rows.tolist()):
            msg, t_end = m.breath_message(row, offset_s)
            self._emit(self._pubs["breath"], msg, t_end)
            if waveforms is not None and i == len(rows) - 1:
                period = 1.0 / self.runner.settings.publish_rate_hz
                self._emit(self._pubs["breath_waveform"],
                           m.waveform_message(msg, waveforms[0], offset_s, period), t_end)

    def clock(self, t_s: float) -> None:
        self._emit(self._pubs["clock"], Clock(clock=m.stamp(t_s)), t_s)

    def diagnostics(self, report: DiagnosticReport) -> None:
        arr = m.diagnostic_array(report, self.get_fully_qualified_name())
        self._emit(self._pubs["/diagnostics"], arr, report.sim_time_s)

    def applied(self, name: str, value: float, t_s: float) -> None:
        if self.recorder is not None:
            self._record(self.resolve_topic_name(name), t_s,
                         serialize_message(Float64(data=value)))

    def log(self, level: int, message: str) -> None:
        logger = self.get_logger()
        if level == OK:
            logger.info(message)
        elif level == WARN:
            logger.warning(message, throttle_duration_sec=2.0)
        else:
            logger.error(message)

    def ack_peers(self) -> int:
        """Acknowledging peers that are ready: breath_ack publishers seen in the graph, at
        most as many as readers matched to our ``breath`` writer (plus ``breath_waveform``'s
        with waveforms on: a device trial's sensor) (0 while none is: a
        controller whose ack publisher is visible before its breath reader matched would
        miss breath 0).  A positive count is reused for 0.5 s (a graph query per breath is
        a measurable part of a lockstep round trip), a zero never."""
        now = time.monotonic()
        if self._ack_cache[0] > 0 and now - self._ack_cache[1] < 0.5:
            return self._ack_cache[0]
        readers = self._pubs["breath"].get_subscription_count()
        if self.runner.settings.breath_waveforms:  # a device trial's sensor reads only these
            readers += self._pubs["breath_waveform"].get_subscription_count()
        ready = min(self.count_publishers(self._ack_topic), readers) if readers else 0
        self._ack_cache = (ready, now)
        return ready

    # ------------------------------------------------------------------ threads
    def close(self) -> None:
        """Finalise the recording (command history and result records, then the summary)."""
        if self.recorder is not None:
            try:
                self._encoder.flush()
            except (RecordingError, OSError) as exc:
                self._recording_failed(exc)
                return
            recorder, self.recorder = self.recorder, None
            recorder.close(self.runner)


def main(args: list[str] | None = None) -> int:
    """Entry point ``patient_node``: init, spin, clean shutdown."""
    # Fast DDS: hand the transport work of every publish to its writer thread
    # (with a subscriber on every stream ~2x faster at real_time_factor 0).
    os.environ.setdefault("RMW_FASTRTPS_PUBLICATION_MODE", "ASYNCHRONOUS")
    if not init_rclpy(args, "patient"):
        return 2
    node: PatientNode | None = None
    thread: threading.Thread | None = None
    executor: Any = None
    try:
        node = create_node(lambda: PatientNode(argv=args), "patient", (RecordingError,),
                           probe=c.PATIENT_NODE_NAME)
        if node is None:
            return 2
        runner = node.runner
        settle()
        for warning in parameter_file_warnings(node.argv, node.get_fully_qualified_name()):
            node.get_logger().warning(warning)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: runner.stop_from_signal())
        sys.setswitchinterval(GIL_SWITCH_S)
        executor = make_executor()
        executor.add_node(node)
        thread = spin_in_thread(executor, node, lambda: runner.stopped)
        s = runner.settings
        node.get_logger().info(
            f"patient running: scenario {runner.scenario.name}, real_time_factor "
            f"{s.real_time_factor:g}, {s.publish_mode} at {s.publish_rate_hz:g} Hz, chunk "
            f"{s.chunk_s:g} s, clock on {node.clock_topic}" + (", paused" if s.start_paused
                                                               else ""))
        runner.run()
        node.get_logger().info(
            f"stopping at t = {runner.sim_time_s:.2f} s: {runner.samples_published} samples, "
            f"{runner.breaths_published} breaths published")
        return 0
    finally:
        if node is not None:
            node.runner.request_stop()
            if thread is not None:
                thread.join(timeout=5.0)
            node.close()
            if executor is not None:
                executor.remove_node(node)  # before destroying it (EventsExecutor callbacks)
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
