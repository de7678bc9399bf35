"""The patient's interface contract, written once (no rclpy import).

Every topic (name, message type, QoS, unit, range, direction), every node
parameter (name, type, default, range, description, when it applies) and
every command range is defined here.  The patient node builds its rclpy
QoS profiles and parameter declarations from it, the recorder its topic
tables and rosbag2 QoS, the CLI its parameter-file filter, and a test
checks the README tables against it.

Rules stated here and nowhere else:

* **Numbers**: a parameter of type ``double`` accepts a YAML/ROS integer
  (``2`` -> ``2.0``) and a numeric string (``2e6``, which YAML 1.1 and rcl
  read as text) and is stored as a double; ``bool`` accepts only
  ``true``/``false``; ``string`` only text.
* **Commands** (``cpap_pressure``, ``larynx_resistance``) are accepted from
  any reliable publisher: default QoS (volatile) and latched
  (transient_local) alike.  A latched publisher's last value also reaches a
  patient that starts or resets later.
* **Clocks**: a patient in the root namespace publishes ``/clock``; a
  patient in a namespace (``/bed1``) publishes ``/bed1/clock`` so several
  beds never fight over one clock.  A ``use_sim_time`` node of that bed
  remaps ``/clock:=/bed1/clock`` (the launch files do), or each bed runs in
  its own ``ROS_DOMAIN_ID`` (what ``preterm-lung trial`` does).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
from preterm_lung_sim.model.ranges import CPAP_PRESSURE, LARYNX_RESISTANCE, Range

# ----------------------------------------------------------------------- QoS


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile as plain data (rosbag2 / ``ros2 topic info -v`` names)."""

    reliability: str  # "reliable" | "best_effort"
    durability: str  # "volatile" | "transient_local"
    depth: int
    why: str
    history: str = "keep_last"


STREAM_QOS = QosSpec("reliable", "volatile", 100,
                     "a patient faster than real time does not drop samples for a subscriber "
                     "that keeps up on average")
BREATH_QOS = QosSpec("reliable", "volatile", 100,
                     "every breath reaches a controller that keeps up on average; "
                     "`echo --once` shows the next breath, not an old one")
COMMAND_QOS = QosSpec("reliable", "transient_local", 1,
                      "latched: a patient started or reset later gets the last setting; the "
                      "patient also listens with a volatile reader, so default-QoS publishers "
                      "work")
COMMAND_VOLATILE_QOS = QosSpec("reliable", "volatile", 10,
                               "the patient's second command reader: matches default-QoS "
                               "(volatile) publishers")
CLOCK_QOS = QosSpec("best_effort", "volatile", 1,
                    "as rclcpp ClockQoS and rclpy's TimeSource subscription")
DIAGNOSTICS_QOS = QosSpec("reliable", "volatile", 10, "ROS default")
ACK_QOS = QosSpec("reliable", "volatile", 100,
                  "lockstep acknowledgements; default QoS publishers match")
WAVEFORM_QOS = QosSpec("reliable", "volatile", 10, "one message per breath")


