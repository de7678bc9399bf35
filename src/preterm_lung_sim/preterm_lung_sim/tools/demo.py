"""``make demo``: the virtual patient and a CPAP controller, two processes over DDS.

Runs, as ``ros2 run`` would start them (``<prefix>/lib/preterm_lung_sim/<exe>``
found through the ament index):

* ``patient_node --ros-args --params-file config/high_cw.yaml
  -p real_time_factor:=0.0 -p stop_on_failure:=true -p breath_sync:=true
  -p record_path:=bags/demo-<ts>``
* ``cpap_controller_node --ros-args -p trigger_frec:=0.9 -p cpap_pressure_cmh2o:=5.0``

i.e. Table 5 simulation 11 (high C_w, CPAP 5 cmH2O once F_rec,EI < 0.9) closed
over DDS, as fast as possible, in lockstep (the patient holds after each breath
until the controller's ``breath_ack``, so the result does not depend on the
machine's latency), until the failure criterion (or
``--max-sim-hours``).  Everything runs with ``ROS_AUTOMATIC_DISCOVERY_RANGE=
LOCALHOST`` and a ``ROS_DOMAIN_ID`` on which no other patient is seen.  The
demo prints progress, then a summary (breaths, TTF beside the in-process batch
result, when CPAP was applied, wall time, achieved real-time factor, the
recording) and writes PNG plots of the recording next to it.

    python -m preterm_lung_sim.tools.demo [--trigger 0.95] [--rtf 0] [--max-sim-hours 3]

Then (unless ``--no-trial``) a controller trial: the closed-loop reference
``pi_controller`` against ``none``, ``fixed`` and ``threshold`` on the
``smoke`` suite, and where its report (HTML, Markdown, scorecard) is.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor

from preterm_lung_msgs.msg import BreathMetrics
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.nodes import _qos
from preterm_lung_sim.runner.engine import run_scenario
from preterm_lung_sim.trial import demo_trial

PACKAGE = "preterm_lung_sim"
PROGRESS_PERIOD_S = 2.0
START_TIMEOUT_S = 120.0


def repo_root() -> Path | None:
    """The checkout containing this file (None when installed elsewhere)."""
    for parent in Path(__file__).resolve().parents:
        if (parent / "config" / "high_cw.yaml").is_file() and (parent / "src").is_dir():
            return parent
    return None


def package_prefix() -> Path:
    """Install prefix of preterm_lung_sim from the ament index (as ``ros2 run``)."""
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        marker = Path(prefix) / "share/ament_index/resource_index/packages" / PACKAGE
        if prefix and marker.is_file():
            return Path(prefix)
    raise SystemExit("preterm_lung_sim is not in the ament index: build the workspace "
                     "(make setup) and source it (scripts/ros_env.sh or install/setup.bash)")


def executable(name: str) -> Path:
    exe = package_prefix() / "lib" / PACKAGE / name
    if not (exe.is_file() and os.access(exe, os.X_OK)):
        raise SystemExit(f"{exe} missing: rebuild the workspace (make setup)")
    return exe


def config_file(name: str) -> Path:
    """A preset: the installed share/ copy, else the checkout's config/."""
    installed = package_prefix() / "share" / PACKAGE / "config" / name
    if installed.is_file():
        return installed
    root = repo_root()
    if root is not None and (root / "config" / name).is_file():
        return root / "config" / name
    raise SystemExit(f"config {name} not found")


@dataclass
class Progress:
    """What the monitor node has seen (updated from its executor thread)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    breaths: int = 0
    last: Any = None
    failed: Any = None
    cpap_breath: Any = None
    diag: dict[str, str] = field(default_factory=dict)
    first_breath_wall: float | None = None


def domain_in_use(domain: int, seconds: float = 0.7) -> bool:
    """True if a patient or a controller is already visible on ``domain``."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    try:
        node = rclpy.create_node("demo_domain_probe", context=ctx)
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            names = {n for n, _ in node.get_node_names_and_namespaces()}
            if names & {"patient", "cpap_controller"}:
                return True
            time.sleep(0.05)
        node.destroy_node()
        return False
    finally:
        rclpy.try_shutdown(context=ctx)


def choose_domain() -> int:
    """The environment's ROS_DOMAIN_ID if free, else the next free one (1..100)."""
    start = int(os.environ.get("ROS_DOMAIN_ID") or (os.getpid() % 100 + 1))
    for i in range(20):
        domain = (start - 1 + i) % 100 + 1
        if not domain_in_use(domain):
            return domain
        print(f"demo: ROS_DOMAIN_ID {domain} already has a patient/controller, trying the next")
    raise SystemExit("demo: no free ROS_DOMAIN_ID found")


