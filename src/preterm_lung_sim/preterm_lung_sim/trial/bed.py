"""One bed of a controller trial: a patient process, a controller process, a monitor.

Each bed runs in its own ``ROS_DOMAIN_ID`` (LOCALHOST discovery), so beds
never share ``/clock`` and the controller needs no namespace or remapping.
Sequence (:meth:`Bed.run`):

1. a monitor node (an rclpy context in the trial process, on the bed's
   domain) checks that the domain is empty;
2. the patient starts paused (``start_paused:=true``), recording to MCAP,
   ``stop_on_failure:=true``, ``breath_sync:=true`` in lockstep mode
   (``real_time_factor:=0``) or at ``--rtf`` free-running; with a decision
   period N (``BedConfig.decision_every_breaths``) patient and controller both get
   ``-p decision_every_breaths:=N``;
3. the controller command starts with ``--ros-args -p use_sim_time:=true``
   and the scenario's controller parameters appended;
4. *ready* = a publisher on ``cpap_pressure``, ``larynx_resistance`` or
   ``breath_ack`` is in the graph; a controller that publishes
   ``breath_ack`` is waited for until the patient itself reports it
   (diagnostics ``breath_ack_publishers``), so lockstep holds from breath 0;
5. the monitor resumes the patient (``pause`` service) and watches
   ``/diagnostics`` and both processes until failure, the horizon, a fault,
   a wall-clock limit or a stop request;
6. both process groups get SIGINT (the patient finalises its bag), then
   SIGKILL if needed.

With ``observation="device"`` the patient also publishes ``breath_waveform``
and the trial's sensor node (:mod:`.sensor_node`, seeded with ``seed``) turns
each into ``device_breath``; a controller that subscribes to ``breath`` (the
model's truth) in such a bed is the fault ``controller_reads_truth``.

Faults (the bed is marked, the trial goes on): the controller exits before
it is ready or never becomes ready (``controller_not_ready``), exits or
crashes mid-run (``controller_exited``, with the exit code / signal and the
simulated time), the patient does not start or dies, the wall-clock limit.
Scoring reads the bag afterwards (:mod:`.score`).
"""

from __future__ import annotations

import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import rclpy
import rclpy.signals
import yaml
from rclpy.executors import SingleThreadedExecutor

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.nodes import _qos

from .suite import TrialScenario

PACKAGE = "preterm_lung_sim"
POLL_S = 0.05
COMMAND_TOPICS = ("/cpap_pressure", "/larynx_resistance")
ACK_TOPIC = "/breath_ack"
DEVICE_PREFIX = "/_device"
DEVICE_TOPICS = ("breath", "cpap_pressure", "larynx_resistance", "breath_ack")
OUTPUT_TOPICS = ("/breath", "/breath_waveform", "/state", "/alveolar_pressure",
                 "/pleural_pressure", "/flow", "/volume")
STALE_WAIT_S = 25.0  # wall: for nodes left in a bed's domain to disappear
SUBSCRIPTION_GRACE_S = 5.0  # wall: a command publisher but no reader of the patient yet


class TrialError(RuntimeError):
    """A user-facing trial problem (bad command, unknown package): one line, exit 2."""


