"""``patient`` node: the virtual preterm infant as a ROS 2 node.

Threads: the *simulation thread* (the process' main thread) owns the
:class:`Patient`, integrates it in chunks of ``chunk_s`` simulated seconds
(default 0.01 s = one sample) through :meth:`Patient.advance` and publishes
everything (and writes the recording).  An *executor thread* spins the node
(command subscriptions, services, parameter callbacks); callbacks validate
their input and hand the change to the simulation thread, which applies it at
the next chunk boundary (mid-breath).  So a command costs the integrating loop
nothing until it arrives, and the loop never polls DDS.

With ``real_time_factor`` r > 0 each chunk is integrated and published once
the monotonic wall clock reaches ``t0_wall + (sim_end_of_chunk - t0_sim) / r``
(an anchor re-set on start, pause/resume, reset, r changes, or when more than
1 s behind), so samples are never published before their time and there is no
drift over hours; r = 0 runs as fast as possible.

Published (relative names; QoS in :mod:`._qos`):
    ``alveolar_pressure``, ``pleural_pressure`` (Float64, cmH2O), ``flow``
    (Float64, ml/s, + = inspiration), ``volume`` (Float64, ml), ``state``
    (RespiratoryState) every sample; ``breath`` (BreathMetrics) every completed
    breath; ``/clock`` every sample, but at most ``clock_max_rate_hz`` (500)
    messages per wall second; ``/diagnostics`` at 1 Hz wall and on events
    (OK; WARN after a rejected command, with the reason; ERROR once failure is
    reached, with the TTF, or on solver trouble).
Subscribed: ``cpap_pressure`` (Float64, cmH2O airway-opening pressure,
    accepted range [0, 30]) and ``larynx_resistance`` (Float64, cmH2O s/L
    expiratory R_u,m, accepted range [1, 5000]; 20 = normal, 200 = braking).
    Invalid commands (NaN, inf, out of range) are rejected (throttled warning
    + diagnostics WARN); the last valid value stays in force.
    ``breath_ack`` (std_msgs/UInt32, a breath index): with ``breath_sync``
    and a ``breath_ack`` publisher in the graph, the loop holds after each
    breath until a controller acknowledges it
    (lockstep, so a controller's reaction is independent of wall-clock
    latency; ``cpap_controller_node`` sends acks), or ``breath_sync_timeout_s``
    passes (then it continues without lockstep until the next ack).
Services: ``reset`` (std_srvs/Trigger) restarts the patient at its initial
    conditions (physiological time, breath_index restart at 0) with the current
    parameters and the command values in force; published stamps and /clock
    keep increasing (an offset is added).  ``pause`` (std_srvs/SetBool, true =
    pause, false = resume); the response message gives the simulated time.

Parameters: every model parameter as ``group.field`` (see
:mod:`preterm_lung_sim.model.params`), validated at start (a message naming
the parameter and exit code 2 on an invalid value) and at run time (rejected
with the allowed range).  Model parameter changes at run time take effect at
the next ``reset``; ``real_time_factor``, ``publish_rate_hz``, ``chunk_s`` and
``stop_on_failure`` take effect immediately.  ``record_path`` (start only)
writes everything published, and the commands applied, to a rosbag2 MCAP bag
(finalised on SIGINT/SIGTERM).

Time stamps (``header.stamp``, ``/clock``, bag log times) are simulated time;
``breath`` fields ``start_time_s`` are the patient's physiological time (since
reset).
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import rclpy
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64, UInt32
from std_srvs.srv import SetBool, Trigger

from preterm_lung_msgs.msg import BreathMetrics, RespiratoryState
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import (
    CHOICES,
    NODE_PARAMETER_NAMES,
    RANGES,
    ParameterError,
    PatientParams,
    check_value,
    describe_range,
    params_from_mapping,
    to_flat_dict,
)
from preterm_lung_sim.model.patient import (
    SAMPLE_COLUMNS,
    Patient,
    SolverError,
    check_command,
)

from . import _qos
from ._startup import init_rclpy

#: Node parameters: name -> (default, description).
NODE_PARAMS: dict[str, tuple[Any, str]] = {
    "real_time_factor": (1.0, "simulated/wall speed; 0 = as fast as possible"),
    "publish_rate_hz": (100.0, "stream sample rate in simulated time (Hz)"),
    "chunk_s": (0.01, "simulated seconds integrated per loop iteration"),
    "stop_on_failure": (False, "stop integrating when the failure criterion is reached"),
    "record_path": ("", "rosbag2 MCAP directory to record everything published ('' = off)"),
    "publish_clock": (True, "publish simulated time on /clock"),
    "clock_max_rate_hz": (500.0, "at most this many /clock messages per wall-clock second "
                                 "(0 = one per sample)"),
    "start_paused": (False, "start paused (resume with the pause service)"),
    "breath_sync": (False, "lockstep: after each breath wait for a breath_ack from the "
                           "controller before integrating on"),
    "breath_sync_timeout_s": (1.0, "wall seconds to wait for a breath_ack before continuing "
                                   "without lockstep (until the next ack)"),
}
NODE_RANGES: dict[str, tuple[float, float]] = {
    "real_time_factor": (0.0, 1e6),
    "publish_rate_hz": (0.01, 10000.0),
    "chunk_s": (1e-4, 60.0),
    "clock_max_rate_hz": (0.0, 1e6),
    "breath_sync_timeout_s": (0.001, 3600.0),
}
START_ONLY = frozenset({"record_path", "publish_clock", "start_paused"})
IGNORED_PREFIXES = ("qos_overrides.", "scenario")

#: Accepted command ranges.  CPAP is a positive airway pressure: the node
#: rejects negative values although the core would integrate down to -5 cmH2O.
STREAM_COLUMNS = {
    "alveolar_pressure": SAMPLE_COLUMNS.index("p_a_cmh2o"),
    "pleural_pressure": SAMPLE_COLUMNS.index("p_pl_cmh2o"),
    "flow": SAMPLE_COLUMNS.index("flow_ml_s"),
    "volume": SAMPLE_COLUMNS.index("volume_ml"),
}
STATE_FIELDS = SAMPLE_COLUMNS[2:]
BOOL_METRICS = frozenset({"apnea", "failed"})
WARN_HOLD_S = 5.0  # a rejected command keeps diagnostics at WARN this long (wall)
MAX_LAG_S = 1.0  # further behind the wall deadline than this: re-anchor, do not burst
IDLE_SLICE_S = 0.1  # paused / stopped: wake up at least this often
SPIN_SLICE_S = 0.1  # executor thread: check for shutdown this often
SERVICE_TIMEOUT_S = 5.0  # a service waits this long for the simulation thread
DIAG_PERIOD_S = 1.0  # wall
GIL_SWITCH_S = 0.0005  # let the executor thread in quickly when r = 0


def stamp(t_s: float) -> Time:
    """Simulated seconds -> builtin_interfaces/Time."""
    ns = round(t_s * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def model_descriptor(name: str, default: Any) -> ParameterDescriptor:
    """Descriptor of a model parameter (description + range where known)."""
    desc = ParameterDescriptor(description=f"model parameter {name}", dynamic_typing=True)
    if name in RANGES:
        lo, hi, _, _ = RANGES[name]
        desc.description += f", allowed {describe_range(name)}"
        if isinstance(default, int) and not isinstance(default, bool):
            if math.isfinite(lo) and math.isfinite(hi):
                desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
        elif math.isfinite(lo) and math.isfinite(hi):
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                            to_value=float(hi), step=0.0)]
    elif name in CHOICES:
        desc.additional_constraints = "one of " + ", ".join(CHOICES[name])
    return desc


def node_descriptor(name: str) -> ParameterDescriptor:
    """Descriptor of a node parameter (numbers accept integer or double values)."""
    desc = ParameterDescriptor(description=NODE_PARAMS[name][1])
    if name in NODE_RANGES:
        lo, hi = NODE_RANGES[name]
        desc.description += f", allowed [{lo:g}, {hi:g}]"
        desc.dynamic_typing = True
    if name in START_ONLY:
        desc.read_only = True
    return desc


def check_node_value(name: str, value: Any) -> Any:
    """Validate a node parameter value; return it coerced."""
    default = NODE_PARAMS[name][0]
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ParameterError(f"parameter '{name}' = {value!r}: must be true or false")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ParameterError(f"parameter '{name}' = {value!r}: must be a string")
        return value
    lo, hi = NODE_RANGES[name]
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not math.isfinite(value) or not lo <= value <= hi:
        raise ParameterError(f"parameter '{name}' = {value!r} is outside the allowed range "
                             f"[{lo:g}, {hi:g}]")
    return float(value)


def is_ignored(name: str) -> bool:
    """Parameters the node accepts but does not use itself."""
    return name in NODE_PARAMETER_NAMES or name.startswith(IGNORED_PREFIXES)


class PatientNode(Node):
    """The virtual patient node (see the module docstring)."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__("patient", **kwargs)
        self.model_params = self._declare_model_parameters()
        self._declare_node_parameters()
        self.patient = Patient(self.model_params)
        self._lock = threading.Lock()  # guards _pending_model
        self._pending_model: dict[str, Any] = {}
        self._actions: deque[Callable[[], None]] = deque()
        self._wake = threading.Event()
        self._commands = {"cpap_pressure": self.patient.p_ao_cmh2o,
                          "larynx_resistance": self.patient.larynx_resistance_cmh2o_s_l}
        self._offset_s = 0.0
        self._last_stamp_s = -math.inf
        self._paused = bool(self.get_parameter("start_paused").value)
        self._halted: str | None = None
        self._last_warning: tuple[float, str] | None = None
        self._stop = False
        self._reanchor = True
        self._anchor_wall = 0.0
        self._anchor_sim = 0.0
        self._diag_wall = time.monotonic()
        self._diag_sim = 0.0
        self.samples_published = 0
        self.breaths_published = 0
        self.commands_rejected = 0
        self.writer = self._open_recording()
        self._make_interfaces()
        self.add_on_set_parameters_callback(self._on_set_parameters)

    # ------------------------------------------------------------ parameters
    def _overrides(self) -> dict[str, Any]:
        """Parameter overrides given on the command line / params file."""
        overrides = getattr(self, "_parameter_overrides", {})
        return {name: p.value for name, p in overrides.items()}

    def _declare_model_parameters(self) -> PatientParams:
        """Validate the overrides, then declare every model parameter."""
        given = {k: v for k, v in self._overrides().items()
                 if not is_ignored(k) and k not in NODE_PARAMS}
        params = params_from_mapping(given)  # raises ParameterError naming the parameter
        for name, value in to_flat_dict(params).items():
            self.declare_parameter(name, value, model_descriptor(name, value),
                                   ignore_override=True)
        return params

    def _declare_node_parameters(self) -> None:
        """Declare node parameters, validating the given values."""
        overrides = self._overrides()
        for name, (default, _) in NODE_PARAMS.items():
            value = check_node_value(name, overrides.get(name, default))
            self.declare_parameter(name, value, node_descriptor(name), ignore_override=True)
        p = self.get_parameter
        self.rtf = float(p("real_time_factor").value)
        self.sample_period_s = 1.0 / float(p("publish_rate_hz").value)
        self.chunk_s = float(p("chunk_s").value)
        self.stop_on_failure = bool(p("stop_on_failure").value)
        self.publish_clock = bool(p("publish_clock").value)
        self.breath_sync = bool(p("breath_sync").value)
        self.breath_sync_timeout_s = float(p("breath_sync_timeout_s").value)
        self._acked = -1  # highest breath index acknowledged on breath_ack
        self._sync_pending: int | None = None  # breath index awaiting its ack
        self._sync_deadline = 0.0
        self._sync_lost = False  # timed out: no lockstep until the next ack
        self.clock_max_rate_hz = float(p("clock_max_rate_hz").value)
        self._clock_wall = -math.inf

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        """Validate run-time parameter changes (executor thread)."""
        model: dict[str, Any] = {}
        node: dict[str, Any] = {}
        try:
            for prm in params:
                if prm.name in START_ONLY:
                    raise ParameterError(f"parameter '{prm.name}' can only be set at start")
                if prm.name in NODE_PARAMS:
                    node[prm.name] = check_node_value(prm.name, prm.value)
                elif prm.name == "use_sim_time" or is_ignored(prm.name):
                    continue
                else:
                    if prm.type_ == ParameterType.PARAMETER_NOT_SET:
                        raise ParameterError(f"parameter '{prm.name}' cannot be undeclared")
                    model[prm.name] = check_value(prm.name, prm.value)
            if model:
                with self._lock:
                    merged = {**to_flat_dict(self.model_params), **self._pending_model, **model}
                params_from_mapping(merged)  # relations between parameters
        except ParameterError as exc:
            self.get_logger().warning(f"rejected parameter change: {exc}")
            return SetParametersResult(successful=False, reason=str(exc))
        if model:
            with self._lock:
                self._pending_model.update(model)
            self.get_logger().info(f"model parameters {sorted(model)} apply at the next reset")
        if node:
            self._post(lambda: self._apply_node_parameters(node))
        return SetParametersResult(successful=True)

    def _apply_node_parameters(self, values: dict[str, Any]) -> None:
        """Immediate node parameter changes (simulation thread)."""
        if "real_time_factor" in values:
            self.rtf = values["real_time_factor"]
            self._reanchor = True
        if "publish_rate_hz" in values:
            self.sample_period_s = 1.0 / values["publish_rate_hz"]
        if "chunk_s" in values:
            self.chunk_s = values["chunk_s"]
            self._reanchor = True
        if "stop_on_failure" in values:
            self.stop_on_failure = values["stop_on_failure"]
        if "clock_max_rate_hz" in values:
            self.clock_max_rate_hz = values["clock_max_rate_hz"]
        if "breath_sync" in values:
            self.breath_sync = values["breath_sync"]
            if not self.breath_sync:
                self._sync_pending = None
        if "breath_sync_timeout_s" in values:
            self.breath_sync_timeout_s = values["breath_sync_timeout_s"]

    # ------------------------------------------------------------ interfaces
    def _make_interfaces(self) -> None:
        """Publishers, subscriptions, services."""
        self.pub_float = {name: self.create_publisher(Float64, name, _qos.STREAM_QOS)
                          for name in STREAM_COLUMNS}
        self.pub_state = self.create_publisher(RespiratoryState, "state", _qos.STREAM_QOS)
        self.pub_breath = self.create_publisher(BreathMetrics, "breath", _qos.BREATH_QOS)
        self.pub_clock = self.create_publisher(Clock, "/clock", _qos.CLOCK_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, "/diagnostics",
                                              _qos.DIAGNOSTICS_QOS)
        self.command_topics = {name: self.resolve_topic_name(name)
                               for name in _qos.COMMAND_TOPICS}
        for name in _qos.COMMAND_TOPICS:
            self.create_subscription(Float64, name, self._command_cb(name), _qos.COMMAND_QOS)
        # created after the command subscriptions: an ack and the command sent
        # before it, taken in one executor pass, are handled command first
        self.create_subscription(UInt32, "breath_ack", self._on_ack_msg, _qos.ACK_QOS)
        self._ack_topic = self.resolve_topic_name("breath_ack")
        self.create_service(Trigger, "reset", self._on_reset)
        self.create_service(SetBool, "pause", self._on_pause)
        self._state_msg = RespiratoryState()
        self._float_msg = Float64()
        self._clock_msg = Clock()

    def _post(self, action: Callable[[], None]) -> None:
        """Run ``action`` in the simulation thread at the next chunk boundary."""
        self._actions.append(action)
        self._wake.set()

    def _post_and_wait(self, action: Callable[[], str]) -> tuple[bool, str]:
        """Run ``action`` in the simulation thread; wait for its message."""
        done = threading.Event()
        result: list[str] = []

        def run() -> None:
            try:
                result.append(action())
            finally:
                done.set()

        self._post(run)
        deadline = time.monotonic() + SERVICE_TIMEOUT_S
        while not done.wait(0.05):
            if self._stop or time.monotonic() > deadline:
                return False, "the simulation loop did not answer (shutting down?)"
        return (True, result[0]) if result else (False, "request failed (see the node's log)")

    def _command_cb(self, name: str) -> Callable[[Float64], None]:
        """Subscription callback (executor thread): validate, then hand over."""
        def callback(msg: Float64) -> None:
            value = float(msg.data)
            try:
                check_command(name, value)
            except ParameterError as exc:
                self._reject(name, exc)
                return
            self._post(lambda: self._apply_command(name, value))
        return callback

    def _reject(self, name: str, exc: Exception) -> None:
        """Throttled warning + diagnostics WARN; the last valid value stays."""
        reason = f"rejected {name} command: {exc}; keeping {self._commands[name]:g}"
        self.get_logger().warning(reason, throttle_duration_sec=2.0)
        self.commands_rejected += 1
        self._last_warning = (time.monotonic(), reason)
        self._post(self.publish_diagnostics)

    def _apply_command(self, name: str, value: float) -> None:
        """Apply a validated command to the patient (simulation thread)."""
        try:
            if name == "cpap_pressure":
                self.patient.set_airway_opening_pressure(value)
            else:
                self.patient.set_larynx_resistance(value)
        except ParameterError as exc:  # the core's own check (should not happen)
            self._reject(name, exc)
            return
        changed = value != self._commands[name]
        old = self._commands[name]
        self._commands[name] = value
        if self.writer is not None:
            if changed:
                self._command_history.append({
                    "time_s": self.sim_time_s, "topic": self.command_topics[name],
                    "value": value, "old": old, "source": "subscription"})
            self.writer.write_serialized(self.command_topics[name],
                                         round(self.sim_time_s * 1e9),
                                         serialize_message(Float64(data=value)))
        if changed:
            self.get_logger().info(
                f"{name} = {value:g} from t = {self.sim_time_s:.2f} s "
                f"(patient time {self.patient.t_s:.2f} s)")
            self.publish_diagnostics()

    def _on_ack_msg(self, msg: UInt32) -> None:
        """breath_ack (executor thread): hand over like a command."""
        index = int(msg.data)
        self._post(lambda: self._on_ack(index))

    def _on_ack(self, index: int) -> None:
        """A controller has processed breath ``index`` (simulation thread)."""
        self._acked = max(self._acked, index)
        if self._sync_lost:
            self._sync_lost = False
            self.get_logger().info("breath_ack received again: lockstep resumed")

    def _sync_wait(self) -> bool:
        """True while lockstep holds the loop (waiting for a breath_ack)."""
        pending = self._sync_pending
        if pending is None:
            return False
        if self._acked >= pending or not self.breath_sync:
            self._sync_pending = None
            return False
        if time.monotonic() > self._sync_deadline:
            self._sync_pending = None
            self._sync_lost = True
            self.get_logger().warning(
                f"no breath_ack for breath {pending} within {self.breath_sync_timeout_s:g} s: "
                "continuing without lockstep until the next ack")
            return False
        return True

    def _on_reset(self, _req: Trigger.Request, resp: Trigger.Response) -> Trigger.Response:
        """Service ``reset`` (executor thread)."""
        resp.success, resp.message = self._post_and_wait(self._do_reset)
        return resp

    def _do_reset(self) -> str:
        """Restart the patient; published time keeps increasing (simulation thread)."""
        with self._lock:
            pending, self._pending_model = self._pending_model, {}
        if pending:
            self.model_params = params_from_mapping({**to_flat_dict(self.model_params),
                                                     **pending})
        if math.isfinite(self._last_stamp_s):
            self._offset_s = self._last_stamp_s + self.sample_period_s
        self.patient = Patient(self.model_params)
        self.patient.set_airway_opening_pressure(self._commands["cpap_pressure"])
        self.patient.set_larynx_resistance(self._commands["larynx_resistance"])
        self._halted = None
        self._reanchor = True
        self._acked = -1
        self._sync_pending = None
        message = f"patient reset; simulated time continues at {self._offset_s:.3f} s"
        self.get_logger().info(message)
        self.publish_diagnostics()
        return message

    def _on_pause(self, req: SetBool.Request, resp: SetBool.Response) -> SetBool.Response:
        """Service ``pause``: data = true pauses, false resumes (executor thread)."""
        paused = bool(req.data)

        def apply() -> str:
            self._paused = paused
            self._reanchor = True
            if not paused:  # a pending breath_ack wait restarts its timeout
                self._sync_deadline = time.monotonic() + self.breath_sync_timeout_s
            self.publish_diagnostics()
            return (f"{'paused' if paused else 'running'} at sim_time_s={self.sim_time_s:.6f} "
                    f"patient_time_s={self.patient.t_s:.6f} "
                    f"breath_index={self.patient.breath_index}")

        resp.success, resp.message = self._post_and_wait(apply)
        return resp

    # -------------------------------------------------------------- recording
    def _open_recording(self) -> Any:
        """A BagWriter when ``record_path`` is set, else None."""
        path = str(self.get_parameter("record_path").value)
        if not path:
            return None
        from preterm_lung_sim.recording.bag_writer import BagWriter
        from preterm_lung_sim.recording.batch import run_metadata
        from preterm_lung_sim.recording.definitions import TOPIC_TYPES
        from preterm_lung_sim.recording.qos import default_qos

        writer = BagWriter(path, metadata=run_metadata(
            self.model_params, "patient_node", {"node_namespace": self.get_namespace()}))
        self._command_history: list[dict[str, Any]] = []
        for short, msgtype in TOPIC_TYPES.items():
            name = short if short in ("/clock", "/diagnostics") else short.lstrip("/")
            full = self.resolve_topic_name(name)
            writer.add_topic(full, msgtype, default_qos(full))
        self.get_logger().info(f"recording to {path}")
        return writer

    def _emit(self, pub: Any, msg: Any, t_s: float) -> None:
        """Publish (and record) one message."""
        if self.writer is None:
            pub.publish(msg)
            return
        data = serialize_message(msg)
        pub.publish(data)
        self.writer.write_serialized(pub.topic_name, round(t_s * 1e9), data)

    # -------------------------------------------------------------- publishing
    def _clock_due(self) -> bool:
        """/clock for this chunk?  Rate-limited in wall time (``clock_max_rate_hz``).

        A controller with ``use_sim_time`` processes every /clock message; at
        real_time_factor 100 one per sample would be 10 kHz and delay its
        reaction to ``breath`` by several ms (= several hundred ms simulated).
        """
        if not self.publish_clock:
            return False
        if self.clock_max_rate_hz <= 0.0:
            return True
        now = time.monotonic()
        if now - self._clock_wall < 1.0 / self.clock_max_rate_hz:
            return False
        self._clock_wall = now
        return True

    def _publish_samples(self, samples: np.ndarray) -> None:
        """Streams and state for every sample row; /clock too unless rate-limited."""
        msg, fmsg, cmsg = self._state_msg, self._float_msg, self._clock_msg
        clock = self._clock_due()
        for row in samples.tolist():
            t = self._offset_s + row[0]
            st = stamp(t)
            for name, col in STREAM_COLUMNS.items():
                fmsg.data = row[col]
                self._emit(self.pub_float[name], fmsg, t)
            msg.header.stamp = st
            msg.breath_index = int(row[1])
            for field, value in zip(STATE_FIELDS, row[2:], strict=True):
                setattr(msg, field, value)
            self._emit(self.pub_state, msg, t)
            if clock:
                cmsg.clock = st
                self._emit(self.pub_clock, cmsg, t)
            self._last_stamp_s = t
        self.samples_published += len(samples)

    def _publish_breaths(self, breaths: np.ndarray) -> None:
        """One BreathMetrics per completed breath."""
        for row in breaths.tolist():
            msg = BreathMetrics()
            for field, value in zip(bl.METRIC_NAMES, row, strict=True):
                if field == "breath_index":
                    msg.breath_index = int(value)
                elif field in BOOL_METRICS:
                    setattr(msg, field, bool(value))
                else:
                    setattr(msg, field, value)
            t_end = self._offset_s + msg.start_time_s + msg.duration_s
            msg.header.stamp = stamp(t_end)
            self._emit(self.pub_breath, msg, t_end)
            self.breaths_published += 1
            if self.breath_sync and not self._sync_lost and self.count_publishers(
                    self._ack_topic) > 0:  # lockstep only with a controller in the graph
                self._sync_pending = msg.breath_index
                self._sync_deadline = time.monotonic() + self.breath_sync_timeout_s

    def _status(self) -> tuple[bytes, str]:
        """Current diagnostics level and message."""
        if self._halted:
            return DiagnosticStatus.ERROR, self._halted
        if self.patient.failed:
            ttf = self.patient.failure_time_s or 0.0
            return DiagnosticStatus.ERROR, (
                f"failure reached: TTF = {ttf:.1f} s ({ttf / 3600.0:.3f} h)")
        warning = self._last_warning
        if warning and time.monotonic() - warning[0] < WARN_HOLD_S:
            return DiagnosticStatus.WARN, warning[1]
        return DiagnosticStatus.OK, "paused" if self._paused else "running"

    def publish_diagnostics(self) -> None:
        """One DiagnosticArray with the patient's status (simulation thread)."""
        now = time.monotonic()
        sim = self.sim_time_s
        rtf = (sim - self._diag_sim) / max(now - self._diag_wall, 1e-9)
        self._diag_wall, self._diag_sim = now, sim
        level, message = self._status()
        ttf = self.patient.failure_time_s
        values = {
            "sim_time_s": f"{sim:.6f}", "patient_time_s": f"{self.patient.t_s:.6f}",
            "breath_index": str(self.patient.breath_index), "failed": str(self.patient.failed),
            "ttf_s": "" if ttf is None else f"{ttf:.3f}", "paused": str(self._paused),
            "cpap_pressure_cmh2o": f"{self._commands['cpap_pressure']:g}",
            "larynx_resistance_cmh2o_s_l": f"{self._commands['larynx_resistance']:g}",
            "real_time_factor_setting": f"{self.rtf:g}", "achieved_real_time_factor": f"{rtf:.1f}",
            "samples_published": str(self.samples_published),
            "breaths_published": str(self.breaths_published),
            "commands_rejected": str(self.commands_rejected),
            "breath_sync": ("off" if not self.breath_sync else
                            "lost (no breath_ack)" if self._sync_lost else "on"),
            "breath_ack_publishers": str(self.count_publishers(self._ack_topic)),
        }
        status = DiagnosticStatus(level=level, name=f"{self.get_name()}: simulation",
                                  message=message, hardware_id="virtual_preterm_patient",
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        arr = DiagnosticArray(status=[status])
        arr.header.stamp = stamp(sim)
        self._emit(self.pub_diag, arr, sim)

    # ----------------------------------------------------------------- loop
    @property
    def sim_time_s(self) -> float:
        """Simulated time as published (monotonic across resets)."""
        return self._offset_s + self.patient.t_s

    @property
    def integrating(self) -> bool:
        """True unless paused, halted or stopped at failure."""
        stopped = self.stop_on_failure and self.patient.failed
        return not (self._paused or self._halted or stopped)

    def step(self) -> None:
        """Integrate one chunk and publish its output."""
        was_failed = self.patient.failed
        try:
            chunk = self.patient.advance(self.chunk_s, self.sample_period_s,
                                         stop_on_failure=self.stop_on_failure)
        except SolverError as exc:
            self._halted = f"solver error: {exc} (call reset)"
            self.get_logger().error(self._halted)
            self.publish_diagnostics()
            return
        self._publish_samples(chunk.samples)
        self._publish_breaths(chunk.breaths)
        if self.patient.failed and not was_failed:
            ttf = self.patient.failure_time_s or 0.0
            self.get_logger().error(
                f"failure criterion reached: TTF = {ttf:.1f} s ({ttf / 3600.0:.3f} h) "
                f"after {self.patient.breath_index} breaths")
            self.publish_diagnostics()

    def _deadline(self) -> float:
        """Monotonic wall time at which the next chunk's end is due (r > 0)."""
        now = time.monotonic()
        if self._reanchor:
            self._anchor_wall, self._anchor_sim = now, self.sim_time_s
            self._reanchor = False
        due = self._anchor_wall + (self.sim_time_s + self.chunk_s - self._anchor_sim) / self.rtf
        if now - due > MAX_LAG_S:  # cannot keep up: do not burst to catch up
            self._anchor_wall, self._anchor_sim = now, self.sim_time_s
            due = now + self.chunk_s / self.rtf
        return due

    def _run_actions(self) -> None:
        """Apply what the executor thread handed over."""
        self._wake.clear()
        while self._actions:
            action = self._actions.popleft()
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - input must never kill the node
                self.get_logger().error(f"request failed: {exc!r}")

    def _sleep_until(self, due: float) -> bool:
        """Wait for the wall deadline; True if woken early by a request."""
        remaining = due - time.monotonic()
        if remaining <= 0.0:
            return False
        return self._wake.wait(remaining)

    def run(self) -> None:
        """Simulation loop until a signal or rclpy shutdown."""
        while not self._stop and self.context.ok():
            self._run_actions()
            if time.monotonic() - self._diag_wall >= DIAG_PERIOD_S:
                self.publish_diagnostics()
            if not self.integrating:
                self._reanchor = True
                self._wake.wait(IDLE_SLICE_S)
                continue
            if self._sync_wait():
                self._wake.wait(min(IDLE_SLICE_S,
                                    max(0.0, self._sync_deadline - time.monotonic())))
                continue
            if self.rtf > 0.0 and self._sleep_until(self._deadline()):
                continue  # apply the request first, then wait for the rest
            self.step()

    def spin_thread(self, executor: SingleThreadedExecutor) -> threading.Thread:
        """Start the executor thread (subscriptions, services, parameters)."""
        def spin() -> None:
            while not self._stop and self.context.ok():
                try:
                    executor.spin_once(timeout_sec=SPIN_SLICE_S)
                except (ExternalShutdownException, KeyboardInterrupt):
                    break
                except Exception as exc:  # noqa: BLE001 - keep serving
                    self.get_logger().error(f"callback failed: {exc!r}")

        thread = threading.Thread(target=spin, name="patient-executor", daemon=True)
        thread.start()
        return thread

    def request_stop(self, *_args: Any) -> None:
        """Signal handler: leave the loop."""
        self._stop = True
        self._wake.set()

    def close(self) -> None:
        """Finalise the recording: command history and result records, then the summary."""
        if self.writer is not None:
            writer, self.writer = self.writer, None
            try:
                failure = self.patient.failure_time_s
                writer.add_metadata("command_history", {"commands": self._command_history})
                writer.add_metadata("result", {
                    "simulated_s": self.sim_time_s,
                    "breaths": self.breaths_published,
                    "failed": self.patient.failed,
                    "failure_time_s": failure,
                    "ttf_hours": None if failure is None else failure / 3600.0,
                })
            finally:
                writer.close()


def main(args: list[str] | None = None) -> int:
    """Entry point ``patient_node``."""
    # Fast DDS: hand the transport work of every publish to its writer thread
    # instead of doing it in the simulation loop (with a subscriber on every
    # stream this is ~2x faster at real_time_factor 0).  An explicit setting wins.
    os.environ.setdefault("RMW_FASTRTPS_PUBLICATION_MODE", "ASYNCHRONOUS")
    if not init_rclpy(args, "patient"):
        return 2
    node: PatientNode | None = None
    thread: threading.Thread | None = None
    try:
        try:
            node = PatientNode()
        except ParameterError as exc:
            print(f"[patient] invalid parameter: {exc}", file=sys.stderr, flush=True)
            return 2
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, node.request_stop)
        sys.setswitchinterval(GIL_SWITCH_S)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        thread = node.spin_thread(executor)
        node.get_logger().info(
            f"patient running: real_time_factor {node.rtf:g}, "
            f"{1 / node.sample_period_s:g} Hz, chunk {node.chunk_s:g} s"
            + (", paused" if node._paused else ""))
        node.run()
        node.get_logger().info(
            f"stopping at t = {node.sim_time_s:.2f} s: {node.samples_published} samples, "
            f"{node.breaths_published} breaths published")
        return 0
    finally:
        if node is not None:
            node.request_stop()
            if thread is not None:
                thread.join(timeout=5.0)
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
