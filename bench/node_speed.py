"""patient_node speed over DDS (localhost): real-time factor, jitter, command latency.

Starts the installed ``patient_node`` (config/high_cw.yaml, all topics at
100 Hz simulated) as a separate process and measures from a client node:

1. ``rtf0_*``: the real-time factor sustained at ``real_time_factor:=0``
   (simulated seconds per wall second, from the patient's /diagnostics over
   ``--window`` s), with no stream subscriber, with a subscriber on every
   topic (state, 4 Float64 streams, breath, /clock), and while recording an
   MCAP bag (``record_path``).  Target: >= 100x.
2. ``jitter_rtf1_*``: at ``real_time_factor:=1`` the deviation of the
   ``state`` publish period from 10 ms, from the publisher's source timestamps
   (the node's timing) and from the arrival times (node + DDS + client).
   Target: p99 < 2 ms.
   ``delivery_rtf1_*``: publish (source timestamp) -> the client's callback.
3. ``latency_rtf1_*``: wall time from publishing ``/cpap_pressure`` to the
   arrival of the first ``state`` sample whose ``p_ao_cmh2o`` carries the new
   value, commands sent at a random phase of the 10 ms sample cycle: a command
   applies to the chunk being waited for, whose sample is published at its due
   time, so 0-10 ms of the latency is that wait (expect ~U(0, 10) ms + DDS).

4. ``closed_loop_*``: the closed loop of ``make demo`` (Table 5 s11: high C_w,
   ``cpap_controller_node`` applying 5 cmH2O once F_rec,EI < 0.9, the
   patient at ``real_time_factor:=0`` in lockstep, recording, a client on
   ``breath`` and ``/diagnostics`` as the demo's monitor): simulated seconds
   per wall second from the first breath to the failure.  Target: >= 100x.

``--baseline-rev REV`` measures every part twice in the same run, in
alternation: the package as committed at ``--current-rev`` (default HEAD)
and the same package with the node files (``nodes/`` and the node's
recording path, ``recording/``) taken from REV, each
extracted with ``git archive`` into a temporary directory and run as the
executables run it (``main()`` of the node module), so a before/after of a
node change is measured under the same load.  Without it the installed
executables are measured.

Run under the project environment (``make bench`` or
``scripts/with_ros_env .venv/bin/python bench/node_speed.py``).  The last line
printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "high_cw.yaml"

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 100 + 1))

import rclpy  # noqa: E402
from baseline_tree import extract  # noqa: E402  (bench/: the script's directory)
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics, RespiratoryState  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402


def patient_exe() -> Path:
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        if prefix and (Path(prefix) / "share/ament_index/resource_index/packages"
                       / "preterm_lung_sim").is_file():
            return Path(prefix) / "lib" / "preterm_lung_sim" / "patient_node"
    raise SystemExit("preterm_lung_sim not in AMENT_PREFIX_PATH: run under scripts/with_ros_env")


class Build:
    """Which code runs: the installed executables, or a package extracted from git."""

    def __init__(self, label: str, package_dir: Path | None = None) -> None:
        self.label = label
        self.package_dir = package_dir  # contains preterm_lung_sim/ (None: installed)

    def command(self, exe: str) -> list[str]:
        if self.package_dir is None:
            return [str(patient_exe().parent / exe)]
        launcher = ("import sys; sys.path.insert(0, sys.argv.pop(1)); "
                    f"from preterm_lung_sim.nodes.{exe} import main; sys.exit(main())")
        return [sys.executable, "-c", launcher, str(self.package_dir)]


#: The node's own files: ``--baseline-rev`` takes these folders from the baseline revision.
NODE_DIRS = ("nodes", "recording")


INSTALLED = Build("installed")


class Patient:
    """A patient_node process (own process group) plus a client node."""

    def __init__(self, *params: str, build: Build = INSTALLED, config: Path = CONFIG) -> None:
        cmd = [*build.command("patient_node"), "--ros-args", "--params-file", str(config)]
        for p in params:
            cmd += ["-p", p]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     start_new_session=True)
        self.others: list[subprocess.Popen] = []
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.node = rclpy.create_node("node_speed_bench", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.diag: list[tuple[float, float]] = []  # (wall, sim_time_s)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                      _qos.DIAGNOSTICS_QOS)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        values = {kv.key: kv.value for kv in msg.status[0].values}
        self.diag.append((time.monotonic(), float(values["sim_time_s"])))

    def spin_until(self, predicate: Any, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not predicate():
            if self.proc.poll() is not None:
                raise SystemExit(f"patient_node exited ({self.proc.returncode}) waiting for {what}")
            if time.monotonic() > end:
                raise SystemExit(f"timed out waiting for {what}")
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.02)

    def sustained_rtf(self, window: float) -> float:
        """Simulated s per wall s between two diagnostics ``window`` s apart."""
        self.spin_until(lambda: len(self.diag) >= 2, 120.0, "diagnostics")
        start = self.diag[-1]
        self.spin_until(lambda: self.diag[-1][0] - start[0] >= window, window + 10.0,
                        "diagnostics window")
        end = self.diag[-1]
        return (end[1] - start[1]) / (end[0] - start[0])

    def close(self) -> None:
        for proc in (self.proc, *self.others):
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        for proc in (self.proc, *self.others):
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def pct(values: list[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(values), q)) if len(values) else float("nan")


def bench_rtf0(window: float, builds: list[Build]) -> dict[str, float]:
    out: dict[str, float] = {}
    received = [0]

    def count(_msg: Any) -> None:
        received[0] += 1

    for label, build in [(lb, b) for lb in ("no_subscriber", "all_topics_subscribed",
                                            "recording") for b in builds]:
        params = ["real_time_factor:=0.0"]
        tmp = None
        if label == "recording":
            tmp = tempfile.mkdtemp(prefix="node_speed_")
            params.append(f"record_path:={tmp}/bag")
        p = Patient(*params, build=build)
        try:
            if label == "all_topics_subscribed":
                for topic in ("alveolar_pressure", "pleural_pressure", "flow", "volume"):
                    p.node.create_subscription(Float64, topic, count, _qos.STREAM_QOS)
                p.node.create_subscription(RespiratoryState, "state", count, _qos.STREAM_QOS)
                p.node.create_subscription(BreathMetrics, "breath", count, _qos.BREATH_QOS)
                p.node.create_subscription(Clock, "/clock", count, _qos.CLOCK_QOS)
            received[0] = 0
            t0 = time.monotonic()
            rtf = p.sustained_rtf(window)
            rate = received[0] / (time.monotonic() - t0)
        finally:
            p.close()
            if tmp:
                import shutil

                shutil.rmtree(tmp, ignore_errors=True)
        key = f"rtf0_{label}" + ("" if build.label in ("installed", "current")
                                 else f"_{build.label}")
        out[key] = round(rtf, 1)
        extra = (f" (the client took {rate:.0f} msg/s of the "
                 f"{rtf * 100 * 6:.0f}/s published; the rest is dropped for it, keep_last)"
                 if label == "all_topics_subscribed" else "")
        print(f"real_time_factor 0, {label.replace('_', ' ')} [{build.label}]: {rtf:.1f}x "
              f"real time{extra}", flush=True)
    return out


def closed_loop_once(build: Build, bag: Path, max_sim_s: float) -> list[tuple[float, float, bool]]:
    """One demo loop: (wall, breath end s, failed) of every breath the client received."""
    # config/high_cw.yaml is Table 5 s11 without the core's trigger: the controller applies it
    p = Patient("real_time_factor:=0.0", "stop_on_failure:=true", "breath_sync:=true",
                f"record_path:={bag}", build=build)
    breaths: list[tuple[float, float, bool]] = []
    try:
        p.others.append(subprocess.Popen(
            # the CPAP level is the controller's default, 5 cmH2O (its parameter's name
            # differs between trees: cpap_cmh2o before issue 14, cpap_pressure_cmh2o now)
            [*build.command("cpap_controller_node"), "--ros-args", "-p", "trigger_frec:=0.9",
             "-p", "use_sim_time:=true"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))

        def on_breath(msg: BreathMetrics) -> None:
            breaths.append((time.monotonic(), msg.start_time_s + msg.duration_s,
                            bool(msg.failed)))
        p.node.create_subscription(BreathMetrics, "breath", on_breath, _qos.BREATH_QOS)
        p.spin_until(lambda: bool(breaths), 120.0, "the first breath")
        p.spin_until(lambda: breaths[-1][2] or breaths[-1][1] >= max_sim_s, 3600.0, "the failure")
    finally:
        p.close()
    return breaths


def bench_closed_loop(builds: list[Build], max_sim_s: float) -> dict[str, float]:
    """The demo's closed loop (see the module docstring, part 4)."""
    import shutil

    out: dict[str, float] = {}
    tmp = Path(tempfile.mkdtemp(prefix="node_speed_loop_"))
    try:
        for i, build in enumerate(builds):
            breaths = closed_loop_once(build, tmp / f"bag{i}", max_sim_s)
            (w0, t0, _), (w1, t1, failed) = breaths[0], breaths[-1]
            rtf = (t1 - t0) / (w1 - w0)
            suffix = "" if build.label in ("installed", "current") else f"_{build.label}"
            out[f"closed_loop_rtf{suffix}"] = round(rtf, 1)
            out[f"closed_loop_ttf_s{suffix}"] = round(t1, 3) if failed else -1.0
            out[f"closed_loop_breaths{suffix}"] = len(breaths)
            print(f"closed loop (demo: s11, lockstep, recording, r = 0) [{build.label}]: "
                  f"{len(breaths)} breaths, {'TTF' if failed else 'stopped at'} {t1:.0f} s, "
                  f"{w1 - w0:.1f} s wall = {rtf:.1f}x real time", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def bench_rtf1(seconds: float, n_commands: int) -> dict[str, float]:
    p = Patient("real_time_factor:=1.0")
    try:
        src: list[int] = []
        arrival: list[float] = []
        p_ao: list[float] = []

        delivery: list[float] = []

        def on_state(msg: RespiratoryState, info: Any) -> None:
            arrival.append(time.monotonic())
            src.append(int(info["source_timestamp"]))
            delivery.append((time.time_ns() - int(info["source_timestamp"])) * 1e-6)
            p_ao.append(msg.p_ao_cmh2o)

        p.node.create_subscription(RespiratoryState, "state", on_state, _qos.STREAM_QOS)
        p.spin_until(lambda: len(arrival) > 50, 120.0, "state samples")
        arrival.clear()
        src.clear()
        p_ao.clear()
        delivery.clear()
        p.spin_for(seconds)
        src_periods = np.diff(np.array(src)) * 1e-9
        arr_periods = np.diff(np.array(arrival))
        src_dev = np.abs(src_periods - 0.01) * 1e3
        arr_dev = np.abs(arr_periods - 0.01) * 1e3
        out = {
            "jitter_rtf1_samples": len(src),
            "jitter_rtf1_source_p50_ms": round(pct(src_dev, 50), 3),
            "jitter_rtf1_source_p99_ms": round(pct(src_dev, 99), 3),
            "jitter_rtf1_source_max_ms": round(float(src_dev.max()), 3),
            "jitter_rtf1_arrival_p50_ms": round(pct(arr_dev, 50), 3),
            "jitter_rtf1_arrival_p99_ms": round(pct(arr_dev, 99), 3),
            "jitter_rtf1_arrival_max_ms": round(float(arr_dev.max()), 3),
            "rate_rtf1_hz": round((len(arrival) - 1) / (arrival[-1] - arrival[0]), 2),
            "delivery_rtf1_p50_ms": round(pct(delivery, 50), 3),
            "delivery_rtf1_p99_ms": round(pct(delivery, 99), 3),
        }
        print(f"real_time_factor 1: {len(src)} state samples, |period - 10 ms| p99 "
              f"{out['jitter_rtf1_source_p99_ms']} ms at the publisher, "
              f"{out['jitter_rtf1_arrival_p99_ms']} ms at arrival "
              f"(max {out['jitter_rtf1_source_max_ms']} / {out['jitter_rtf1_arrival_max_ms']}); "
              f"publish -> client callback p50 {out['delivery_rtf1_p50_ms']} ms, p99 "
              f"{out['delivery_rtf1_p99_ms']} ms", flush=True)

        pub = p.node.create_publisher(Float64, "cpap_pressure", _qos.COMMAND_QOS)
        p.spin_until(lambda: pub.get_subscription_count() > 0, 30.0, "patient subscription")
        latencies = []
        rng = np.random.default_rng(1)
        for i in range(n_commands):
            value = 1.0 + (i % 5) + 0.25 * (i // 5)  # all distinct
            time.sleep(float(rng.uniform(0.0, 0.01)))  # random phase vs the 10 ms cycle
            n0 = len(p_ao)
            t_pub = time.monotonic()
            pub.publish(Float64(data=value))

            def applied(n0: int = n0, value: float = value) -> bool:
                return value in p_ao[n0:]

            p.spin_until(applied, 10.0, "CPAP in the state stream")
            k = p_ao.index(value, n0)
            latencies.append((arrival[k] - t_pub) * 1e3)
            p.spin_for(0.05)
        out.update({
            "latency_rtf1_commands": n_commands,
            "latency_rtf1_min_ms": round(min(latencies), 2),
            "latency_rtf1_p50_ms": round(pct(latencies, 50), 2),
            "latency_rtf1_p95_ms": round(pct(latencies, 95), 2),
            "latency_rtf1_max_ms": round(max(latencies), 2),
        })
        print(f"real_time_factor 1: /cpap_pressure -> P_ao in state: min "
              f"{out['latency_rtf1_min_ms']} ms, p50 "
              f"{out['latency_rtf1_p50_ms']} ms, p95 {out['latency_rtf1_p95_ms']} ms, max "
              f"{out['latency_rtf1_max_ms']} ms ({n_commands} commands)", flush=True)
        return out
    finally:
        p.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--window", type=float, default=8.0, help="rtf0 measuring window (wall s)")
    ap.add_argument("--jitter-seconds", type=float, default=10.0, help="rtf1 window (wall s)")
    ap.add_argument("--commands", type=int, default=30, help="latency samples")
    ap.add_argument("--parts", default="rtf0,rtf1",
                    help="comma list of rtf0, rtf1, closed_loop")
    ap.add_argument("--baseline-rev", default=None,
                    help="also measure the node files (nodes/, recording/) of this git "
                    "revision")
    ap.add_argument("--baseline-tree", default=None,
                    help="also measure the whole package (engine, runner, model, nodes) of "
                    "this git revision, e.g. the last main before a change")
    ap.add_argument("--current-rev", default="HEAD",
                    help="with --baseline-rev/--baseline-tree: the package revision measured "
                    "as current")
    ap.add_argument("--closed-loop-max-sim-s", type=float, default=3 * 3600.0,
                    help="closed loop: stop here if no failure (simulated s)")
    args = ap.parse_args()
    parts = set(args.parts.split(","))
    unknown = parts - {"rtf0", "rtf1", "closed_loop"}
    if unknown:
        ap.error(f"unknown --parts {', '.join(sorted(unknown))} (rtf0, rtf1, closed_loop)")
    builds = [INSTALLED]
    scratch = None
    if args.baseline_rev or args.baseline_tree:
        scratch = Path(tempfile.mkdtemp(prefix="node_speed_builds_"))
        try:
            baseline = (extract(args.baseline_tree, scratch / "baseline")
                        if args.baseline_tree else
                        extract(args.current_rev, scratch / "baseline", folders=NODE_DIRS,
                                folders_rev=args.baseline_rev))
            builds = [Build("current", extract(args.current_rev, scratch / "current")),
                      Build("baseline", baseline)]
        except subprocess.CalledProcessError as exc:
            ap.error(f"git archive failed: {exc.stderr.decode(errors='replace').strip()}")
    result: dict[str, Any] = {"bench": "node_speed", "cpus": os.cpu_count(),
                              "domain_id": int(os.environ["ROS_DOMAIN_ID"])}
    result["publication_mode"] = os.environ.get("RMW_FASTRTPS_PUBLICATION_MODE",
                                                "ASYNCHRONOUS (node default)")
    result["load_average_1min"] = round(os.getloadavg()[0], 2)
    result["targets"] = {"rtf0_min": 100.0, "jitter_p99_max_ms": 2.0}
    if args.baseline_rev:
        result["revisions"] = {"current": args.current_rev,
                               "baseline_nodes": args.baseline_rev}
    if args.baseline_tree:
        result["revisions"] = {"current": args.current_rev,
                               "baseline_tree": args.baseline_tree}
    result["targets"]["rtf0_recording_min"] = 150.0
    result["targets"]["closed_loop_min"] = 100.0
    if "rtf0" in parts:
        result.update(bench_rtf0(args.window, builds))
        result["rtf0_target_met"] = result["rtf0_all_topics_subscribed"] >= 100.0
        result["rtf0_recording_target_met"] = result["rtf0_recording"] >= 150.0
    if "closed_loop" in parts:
        result.update(bench_closed_loop(builds, args.closed_loop_max_sim_s))
        result["closed_loop_target_met"] = result["closed_loop_rtf"] >= 100.0
    for key in [k for k in result if k.endswith("_baseline")]:
        now, before = result[key.removesuffix("_baseline")], result[key]
        if "rtf" in key and before:
            result[f"{key.removesuffix('_baseline')}_ratio"] = round(now / before, 2)
    if "rtf1" in parts:
        result.update(bench_rtf1(args.jitter_seconds, args.commands))
        result["jitter_target_met"] = result["jitter_rtf1_source_p99_ms"] < 2.0
    if scratch is not None:
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)
    result["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result))


if __name__ == "__main__":
    sys.exit(main())