# -------------------------------------------------------------------- topics


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the patient.  ``name`` is relative unless it starts with '/'."""

    name: str
    msg_type: str
    qos: QosSpec
    direction: str  # "out" (patient publishes) | "in" (patient subscribes) | "device" (the
    #                 trial's sensor node publishes it from the patient's breath_waveform)
    description: str
    unit: str = ""
    value_range: tuple[float, float] | None = None
    rate: str = ""
    sample_column: str = ""  # Float64 streams: the SAMPLE_COLUMNS entry they carry

    @property
    def recorded_name(self) -> str:
        """Name in a root-namespace recording (``/state``, ``/clock``)."""
        return self.name if self.name.startswith("/") else "/" + self.name


FLOAT64 = "std_msgs/msg/Float64"
UINT32 = "std_msgs/msg/UInt32"
RESPIRATORY_STATE = "preterm_lung_msgs/msg/RespiratoryState"
BREATH_METRICS = "preterm_lung_msgs/msg/BreathMetrics"
BREATH_WAVEFORM = "preterm_lung_msgs/msg/BreathWaveform"
DEVICE_BREATH = "preterm_lung_msgs/msg/DeviceBreath"
CLOCK = "rosgraph_msgs/msg/Clock"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"

_SAMPLES = "every sample (publish_rate_hz, simulated time) in publish_mode samples"

TOPICS: tuple[TopicSpec, ...] = (
    TopicSpec("alveolar_pressure", FLOAT64, STREAM_QOS, "out", "alveolar pressure P_A",
              "cmH2O", rate=_SAMPLES, sample_column="p_a_cmh2o"),
    TopicSpec("pleural_pressure", FLOAT64, STREAM_QOS, "out", "pleural pressure P_pl",
              "cmH2O", rate=_SAMPLES, sample_column="p_pl_cmh2o"),
    TopicSpec("flow", FLOAT64, STREAM_QOS, "out", "airway-opening flow (+ = inspiration)",
              "ml/s", rate=_SAMPLES, sample_column="flow_ml_s"),
    TopicSpec("volume", FLOAT64, STREAM_QOS, "out", "total lung volume V", "ml",
              rate=_SAMPLES, sample_column="volume_ml"),
    TopicSpec("state", RESPIRATORY_STATE, STREAM_QOS, "out", "every model output of one sample",
              "fields carry their unit", rate=_SAMPLES),
    TopicSpec("breath", BREATH_METRICS, BREATH_QOS, "out", "metrics of each completed breath",
              "fields carry their unit", rate="every breath"),
    TopicSpec("breath_waveform", BREATH_WAVEFORM, WAVEFORM_QOS, "out",
              "the sampled waveforms of each breath as arrays (publish_mode breaths with "
              "breath_waveforms)", "fields carry their unit", rate="every breath"),
    TopicSpec("clock", CLOCK, CLOCK_QOS, "out",
              "simulated time; /clock in the root namespace, <ns>/clock in a namespace",
              "s", rate="every sample, at most clock_max_rate_hz per wall second; "
              "once per breath in publish_mode breaths"),
    TopicSpec("/diagnostics", DIAGNOSTIC_ARRAY, DIAGNOSTICS_QOS, "out",
              "status (OK/WARN/ERROR) and counters", rate="1 Hz wall and on events"),
    TopicSpec("cpap_pressure", FLOAT64, COMMAND_QOS, "in",
              "airway-opening pressure P_ao (CPAP)", CPAP_PRESSURE.unit,
              (CPAP_PRESSURE.low, CPAP_PRESSURE.high), rate="when changed"),
    TopicSpec("larynx_resistance", FLOAT64, COMMAND_QOS, "in",
              "expiratory laminar upper-airway resistance R_u,m (20 normal, 200 braking)",
              LARYNX_RESISTANCE.unit, (LARYNX_RESISTANCE.low, LARYNX_RESISTANCE.high),
              rate="when changed"),
    TopicSpec("breath_ack", UINT32, ACK_QOS, "in",
              "lockstep: the index of the last breath a controller has handled",
              rate="every breath (controller)"),
    TopicSpec("device_breath", DEVICE_BREATH, BREATH_QOS, "device",
              "what a CPAP device measures of each breath (prong pressure, generator flow with "
              "leak, noise and drift; preterm_lung_sim.sensors); published by the trial's "
              "sensor node, not the patient", "fields carry their unit",
              rate="every breath (observation device)"),
)

TOPIC_BY_NAME: dict[str, TopicSpec] = {t.name.lstrip("/"): t for t in TOPICS}
STREAM_TOPICS: tuple[str, ...] = tuple(t.name for t in TOPICS if t.qos is STREAM_QOS)
FLOAT_STREAMS: dict[str, str] = {t.name: t.sample_column for t in TOPICS if t.sample_column}
COMMAND_TOPICS: tuple[str, ...] = tuple(t.name for t in TOPICS if t.qos is COMMAND_QOS)
#: What a recording of the patient holds by default (the node's ``record_path``, the
#: recorder node and ``simulate --record``), as root-namespace names, in this order:
#: every output of publish_mode samples, the commands, the clock and the diagnostics.
RECORDED_TOPICS: dict[str, str] = {
    t.recorded_name: t.msg_type for t in TOPICS
    if t.name not in ("breath_ack", "breath_waveform")
    and (t.direction == "out" or t.qos is COMMAND_QOS)}
STATE_FIELDS: tuple[str, ...] = SAMPLE_COLUMNS[2:]


def topic(name: str) -> TopicSpec:
    """The spec of a topic by its (last) name: ``state``, ``/bed1/state``, ``/clock``."""
    key = name.rstrip("/").rsplit("/", 1)[-1]
    try:
        return TOPIC_BY_NAME[key]
    except KeyError:
        raise KeyError(f"'{name}' is not a patient topic") from None


def clock_topic(namespace: str) -> str:
    """The clock rule: ``/clock`` in the root namespace, ``<ns>/clock`` otherwise."""
    ns = namespace.rstrip("/")
    return "/clock" if ns in ("", "/") else f"{ns}/clock"


# ------------------------------------------------------------------ services


@dataclass(frozen=True)
class ServiceSpec:
    """One service of the patient node (relative name: ``/bed1/reset`` in a namespace)."""

    name: str
    srv_type: str
    description: str


TRIGGER = "std_srvs/srv/Trigger"
SET_BOOL = "std_srvs/srv/SetBool"
RESET_SERVICE = ServiceSpec(
    "reset", TRIGGER, "a new run of the same scenario from t = 0 (the published time keeps "
    "increasing, breath_index restarts at 0); staged model parameters apply")
PAUSE_SERVICE = ServiceSpec(
    "pause", SET_BOOL, "data: true pauses the simulation, false resumes it (and starts a "
    "start_paused patient); logged with the exact simulated time")
SERVICES: tuple[ServiceSpec, ...] = (RESET_SERVICE, PAUSE_SERVICE)


# ---------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ParamSpec:
    """A node parameter: type is 'double', 'integer', 'bool', 'string' or 'choice'."""

    name: str
    type: str
    default: Any
    description: str
    low: float = -math.inf
    high: float = math.inf
    low_open: bool = False
    choices: tuple[str, ...] = ()
    start_only: bool = False

    @property
    def range(self) -> Range:
        """The allowed values as the model's one range type."""
        if self.type == "double":
            return Range(self.low, self.high, low_open=self.low_open)
        if self.type == "integer":
            return Range(self.low, self.high, low_open=self.low_open, kind="int")
        if self.type == "choice":
            return Range.choice(*self.choices)
        if self.type == "bool":
            return Range.boolean()
        return Range(kind="choice")  # text: checked below

    def allowed(self) -> str:
        """The allowed values as text: ``[0, 1e+06]``, ``(0, 1]``, ``one of a, b``."""
        return "text" if self.type == "string" else self.range.describe()

    def check(self, value: Any) -> Any:
        """Validate and coerce ``value``; ParameterError naming the parameter otherwise.

        A double also accepts an integer and a numeric string (``2e6``, see above).
        """
        name = f"parameter '{self.name}'"
        if self.type in ("string", "choice") and not isinstance(value, str):
            raise ParameterError(f"{name} = {value!r}: must be text")
        if self.type == "string":
            return value
        if self.type == "double" and isinstance(value, str):  # '2e6': a number as text
            number = to_number(value)
            return self.range.check(name, value if number is None else number)
        return self.range.check(name, value)


