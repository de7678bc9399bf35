"""The live ward over rclpy: one :class:`~.view.BedState` per patient namespace.

Topic names, types and QoS come from the contract (:mod:`..interface.contract`);
the clock follows its rule (``<ns>/clock``).  Every subscription is **raw**
(``raw=True``: the CDR bytes as sent), so the same bytes go to Foxglove
unchanged and ``state`` is decoded in bulk with the recording library's
fixed-layout reader (:mod:`..recording.cdr`), once per wall frame, whatever
the real-time factor.  The monitor only reads: a subscriber that keeps up
costs the patient what any subscriber costs, and nothing the page does (or
fails to do) reaches the patient except the controls.

Without ``--namespace`` the ward is discovered: every node named ``patient``
(the contract's node name) in the graph is a bed.  Controls publish the
contract's command topics (latched command QoS, as a controller does) and call
the patient's ``pause`` / ``reset`` services.
"""

from __future__ import annotations

import importlib
import math
import os
import threading
import time
from dataclasses import replace
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64

from preterm_lung_msgs.msg import BreathMetrics, BreathWaveform, DeviceBreath, RespiratoryState
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.nodes import _qos
from preterm_lung_sim.recording import cdr
from preterm_lung_sim.recording.ros_types import leading_stamp_ns, message_class

from .foxglove_relay import FoxgloveRelay
from .server import Log
from .view import WAVE_FIELDS, BedState, bed_key, layout, resolve

PAUSE_SERVICE, RESET_SERVICE = c.PAUSE_SERVICE.name, c.RESET_SERVICE.name
#: What the CPAP device measures (a sensor node beside the patient publishes it).
DEVICE_TOPIC = c.topic("device_breath").name
DISCOVERY_S = 1.0
#: History of the monitor's ``state`` reader (the contract's STREAM_QOS otherwise): the
#: writer keeps 100 samples (10 ms of wall time at 10x), so a callback held up for longer
#: (the GIL taken by the page server's JSON, the machine's load) lost samples; the reader's
#: own cache fills in DDS's threads, without the GIL: 5,000 samples = 0.5 s of wall at 10x.
READER_DEPTH = 5000
SERVICE_TIMEOUT_S = 5.0
#: Topics the page needs (simulated time comes with every one of them), and with
#: ``clock`` and ``/diagnostics`` the ones relayed to Foxglove.  The Float64 streams are
#: not subscribed: ``state`` carries the same values in the same sample (four more
#: 100 Hz streams, or the clock's up to 500 messages per wall second, would cost the
#: monitor -- not the patient -- several times the callbacks; at 10x real time on a
#: loaded machine rclpy then drops samples).
PAGE_TOPICS = ("state", "breath", "breath_waveform", DEVICE_TOPIC, *c.COMMAND_TOPICS)
FOXGLOVE_TOPICS = (*PAGE_TOPICS, "clock")
_TYPES = {c.RESPIRATORY_STATE: RespiratoryState, c.BREATH_METRICS: BreathMetrics,
          c.BREATH_WAVEFORM: BreathWaveform, c.DEVICE_BREATH: DeviceBreath, c.FLOAT64: Float64,
          c.DIAGNOSTIC_ARRAY: DiagnosticArray}
_STATE_DTYPE = cdr.body_dtype(cdr.layout(c.RESPIRATORY_STATE))


def _msg_class(msgtype: str) -> Any:
    cls = _TYPES.get(msgtype)
    if cls is None:
        cls = _TYPES[msgtype] = message_class(msgtype)
    return cls