def package_executable(package: str, executable: str) -> Path:
    """Resolve ``ros2 run PACKAGE EXECUTABLE`` as ros2cli does (ament index prefix)."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError as exc:
        raise TrialError(f"--ros-run needs ament_index_python ({exc})") from None
    try:
        prefix = get_package_prefix(package)
    except (PackageNotFoundError, ValueError):
        raise TrialError(f"--ros-run: package '{package}' not found in the ament index "
                         "(AMENT_PREFIX_PATH; source the workspace)") from None
    path = Path(prefix) / "lib" / package / executable
    if not (path.is_file() and os.access(path, os.X_OK)):
        raise TrialError(f"--ros-run: no executable '{executable}' in {path.parent}")
    return path


@dataclass(frozen=True)
class ControllerSpec:
    """A controller under test or a reference: a label and a command line."""

    label: str
    argv: tuple[str, ...]
    reference: bool = False

    @staticmethod
    def from_command(label: str, command: str, reference: bool = False) -> ControllerSpec:
        argv = tuple(shlex.split(command))
        if not argv:
            raise TrialError("--controller: empty command")
        return ControllerSpec(label, argv, reference)

    def display(self) -> str:
        return shlex.join(self.argv)


@dataclass(frozen=True)
class BedConfig:
    """How beds run (shared by every bed of a trial)."""

    mode: str = "lockstep"  # lockstep | free
    rtf: float = 0.0  # free mode real-time factor (0 = as fast as possible)
    start_timeout_s: float = 60.0  # wall: patient / controller readiness
    max_wall_s: float = 3600.0  # wall limit per bed
    ack_timeout_s: float = 5.0  # patient's breath_sync_timeout_s
    publish_mode: str = "breaths"  # the patient's publish_mode: breaths | samples
    breath_waveforms: bool = False  # breaths mode: also one breath_waveform per breath
    device: dict[str, float] = field(default_factory=dict)  # trial_device parameters ({} = off)
    observation: str = "truth"  # truth | device (the sensor node publishes device_breath)
    sensor: dict[str, Any] = field(default_factory=dict)  # sensors.SENSOR_PARAMETERS overrides
    seed: int = 0  # the sensor node's seed (device noise, leak episodes)
    die_with_parent: bool = False  # Linux: the bed's processes get SIGTERM if the trial dies
    decision_every_breaths: int = 1  # lockstep decision period N (patient and controller)

    @property
    def device_on(self) -> bool:
        return any(v for k, v in self.device.items() if k != "noise_seed")
    env: dict[str, str] | None = None


@dataclass
class Fault:
    """What went wrong in a bed, and when."""

    kind: str
    detail: str
    sim_time_s: float | None
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "detail": self.detail, "sim_time_s": self.sim_time_s}


@dataclass
class BedResult:
    """Outcome of one bed (scored later from ``bag``)."""

    scenario: str
    controller: str
    bed_dir: Path
    bag: Path
    domain_id: int
    status: str = "pending"  # failed | horizon | fault | interrupted | not_run
    fault: Fault | None = None
    notes: list[str] = field(default_factory=list)  # deterministic (part of the scorecard)
    wall_notes: list[str] = field(default_factory=list)  # wall-clock dependent (timing)
    wall_s: float = 0.0
    sim_s: float = 0.0
    lockstep: bool = False
    controller_exit: int | None = None
    pids: list[int] = field(default_factory=list)  # patient, controller (process group ids)


def child_env(base: dict[str, str] | None, domain_id: int) -> dict[str, str]:
    """Environment of a bed's processes: LOCALHOST discovery, the bed's domain."""
    env = dict(base if base is not None else os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(domain_id)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def truth_readers(endpoints: Any) -> list[str]:
    """Node names among ``breath``'s subscription endpoints (rclpy ``TopicEndpointInfo``),
    without the bedside view (``contract.MONITOR_NODE_NAME``), which reads every topic and
    is not the controller: a monitor opened on a device trial's bed is not a fault."""
    return sorted({e.node_name for e in endpoints if e.node_name != c.MONITOR_NODE_NAME})