def to_number(value: Any) -> float | None:
    """A double from an int, a float or a numeric string ('2e6'); None otherwise."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


#: Samples one chunk may hold (publish_rate_hz * chunk_s): bounds the buffers.
MAX_SAMPLES_PER_CHUNK = 100_000

#: The controller's decision period (issue 16), one spec for the patient and the
#: controllers: the controller decides, and a patient in lockstep holds for its
#: breath_ack, only after the breaths with breath_index % N == N - 1 (the in-process
#: loop ``control.loop.run_policy`` calls the controller on the same breaths).
DECISION_EVERY_BREATHS = ParamSpec(
    "decision_every_breaths", "integer", 1,
    "lockstep decision period N: the controller decides (and the patient waits for its "
    "breath_ack) only after every N-th breath (breath_index % N = N - 1); give the "
    "controller the same N", 1, 1000, start_only=True)

#: An infant's seed (device noise and leak episodes; the same in every arm of a trial):
#: the policy node's and the trial sensor node's ``seed``, the trial device's
#: ``noise_seed`` and ``preterm-lung trial --noise-seed``.
INFANT_SEED = ParamSpec("seed", "integer", 0, "the infant's seed (device noise, leak)",
                        0, 2**31 - 1, start_only=True)


def is_decision_breath(breath_index: int, every: int) -> bool:
    """The controller decides on this breath: ``breath_index % every == every - 1``."""
    return (int(breath_index) + 1) % every == 0

PATIENT_NODE_NAME = "patient"
#: The bedside view's node (``preterm-lung monitor``): it reads every topic, ``breath``
#: included, so a device trial does not count it as a controller reading the truth.
MONITOR_NODE_NAME = "monitor"
PATIENT_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("real_time_factor", "double", 1.0,
              "simulated/wall speed; 0 = as fast as possible", 0.0, 1e6),
    ParamSpec("publish_rate_hz", "double", 100.0,
              "sample rate of the streams in simulated time", 0.0, 10000.0, low_open=True),
    ParamSpec("chunk_s", "double", 0.01,
              "simulated seconds integrated per loop iteration (command granularity)",
              1e-4, 60.0),
    ParamSpec("stop_on_failure", "bool", False,
              "stop integrating at the failure criterion (the node keeps serving)"),
    ParamSpec("clock_max_rate_hz", "double", 500.0,
              "wall-clock cap of clock messages (0 = one per sample)", 0.0, 1e6),
    ParamSpec("breath_sync", "bool", False,
              "lockstep: after each breath, hold until a breath_ack for it arrives (only while "
              "some node publishes breath_ack)"),
    ParamSpec("breath_sync_timeout_s", "double", 1.0,
              "wall seconds to wait for an ack; then warn and run free until the next ack",
              0.001, 3600.0),
    ParamSpec("breath_sync_start_timeout_s", "double", 10.0,
              "lockstep: wall seconds breath 0 (after start or reset) waits for a ready "
              "controller (its breath_ack publisher seen and its breath reader matched); "
              "then it starts without and warns", 0.0, 3600.0),
    DECISION_EVERY_BREATHS,
    ParamSpec("horizon_h", "double", 0.0,
              "stop integrating at this simulated time (0 = the scenario's horizon, or none)",
              0.0, 10000.0),
    ParamSpec("scenario", "string", "",
              "a preset (high_cw), a Table 5 row (s11) or a scenario YAML path ('' = defaults)",
              start_only=True),
    ParamSpec("preset", "string", "",
              "a Table 3 preset as the base (config/<preset>.yaml); alternative to scenario",
              start_only=True),
    ParamSpec("publish_mode", "choice", "samples",
              "samples: every stream at publish_rate_hz; breaths: only breath (+ waveforms), "
              "clock once per breath (fast)", choices=("samples", "breaths"), start_only=True),
    ParamSpec("breath_waveforms", "bool", False,
              "with publish_mode breaths: one breath_waveform message per breath",
              start_only=True),
    ParamSpec("record_path", "string", "",
              "write everything published + the commands applied to this rosbag2 MCAP "
              "directory", start_only=True),
    ParamSpec("publish_clock", "bool", True, "publish simulated time on the clock topic",
              start_only=True),
    ParamSpec("start_paused", "bool", False, "resume with the pause service (data: false)",
              start_only=True),
)
PATIENT_PARAM_BY_NAME: dict[str, ParamSpec] = {p.name: p for p in PATIENT_PARAMETERS}

CONTROLLER_NODE_NAME = "cpap_controller"
#: The paper's rule, one spec for the cpap_controller node and the threshold policy
#: (``control.policies``): the trigger level and the CPAP it applies.
TRIGGER_FREC = ParamSpec("trigger_frec", "double", 0.9,
                         "apply CPAP the first time F_rec,EI falls below this", 0.0, 1.0,
                         low_open=True)
CPAP_LEVEL = ParamSpec("cpap_pressure_cmh2o", "double", 5.0, "the CPAP level applied (cmH2O)",
                       CPAP_PRESSURE.low, CPAP_PRESSURE.high)
CONTROLLER_PARAMETERS: tuple[ParamSpec, ...] = (TRIGGER_FREC, CPAP_LEVEL)

#: Parameters every rclpy node has (``ros2 param dump`` writes them); accepted, not ours.
STANDARD_PARAMETERS = frozenset({"use_sim_time", "start_type_description_service"})
STANDARD_PREFIXES = ("qos_overrides.",)


def is_standard(name: str) -> bool:
    """A parameter that rclpy itself declares."""
    return name in STANDARD_PARAMETERS or name.startswith(STANDARD_PREFIXES)


def check_standard(name: str, value: Any) -> None:
    """rclpy's own parameters keep their types (``use_sim_time:=maybe`` is an error)."""
    if name in STANDARD_PARAMETERS and not isinstance(value, bool):
        raise ParameterError(f"parameter '{name}' = {value!r}: must be true or false")