def make_executor(context: Any) -> Any:
    """rclpy's EventsExecutor (C++, no Python wait set per message: at 10x real time a
    bed's ~1,000 state callbacks a second cost a fraction of the SingleThreadedExecutor's);
    ``PRETERM_EXECUTOR=single``, or an rclpy without it, gives the SingleThreadedExecutor
    (the rule of the patient and the controllers, ``nodes._startup.make_executor``)."""
    if os.environ.get("PRETERM_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor(context=context)
        except ImportError:
            pass
    return SingleThreadedExecutor(context=context)


def srv_class(spec: c.ServiceSpec) -> Any:
    """The rclpy service class of a contract service (``std_srvs/srv/SetBool``)."""
    pkg, kind, name = spec.srv_type.split("/")
    return getattr(importlib.import_module(f"{pkg}.{kind}"), name)


def decode_states(raws: list[bytes]) -> np.ndarray:
    """CDR ``RespiratoryState`` messages -> rows (t_s, *WAVE_FIELDS), in bulk when fixed-size."""
    if not raws:
        return np.zeros((0, 1 + len(WAVE_FIELDS)))
    size = _STATE_DTYPE.itemsize
    if all(len(r) == size and r[1] == 0x01 for r in raws):
        arr = np.frombuffer(b"".join(raws), dtype=_STATE_DTYPE)
        t = arr["header.stamp.sec"] + arr["header.stamp.nanosec"] * 1e-9
        return np.column_stack([t, *(arr[f].astype(float) for f in WAVE_FIELDS)])
    rows = []
    for raw in raws:
        m = deserialize_message(raw, RespiratoryState)
        st = m.header.stamp
        rows.append([st.sec + st.nanosec * 1e-9, *(float(getattr(m, f)) for f in WAVE_FIELDS)])
    return np.asarray(rows, dtype=float)


def _fields(msg: Any) -> dict[str, Any]:
    return {k: getattr(msg, k) for k in msg.get_fields_and_field_types() if k != "header"}


def _stamp_s(msg: Any) -> float:
    st = msg.header.stamp
    return float(st.sec + st.nanosec * 1e-9)


class _Bed:
    """The ROS side of one bed: raw buffers, publishers, service clients."""

    def __init__(self, state: BedState) -> None:
        self.state = state
        self.lock = threading.Lock()
        self.raw_states: list[bytes] = []
        self.pubs: dict[str, Any] = {}
        self.clients: dict[str, Any] = {}
        self.subs: list[Any] = []

    def take_states(self) -> list[bytes]:
        with self.lock:
            raws, self.raw_states = self.raw_states, []
        return raws


class LiveSource:
    """Beds of a running ward (see the module docstring); a :class:`~.server.Source`."""

    mode = "live"

    def __init__(self, namespaces: list[str], relay: FoxgloveRelay | None = None,
                 log: Log | None = None) -> None:
        self.fixed = [bed_key(n) for n in namespaces]
        self.discover = not self.fixed
        self.relay = relay
        self.log = log or Log()
        self._beds: dict[str, _Bed] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.context: Any = None
        self.node: Any = None

    # ------------------------------------------------------------- lifecycle
    def start(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(c.MONITOR_NODE_NAME, context=self.context,
                                      start_parameter_services=False)
        self.executor = make_executor(self.context)
        self.executor.add_node(self.node)
        self.node.create_subscription(DiagnosticArray, c.topic("/diagnostics").name,
                                      self._on_diagnostics, _qos.DIAGNOSTICS_QOS, raw=True)
        for ns in self.fixed:
            self._add_bed(ns)
        if self.discover:
            self.node.create_timer(DISCOVERY_S, self._discover)
        self._thread = threading.Thread(target=self._spin, name="monitor-ros", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except (ExternalShutdownException, KeyboardInterrupt):
                break
            except Exception as exc:  # noqa: BLE001 - a bad message must not stop the view
                self.log("callback", f"callback failed: {exc!r}")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self.node is not None:
            self.executor.shutdown()
            self.node.destroy_node()
            self.context.try_shutdown()

    # ------------------------------------------------------------------ beds
    def _discover(self) -> None:
        for name, ns in self.node.get_node_names_and_namespaces():
            if name == c.PATIENT_NODE_NAME and bed_key(ns) not in self._beds:
                self.log(f"bed{ns}", f"found a patient in namespace {bed_key(ns)}")
                self._add_bed(ns)

    def _add_bed(self, namespace: str) -> None:
        ns = bed_key(namespace)
        bed = _Bed(BedState(ns))
        names = set(FOXGLOVE_TOPICS if self.relay is not None else PAGE_TOPICS)
        for spec in c.TOPICS:
            if spec.name not in names or spec.name == "/diagnostics":
                continue
            topic = c.clock_topic(ns) if spec.name == "clock" else resolve(ns, spec.name)
            qos = (_qos.COMMAND_VOLATILE_QOS if spec.qos is c.COMMAND_QOS else _qos.profile(
                replace(spec.qos, depth=READER_DEPTH) if spec.qos is c.STREAM_QOS else spec.qos))
            if self.relay is not None:
                self.relay.add(topic, spec.msg_type)
            bed.subs.append(self.node.create_subscription(
                _msg_class(spec.msg_type), topic, self._callback(bed, spec, topic), qos, raw=True))
        for name in c.COMMAND_TOPICS:
            bed.pubs[name] = self.node.create_publisher(Float64, resolve(ns, name),
                                                        _qos.COMMAND_QOS)
        for service in c.SERVICES:
            bed.clients[service.name] = self.node.create_client(
                srv_class(service), resolve(ns, service.name))
        if self.relay is not None:
            self.relay.add(c.topic("/diagnostics").name, c.DIAGNOSTIC_ARRAY)
        with self._lock:
            self._beds[ns] = bed

    def _callback(self, bed: _Bed, spec: c.TopicSpec, topic: str) -> Any:
        relay = self.relay
        name = spec.name
        state = bed.state

        def on_raw(data: bytes) -> None:
            t_ns = leading_stamp_ns(data)
            if relay is not None:
                relay.log(topic, data, t_ns if t_ns is not None else _sim_ns(state))
            if name == "state":
                with bed.lock:
                    bed.raw_states.append(data)
            elif name == "breath":
                msg = deserialize_message(data, BreathMetrics)
                state.add_breath(_fields(msg), _stamp_s(msg))
            elif name == DEVICE_TOPIC:
                measured = deserialize_message(data, DeviceBreath)
                state.add_device(_fields(measured), _stamp_s(measured))
            elif name == "breath_waveform":
                wave = deserialize_message(data, BreathWaveform)
                rows = np.column_stack([np.asarray(wave.t_s, dtype=float),
                                        *(np.asarray(getattr(wave, f), dtype=float)
                                          for f in WAVE_FIELDS)])
                state.add_samples(rows)
            elif name == "clock":
                if t_ns is not None:
                    state.add_clock(t_ns * 1e-9)
                    if relay is not None:
                        relay.time(t_ns)
            elif name in c.COMMAND_TOPICS:
                state.add_command(name, float(deserialize_message(data, Float64).data))

        return on_raw

    def _on_diagnostics(self, data: bytes) -> None:
        arr = deserialize_message(data, DiagnosticArray)
        if self.relay is not None:
            self.relay.log(c.topic("/diagnostics").name, data, leading_stamp_ns(data))
        for status in arr.status:
            fqn = status.hardware_id.rsplit(":", 1)[-1]
            ns, _, node = fqn.rpartition("/")
            with self._lock:
                bed = self._beds.get(bed_key(ns))
            if bed is not None and node == c.PATIENT_NODE_NAME:
                bed.state.add_diagnostics(int.from_bytes(status.level, "little")
                                          if isinstance(status.level, bytes) else
                                          int(status.level), status.message,
                                          {kv.key: kv.value for kv in status.values})

    # ---------------------------------------------------------------- Source
    def beds(self) -> list[_Bed]:
        with self._lock:
            return list(self._beds.values())

    def hello(self) -> dict[str, Any]:
        return {"mode": "live", "beds": [b.state.namespace for b in self.beds()],
                "discover": self.discover, "layout": layout()}

    def _decode(self) -> None:
        for bed in self.beds():
            raws = bed.take_states()
            if raws:
                bed.state.add_samples(decode_states(raws))

    def snapshot(self, max_points: int) -> dict[str, Any]:
        self._decode()
        return {"beds": {b.state.namespace: b.state.snapshot(max_points * 100)
                         for b in self.beds()}}

    def frame(self, max_points: int) -> dict[str, Any] | None:
        self._decode()
        for bed in self.beds():
            change = bed.state.presence()
            if change is not None:
                self.log(f"presence{bed.state.namespace}", change)
        return {"beds": {b.state.namespace: b.state.frame(max_points) for b in self.beds()}}

    def seek(self, t_s: float) -> dict[str, Any]:
        raise ValueError("a live ward has no seek")

    def control(self, bed_ns: str, action: str, value: float | None) -> tuple[bool, str]:
        """Send a command or call a service of one bed (from a worker thread)."""
        with self._lock:
            bed = self._beds.get(bed_ns)
        if bed is None:
            return False, f"no bed {bed_ns}"
        if action in ("cpap", "larynx"):
            name = "cpap_pressure" if action == "cpap" else "larynx_resistance"
            if value is None or not math.isfinite(value):
                return False, f"{action}: no value"
            bed.pubs[name].publish(Float64(data=float(value)))
            spec = c.topic(name)
            return True, f"{name} = {value:g} {spec.unit} sent to {bed_ns}"
        if action in ("pause", "resume"):
            req = srv_class(c.PAUSE_SERVICE).Request(data=action == "pause")
            return self._call(bed.clients[PAUSE_SERVICE], req, bed_ns, PAUSE_SERVICE)
        if action == "reset":
            req = srv_class(c.RESET_SERVICE).Request()
            return self._call(bed.clients[RESET_SERVICE], req, bed_ns, RESET_SERVICE)
        return False, f"unknown action {action}"

    def _call(self, client: Any, request: Any, bed_ns: str, service: str) -> tuple[bool, str]:
        if not client.wait_for_service(timeout_sec=2.0):
            return False, f"{resolve(bed_ns, service)}: service not available"
        future = client.call_async(request)
        deadline = time.monotonic() + SERVICE_TIMEOUT_S
        while not future.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not future.done():
            future.cancel()
            return False, f"{resolve(bed_ns, service)}: no answer in {SERVICE_TIMEOUT_S:g} s"
        resp = future.result()
        return bool(resp.success), str(resp.message) or ("ok" if resp.success else "failed")


def _sim_ns(state: BedState) -> int | None:
    t = state.sim_time_s
    return None if t is None else int(round(t * 1e9))