class Monitor:
    """The trial's view of one bed's domain: /diagnostics, the graph, ``pause``."""

    def __init__(self, domain_id: int, name: str = "trial_monitor") -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from std_srvs.srv import SetBool


        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"{name}_{domain_id}", context=self.context,
                                      start_parameter_services=False, enable_rosout=False)
        self.diag: dict[str, str] = {}
        self.diag_message = ""
        self.diag_level = 0
        self.diag_count = 0
        self._lock = threading.Lock()
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                      _qos.DIAGNOSTICS_QOS)
        self.pause_client = self.node.create_client(SetBool, "/" + c.PAUSE_SERVICE.name)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True,
                                        name=f"monitor-{domain_id}")
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - context shut down under us
                if self._stop.is_set():
                    return

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if not status.hardware_id.startswith("virtual_preterm_patient"):
                continue
            with self._lock:
                self.diag = {kv.key: kv.value for kv in status.values}
                self.diag_message = status.message
                self.diag_level = int.from_bytes(status.level, "little") \
                    if isinstance(status.level, bytes) else int(status.level)
                self.diag_count += 1

    def snapshot(self) -> tuple[dict[str, str], str, int]:
        with self._lock:
            return dict(self.diag), self.diag_message, self.diag_count

    def foreign_nodes(self) -> list[str]:
        """Nodes in the domain other than this monitor."""
        own = self.node.get_name()
        return sorted(n for n, _ in self.node.get_node_names_and_namespaces() if n != own)

    def publishers(self, topic: str) -> int:
        return int(self.node.count_publishers(topic))

    def subscribers(self, topic: str) -> int:
        return int(self.node.count_subscribers(topic))

    def truth_readers(self) -> list[str]:
        """The nodes reading ``breath`` (the model's truth), the bedside view excepted."""
        return truth_readers(self.node.get_subscriptions_info_by_topic("/breath"))

    def resume(self, timeout_s: float) -> bool:
        """Call ``pause`` with false; True once the patient answered."""
        from std_srvs.srv import SetBool

        if not self.pause_client.wait_for_service(timeout_sec=timeout_s):
            return False
        future = self.pause_client.call_async(SetBool.Request(data=False))
        end = time.monotonic() + timeout_s
        while not future.done() and time.monotonic() < end:
            time.sleep(POLL_S)
        return bool(future.done() and future.result() is not None
                    and future.result().success)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        try:
            self.executor.shutdown(timeout_sec=1.0)
            self.node.destroy_node()
        finally:
            self.context.try_shutdown()


def _sim_time(diag: dict[str, str]) -> float | None:
    try:
        return float(diag["sim_time_s"])
    except (KeyError, ValueError):
        return None