def split_parameters(flat: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Flat parameters -> (model parameters, node parameters); standard ones dropped."""
    model: dict[str, Any] = {}
    node: dict[str, Any] = {}
    for name, value in flat.items():
        if is_standard(name):
            check_standard(name, value)
            continue
        if name in PATIENT_PARAM_BY_NAME:
            node[name] = value
        else:
            model[name] = value
    return model, node


def check_chunk_buffers(publish_rate_hz: float, chunk_s: float) -> None:
    """Reject combinations whose per-chunk sample buffer would be unreasonably large."""
    n = publish_rate_hz * chunk_s
    if n > MAX_SAMPLES_PER_CHUNK:
        raise ParameterError(
            f"parameters 'publish_rate_hz' x 'chunk_s' = {publish_rate_hz:g} x {chunk_s:g} = "
            f"{n:g} samples per chunk is above the allowed {MAX_SAMPLES_PER_CHUNK}")


def markdown_tables() -> str:
    """The README's topic and parameter tables, generated from this module."""
    lines = ["| topic | type | dir | QoS (reliability, durability, depth) | unit / range | rate |",
             "|---|---|---|---|---|---|"]
    for t in TOPICS:
        unit = t.unit + (f" [{t.value_range[0]:g}, {t.value_range[1]:g}]"
                         if t.value_range else "")
        q = t.qos
        lines.append(f"| `{t.name}` | {t.msg_type.split('/')[-1]} | {t.direction} | "
                     f"{q.reliability}, {q.durability}, {q.depth}: {q.why} | {unit} | {t.rate} |")
    lines += ["", "| service | type | |", "|---|---|---|"]
    lines += [f"| `{v.name}` | {v.srv_type.split('/')[-1]} | {v.description} |" for v in SERVICES]
    lines += ["", "| parameter | default | allowed | |", "|---|---|---|---|"]
    for p in PATIENT_PARAMETERS:
        default = str(p.default).lower() if isinstance(p.default, bool) else (
            p.default if p.default != "" else '""')
        allowed = p.allowed() if p.type in ("double", "integer", "choice") else p.type
        when = "start only" if p.start_only else "run time"
        lines.append(f"| `{p.name}` | `{default}` | {allowed} | {p.description} ({when}) |")
    return "\n".join(lines)