class Monitor:
    """A subscriber node in the demo process: breath + diagnostics."""

    def __init__(self, domain: int) -> None:
        self.progress = Progress()
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node("demo_monitor", context=self.ctx)
        self.node.create_subscription(BreathMetrics, "breath", self._on_breath, _qos.BREATH_QOS)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                      _qos.DIAGNOSTICS_QOS)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            try:
                self.executor.spin_once(timeout_sec=0.1)
            except Exception:  # noqa: BLE001 - shutting down
                break

    def _on_breath(self, msg: Any) -> None:
        p = self.progress
        with p.lock:
            p.breaths += 1
            p.last = msg
            if p.first_breath_wall is None:
                p.first_breath_wall = time.monotonic()
            if p.cpap_breath is None and msg.p_ao_cmh2o > 0.0:
                p.cpap_breath = msg
            if msg.failed and p.failed is None:
                p.failed = msg

    def _on_diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.hardware_id == "virtual_preterm_patient":
                with self.progress.lock:
                    self.progress.diag = {kv.key: kv.value for kv in status.values}

    def close(self) -> None:
        self._stop.set()
        self.thread.join(timeout=2.0)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _echo(stream: IO[str], prefix: str, log: IO[str], show: bool) -> None:
    """Copy a child's output to its log file (and the terminal when ``show``)."""
    for line in stream:
        log.write(line)
        log.flush()
        if show and ("WARN" in line or "ERROR" in line or "CPAP" in line or "cpap" in line):
            print(f"  [{prefix}] {line.rstrip()}", flush=True)


def start(cmd: list[str], env: dict[str, str], name: str, log_path: Path) -> subprocess.Popen:
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    log = open(log_path, "w")  # noqa: SIM115 - closed with the process' output
    threading.Thread(target=_echo, args=(proc.stdout, name, log, True), daemon=True).start()
    return proc