def _describe_exit(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class Bed:
    """Run one (scenario, controller) pair; see the module docstring."""

    def __init__(self, scenario: TrialScenario, controller: ControllerSpec, bed_dir: Path,
                 domain_id: int, config: BedConfig, patient_exe: Path,
                 stop: threading.Event, on_progress: Callable[[float], None] | None = None,
                 ) -> None:
        self.scenario = scenario
        self.controller = controller
        self.dir = bed_dir
        self.domain_id = domain_id
        self.config = config
        self.patient_exe = patient_exe
        self.stop = stop
        self.on_progress = on_progress
        self.procs: list[subprocess.Popen[bytes]] = []
        self.t0 = time.monotonic()

    # ------------------------------------------------------------- processes
    def _start(self, argv: list[str], log_name: str,
               env: dict[str, str] | None = None) -> subprocess.Popen[bytes]:
        log = open(self.dir / log_name, "wb")  # noqa: SIM115 - closed with the bed
        try:
            proc = subprocess.Popen(argv, env={**child_env(self.config.env, self.domain_id),
                                               **(env or {})},
                                    stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, start_new_session=True,
                                    preexec_fn=_die_with_parent() if self.config.die_with_parent
                                    else None)
        except OSError as exc:
            log.close()
            raise TrialError(f"cannot start {argv[0]}: {exc.strerror or exc}") from None
        self._logs.append(log)
        self.procs.append(proc)
        return proc

    def _stop_all(self) -> None:
        """SIGINT every group (controller first), then SIGKILL what is left."""
        for proc in reversed(self.procs):
            _signal_group(proc, signal.SIGINT)
        deadline = time.monotonic() + 15.0
        for proc in reversed(self.procs):
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for proc in self.procs:
            _signal_group(proc, signal.SIGKILL)
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                pass
        for log in self._logs:
            log.close()

    def patient_argv(self, bag: Path) -> list[str]:
        """The patient: the scenario as a scenario YAML (the node's resolver), paused."""
        scenario_file = self.dir / "scenario.yaml"
        scenario_file.write_text(yaml.safe_dump(self.scenario.scenario_mapping(),
                                                sort_keys=False))
        lockstep = self.config.mode == "lockstep"
        rtf = 0.0 if lockstep else self.config.rtf
        argv = [str(self.patient_exe), "--ros-args", "-p", f"scenario:={scenario_file}",
                "-p", f"real_time_factor:={rtf}", "-p", "stop_on_failure:=true",
                "-p", f"breath_sync:={'true' if lockstep else 'false'}",
                "-p", f"breath_sync_timeout_s:={self.config.ack_timeout_s}",
                "-p", f"publish_mode:={self.config.publish_mode}",
                "-p", "start_paused:=true", "-p", f"record_path:={bag}"]
        if self.config.breath_waveforms or self.config.observation == "device":
            argv += ["-p", "breath_waveforms:=true"]
        if self.config.decision_every_breaths != 1:
            argv += ["-p", f"decision_every_breaths:={int(self.config.decision_every_breaths)}"]
        if self.config.device_on:  # the device node sits between patient and controller
            for name in DEVICE_TOPICS:
                argv += ["-r", f"{name}:={DEVICE_PREFIX}/{name}"]
        return argv

    def patient_env(self) -> dict[str, str]:
        """Lockstep in breaths mode: the patient publishes synchronously (Fast DDS).

        Its own default (ASYNCHRONOUS: a writer thread sends) pays off for the 100 Hz
        streams; one breath per round trip reaches the controller ~0.1 ms sooner
        without the hand-off (docs/trials.md, "Speed of a ROS arm")."""
        base = self.config.env if self.config.env is not None else os.environ
        if self.config.mode != "lockstep" or self.config.publish_mode != "breaths" \
                or "RMW_FASTRTPS_PUBLICATION_MODE" in base:
            return {}
        return {"RMW_FASTRTPS_PUBLICATION_MODE": "SYNCHRONOUS"}

    def device_argv(self) -> list[str]:
        argv = [sys.executable, "-m", "preterm_lung_sim.trial.device_node", "--ros-args"]
        for name, value in self.config.device.items():
            argv += ["-p", f"{name}:={float(value)!r}"]
        return argv

    def sensor_argv(self) -> list[str]:
        argv = [sys.executable, "-m", "preterm_lung_sim.trial.sensor_node", "--ros-args",
                "-p", f"seed:={int(self.config.seed)}"]
        for name, value in self.config.sensor.items():
            text = str(value).lower() if isinstance(value, bool) else repr(float(value))
            argv += ["-p", f"{name}:={text}"]
        return argv

    def controller_argv(self) -> list[str]:
        extra = ["--ros-args", "-p", "use_sim_time:=true"]
        if self.config.decision_every_breaths != 1:  # the same N as the patient's
            extra += ["-p", f"decision_every_breaths:={int(self.config.decision_every_breaths)}"]
        for name, value in self.scenario.controller_parameters.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            extra += ["-p", f"{name}:={text}"]
        return [*self.controller.argv, *extra]

    # ------------------------------------------------------------------- run
    def run(self) -> BedResult:
        self.dir.mkdir(parents=True, exist_ok=True)
        bag = self.dir / "bag"
        result = BedResult(self.scenario.name, self.controller.label, self.dir, bag,
                           self.domain_id)
        self._logs: list[Any] = []
        monitor: Monitor | None = None
        self.t0 = time.monotonic()
        try:
            monitor = Monitor(self.domain_id)
            self._run(monitor, result, bag)
        finally:
            self._stop_all()
            if monitor is not None:
                monitor.close()
            result.wall_s = time.monotonic() - self.t0
            result.pids = [p.pid for p in self.procs]
            for proc in self.procs[1:2]:
                result.controller_exit = proc.returncode
        return result

    def _fault(self, result: BedResult, kind: str, detail: str, sim: float | None) -> None:
        result.status = "fault"
        result.fault = Fault(kind, detail, sim, time.monotonic() - self.t0)

    def _run(self, monitor: Monitor, result: BedResult, bag: Path) -> None:
        cfg = self.config
        # an unrelated participant (a stale node, another user) would confuse readiness
        # (e.g. a crashed controller's participant until its DDS lease expires): wait a bit
        end = time.monotonic() + STALE_WAIT_S
        while monitor.foreign_nodes() and time.monotonic() < end and not self.stop.is_set():
            time.sleep(0.1)
        foreign = monitor.foreign_nodes()
        if foreign:
            result.wall_notes.append(f"domain {self.domain_id} still had nodes {foreign}")
        patient = self._start(self.patient_argv(bag), "patient.log", self.patient_env())
        try:  # started together: the patient waits paused, both import in parallel
            ctrl = self._start(self.controller_argv(), "controller.log")
        except TrialError as exc:
            self._fault(result, "controller_not_started", str(exc), 0.0)
            return
        device = None
        if cfg.device_on:
            device = self._start(self.device_argv(), "device.log")
        elif cfg.observation == "device":
            device = self._start(self.sensor_argv(), "sensor.log")
        if not self._wait(lambda: monitor.snapshot()[2] > 0, cfg.start_timeout_s, [patient]):
            if self.stop.is_set():
                result.status = "interrupted"
                return
            why = (_describe_exit(patient.returncode) if patient.poll() is not None
                   else f"no diagnostics within {cfg.start_timeout_s:g} s")
            self._fault(result, "patient_not_started", f"patient did not start: {why} "
                        f"(see {self.dir.name}/patient.log)", None)
            return

        if device is not None and cfg.device_on and not self._wait(
                lambda: monitor.subscribers(f"{DEVICE_PREFIX}/breath") > 0
                and monitor.publishers("/breath") > 0, cfg.start_timeout_s, [patient, device]):
            self._fault(result, "device_not_started", "the device node did not start "
                        f"(see {self.dir.name}/device.log)", None)
            return

        def has_pub() -> bool:
            return any(monitor.publishers(t) > 0 for t in (*COMMAND_TOPICS, ACK_TOPIC))

        if device is not None and cfg.observation == "device" and not self._wait(
                lambda: monitor.subscribers("/breath_waveform") > 0
                and monitor.publishers("/device_breath") > 0, cfg.start_timeout_s,
                [patient, device]):
            self._fault(result, "device_not_started", "the sensor node did not start "
                        f"(see {self.dir.name}/sensor.log)", None)
            return

        def has_sub() -> bool:
            topics = (*OUTPUT_TOPICS, "/device_breath") if cfg.observation == "device" \
                else OUTPUT_TOPICS
            return any(monitor.subscribers(t) > 0 for t in topics)

        if not self._wait(has_pub, cfg.start_timeout_s, [patient, ctrl]):
            if self.stop.is_set():
                result.status = "interrupted"
                return
            if ctrl.poll() is not None:
                self._fault(result, "controller_not_ready", "controller exited before it was "
                            f"ready ({_describe_exit(ctrl.returncode)}; see "
                            f"{self.dir.name}/controller.log)", 0.0)
            else:
                self._fault(result, "controller_not_ready", "controller never became ready: "
                            "no publisher on cpap_pressure, larynx_resistance or breath_ack "
                            f"within {cfg.start_timeout_s:g} s", 0.0)
            return
        # the patient's outputs are volatile: the controller's reader must exist before the
        # first breath.  A controller that reads none of them gets a short grace, then runs.
        if not self._wait(has_sub, SUBSCRIPTION_GRACE_S, [patient, ctrl]) \
                and ctrl.poll() is None and not self.stop.is_set():
            result.notes.append("the controller subscribes to none of the patient's topics "
                                "(open loop)")
        readers = monitor.truth_readers() if cfg.observation == "device" else []
        if readers:
            self._fault(result, "controller_reads_truth", "the controller subscribes to breath "
                        "(the model's truth: F_rec, c_F, ...) in a device trial; read only "
                        f"device_breath (node {', '.join(readers)})", 0.0)
            return
        lockstep = cfg.mode == "lockstep"
        acks = monitor.publishers(ACK_TOPIC) > 0
        if lockstep and acks:
            if not self._wait(lambda: int(monitor.snapshot()[0].get(
                    "breath_ack_publishers", "0") or 0) > 0, cfg.start_timeout_s,
                    [patient, ctrl]):
                self._fault(result, "controller_not_ready", "the patient did not see the "
                            "controller's breath_ack publisher", 0.0)
                return
        elif lockstep:
            result.notes.append("controller publishes no breath_ack: the patient ran free "
                                "(as fast as possible), so the result depends on the "
                                "controller's wall-clock latency; use the lockstep helper "
                                "(preterm_lung_sim.nodes.lockstep) for reproducible trials")
        result.lockstep = lockstep and acks
        if not monitor.resume(cfg.start_timeout_s):
            self._fault(result, "patient_not_started", "the patient's pause service did not "
                        "answer", 0.0)
            return
        self._watch(monitor, result, patient, ctrl, device)

    def _wait(self, predicate: Callable[[], bool], timeout_s: float,
              procs: list[subprocess.Popen[bytes]]) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if predicate():
                return True
            if self.stop.is_set() or any(p.poll() is not None for p in procs):
                return False
            time.sleep(POLL_S)
        return predicate()

    def _watch(self, monitor: Monitor, result: BedResult, patient: subprocess.Popen[bytes],
               ctrl: subprocess.Popen[bytes], device: subprocess.Popen[bytes] | None) -> None:
        horizon = self.scenario.horizon_s
        count = -1
        sim = 0.0
        lost_noted = False
        while True:
            diag, message, n = monitor.snapshot()
            if n != count:
                count = n
                sim = _sim_time(diag) or sim
                result.sim_s = sim
                if self.on_progress is not None:
                    self.on_progress(min(sim, horizon))
                if diag.get("failed") == "True" or "failure reached" in message:
                    result.status = "failed"
                    return
                if sim >= horizon or "horizon reached" in message:
                    result.status = "horizon"
                    return
                if diag.get("breath_sync", "").startswith("lost") and not lost_noted:
                    lost_noted = True
                    result.notes.append(f"lockstep lost at t = {sim:.1f} s: the controller "
                                        "stopped acknowledging breaths (hung or too slow)")
            if self.stop.is_set():
                result.status = "interrupted"
                return
            if patient.poll() is not None:
                self._fault(result, "patient_exited",
                            f"patient {_describe_exit(patient.returncode)} "
                            f"(see {self.dir.name}/patient.log)", sim)
                return
            if ctrl.poll() is not None:
                self._fault(result, "controller_exited",
                            f"controller {_describe_exit(ctrl.returncode)} at t = {sim:.1f} s "
                            f"(see {self.dir.name}/controller.log)", sim)
                return
            if device is not None and device.poll() is not None:
                self._fault(result, "device_exited",
                            f"device node {_describe_exit(device.returncode)} at t = {sim:.1f} s "
                            f"(see {self.dir.name}/device.log)", sim)
                return
            if time.monotonic() - self.t0 > self.config.max_wall_s:
                self._fault(result, "wall_limit", f"bed exceeded {self.config.max_wall_s:g} s "
                            f"wall at t = {sim:.1f} s", sim)
                return
            time.sleep(POLL_S)


def _die_with_parent() -> Callable[[], None] | None:
    """A preexec function: SIGTERM to the child when its parent dies (Linux
    PR_SET_PDEATHSIG), so a killed Dask worker leaves no patient or controller running.
    libc is loaded here, in the parent: the child (forked from a threaded worker) only
    makes the one call."""
    try:
        import ctypes

        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    term = int(signal.SIGTERM)

    def preexec() -> None:
        prctl(1, term)  # PR_SET_PDEATHSIG

    return preexec


def _signal_group(proc: subprocess.Popen[bytes], sig: int) -> None:
    try:
        os.killpg(proc.pid, sig)  # pgid == pid: start_new_session
    except (ProcessLookupError, PermissionError):
        pass