def stop(proc: subprocess.Popen, timeout: float = 15.0) -> int | None:
    """SIGINT the process group, SIGKILL after ``timeout``; return the exit code."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=5.0)
    return proc.returncode


def reference_ttf_s(trigger: float) -> float | None:
    """In-process batch result of the same scenario (high C_w + CPAP trigger)."""
    scenario = load_scenario("s11", {"interventions.cpap_trigger_f_rec": trigger})
    return run_scenario(scenario, max_hours=30.0).ttf_s


def make_plots(bag: Path) -> list[Path]:
    """PNG plots of the recording (if the recording analysis library is there)."""
    try:
        from preterm_lung_sim.recording.analysis import analyze_bag
        from preterm_lung_sim.recording.plots import make_plots as plots
    except ImportError as exc:
        print(f"demo: no plots ({exc})")
        return []
    result = analyze_bag(bag)
    return list(plots(result, None, bag.parent / f"{bag.name}-plots"))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m preterm_lung_sim.tools.demo",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--trigger", type=float, default=0.9,
                    help="controller trigger_frec (0.9 = Table 5 s11, 0.95 = s13; default 0.9)")
    ap.add_argument("--rtf", type=float, default=0.0,
                    help="patient real_time_factor (0 = as fast as possible, default)")
    ap.add_argument("--max-sim-hours", type=float, default=3.0,
                    help="stop after this much simulated time if no failure (default 3)")
    ap.add_argument("--bags", default=None, help="recording directory (default <repo>/bags)")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    ap.add_argument("--no-trial", action="store_true",
                    help="skip the controller trial of the reference controllers (smoke suite)")
    ap.add_argument("--no-lockstep", action="store_true",
                    help="patient breath_sync off: the controller's wall-clock latency then "
                         "delays CPAP by latency x real-time factor")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    root = repo_root()
    bags = Path(args.bags) if args.bags else (root / "bags" if root else Path("bags"))
    bags.mkdir(parents=True, exist_ok=True)
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    bag = (bags / f"demo-{stamp}").resolve()

    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    domain = choose_domain()
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    env = dict(os.environ, PYTHONUNBUFFERED="1")

    patient_cmd = [str(executable("patient_node")), "--ros-args",
                   "--params-file", str(config_file("high_cw.yaml")),
                   "-p", f"real_time_factor:={args.rtf}", "-p", "stop_on_failure:=true",
                   "-p", f"breath_sync:={'false' if args.no_lockstep else 'true'}",
                   "-p", f"record_path:={bag}"]
    ctrl_cmd = [str(executable("cpap_controller_node")), "--ros-args",
                "-p", f"trigger_frec:={args.trigger}", "-p", "cpap_pressure_cmh2o:=5.0",
                "-p", "use_sim_time:=true"]
    print(f"demo: ROS_DOMAIN_ID={domain}, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST")
    print("demo: " + " ".join(Path(c).name if i == 0 else c for i, c in enumerate(ctrl_cmd)))
    print("demo: " + " ".join(Path(c).name if i == 0 else c for i, c in enumerate(patient_cmd)))

    monitor = Monitor(domain)
    t_start = time.monotonic()
    ctrl = start(ctrl_cmd, env, "controller", bags / f"demo-{stamp}-controller.log")
    patient = start(patient_cmd, env, "patient", bags / f"demo-{stamp}-patient.log")
    p = monitor.progress
    interrupted = False
    outcome = "failure"
    try:
        next_print = time.monotonic() + PROGRESS_PERIOD_S
        while True:
            time.sleep(0.05)
            with p.lock:
                failed, last, diag = p.failed, p.last, dict(p.diag)
            if failed is not None:
                break
            if patient.poll() is not None or ctrl.poll() is not None:
                outcome = "a node exited early"
                break
            if last is None and time.monotonic() - t_start > START_TIMEOUT_S:
                outcome = "no breath from the patient"
                break
            t_sim = last.start_time_s + last.duration_s if last is not None else 0.0
            if t_sim >= args.max_sim_hours * 3600.0:
                outcome = f"no failure within {args.max_sim_hours:g} simulated hours"
                break
            if time.monotonic() >= next_print and last is not None:
                next_print += PROGRESS_PERIOD_S
                print(f"demo: t = {t_sim / 3600:6.3f} h  breath {last.breath_index:5d}  "
                      f"F_rec,EI {last.f_rec_ei:.3f}  V_T {last.tidal_volume_ml:5.2f} ml  "
                      f"EELV {last.eelv_ml:5.2f} ml  P_ao {last.p_ao_cmh2o:g} cmH2O  "
                      f"{diag.get('achieved_real_time_factor', '...')}x real time", flush=True)
    except KeyboardInterrupt:
        interrupted = True
        outcome = "interrupted"
    wall_end = time.monotonic()
    patient_rc = stop(patient)
    ctrl_rc = stop(ctrl)
    monitor.close()

    with p.lock:
        failed, last, cpap, first_wall = p.failed, p.last, p.cpap_breath, p.first_breath_wall
        n_breaths = p.breaths
    print("\n=== demo summary ===")
    print(f"scenario        high C_w (config/high_cw.yaml), CPAP 5 cmH2O once "
          f"F_rec,EI < {args.trigger:g} (cpap_controller_node), real_time_factor {args.rtf:g}"
          f"{'' if args.no_lockstep else ', lockstep (breath_sync)'}")
    print(f"outcome         {outcome}")
    print(f"breaths         {n_breaths}")
    if failed is not None:
        ttf = failed.start_time_s + failed.duration_s
        ref = reference_ttf_s(args.trigger)
        ref_text = (f"; in-process batch run {ref:.0f} s ({(ttf / ref - 1) * 100:+.2f}%)"
                    if ref else "")
        print(f"TTF             {ttf:.0f} s = {ttf / 3600:.3f} h (breath {failed.breath_index})"
              f"{ref_text}")
    if cpap is not None:
        print(f"CPAP applied    {cpap.p_ao_cmh2o:g} cmH2O during breath {cpap.breath_index} "
              f"(t = {cpap.start_time_s:.0f} s = {cpap.start_time_s / 3600:.3f} h)")
    else:
        print("CPAP applied    never")
    wall = wall_end - t_start
    print(f"wall time       {wall:.1f} s (including {(first_wall or wall_end) - t_start:.1f} s "
          "start-up)")
    if last is not None and first_wall is not None and wall_end > first_wall:
        t_sim = last.start_time_s + last.duration_s
        print(f"real-time factor {t_sim / (wall_end - first_wall):.0f}x achieved "
              f"({t_sim:.0f} s simulated in {wall_end - first_wall:.1f} s)")
    print(f"exit codes      patient {patient_rc}, controller {ctrl_rc}")
    if (bag / "metadata.yaml").is_file():
        size = sum(f.stat().st_size for f in bag.iterdir() if f.is_file())
        print(f"recording       {bag} ({size / 1e6:.1f} MB)")
        if not args.no_plots and not interrupted:
            for path in make_plots(bag):
                print(f"plot            {path}")
    else:
        print("recording       none written")
    print(f"logs            {bags / f'demo-{stamp}-patient.log'}, "
          f"{bags / f'demo-{stamp}-controller.log'}")
    finished = failed is not None or outcome.startswith("no failure within")
    ok = finished and patient_rc == 0 and ctrl_rc == 0
    if ok and not args.no_trial and not interrupted:
        ok = run_trial_demo(bags / f"trial-{stamp}")
    return 0 if ok else 1


def run_trial_demo(out_dir: Path) -> bool:
    """Part 2: ``preterm-lung trial`` of the reference controllers on the smoke suite."""

    print("\n=== controller trial: pi_controller vs none / fixed / threshold, smoke suite ===")
    print("demo: preterm-lung trial --ros-run preterm_lung_sim pi_controller --suite smoke "
          f"--out {out_dir}")
    try:
        report = demo_trial(out_dir)
    except KeyboardInterrupt:
        print("demo: trial interrupted")
        return False
    print(f"report          {report}")
    print(f"                {report.with_name('report.md')}")
    print(f"                {report.with_name('scorecard.json')}")
    return True


if __name__ == "__main__":
    sys.exit(main())
