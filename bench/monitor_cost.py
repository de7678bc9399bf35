"""What the bedside view costs the patient, how fast the page draws, the server's memory.

Starts the installed ``patient_node`` (config/high_cw.yaml) at ``--rtf`` (default 10x
real time) and, alternating in the same run, measures over ``--window`` wall seconds:

* ``rtf_without_view``: the patient's achieved real-time factor (simulated seconds per
  wall second, from its /diagnostics ``sim_time_s``) with nothing else attached;
* ``rtf_with_view``: the same with ``preterm-lung monitor`` running and its page open in
  headless chromium (Playwright, /usr/bin/chromium); ``rtf_ratio`` = with / without
  (target: ~1, the patient keeps its real-time factor);
* ``page_fps``: frames per second in which the page redrew its waveform (measured in
  the browser; it redraws only when new samples came, so at most the server's 25 frames
  per second; target >= 20), and ``page_refresh_hz``, the browser's animation frames
  (requestAnimationFrame) per second;
* ``monitor_rss_mb``: the monitor's resident memory at the start and the end of the
  view phases, and the simulated time it covered (``--hold-sim-s`` keeps the view
  open until the patient has advanced that far: 3600 = an hour, ~6 min at 10x).

Run: ``scripts/with_ros_env .venv/bin/python bench/monitor_cost.py [--rounds 2]``.
The last line printed is one JSON object (``load_average_1min`` included).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "config" / "high_cw.yaml"
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 80))

import psutil  # noqa: E402
import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from preterm_lung_sim.nodes import _qos  # noqa: E402

CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def patient_exe() -> Path:
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        exe = Path(prefix) / "lib" / "preterm_lung_sim" / "patient_node"
        if prefix and exe.is_file():
            return exe
    raise SystemExit("patient_node not found: run under scripts/with_ros_env")


class SimClock:
    """The patient's simulated time from /diagnostics, spun in a thread."""

    def __init__(self) -> None:
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("monitor_bench", context=self.ctx)
        self.samples: list[tuple[float, float]] = []
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on,
                                      _qos.DIAGNOSTICS_QOS)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _on(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            values = {kv.key: kv.value for kv in st.values}
            if "sim_time_s" in values:
                self.samples.append((time.monotonic(), float(values["sim_time_s"])))

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.1)

    def latest(self) -> float:
        return self.samples[-1][1] if self.samples else 0.0

    def rtf(self, wall_s: float) -> float:
        """Achieved real-time factor over the next ``wall_s`` seconds."""
        start = len(self.samples)
        time.sleep(wall_s)
        window = self.samples[max(start - 1, 0):]
        if len(window) < 2:
            return float("nan")
        (w0, s0), (w1, s1) = window[0], window[-1]
        return (s1 - s0) / max(w1 - w0, 1e-9)

    def close(self) -> None:
        self._stop.set()
        self.thread.join(5)
        self.node.destroy_node()
        self.ctx.try_shutdown()


def start(cmd: list[str], **kw: Any) -> subprocess.Popen[str]:
    return subprocess.Popen(cmd, start_new_session=True, cwd=REPO, text=True, **kw)


def stop(proc: subprocess.Popen[str]) -> None:
    try:
        os.killpg(proc.pid, signal.SIGINT)
        proc.wait(10)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rtf", type=float, default=10.0)
    ap.add_argument("--window", type=float, default=15.0, help="wall seconds per measurement")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--hold-sim-s", type=float, default=0.0,
                    help="keep the view open until this much simulated time has passed")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    clock = SimClock()
    time.sleep(2.0)  # discovery: another patient in this domain would spoil the figures
    others = [f"{ns.rstrip('/')}/{n}" for n, ns in clock.node.get_node_names_and_namespaces()
              if n != "monitor_bench"]
    if others:
        clock.close()
        raise SystemExit(f"ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']} is in use ("
                         f"{', '.join(sorted(others)[:4])}): pick a free one")
    patient = start([str(patient_exe()), "--ros-args", "--params-file", str(CONFIG),
                     "-p", f"real_time_factor:={args.rtf}"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    out: dict[str, Any] = {"rtf_setting": args.rtf, "window_s": args.window,
                           "rtf_without_view": [], "rtf_with_view": [], "page_fps": [],
                           "page_refresh_hz": [], "monitor_rss_mb": []}
    try:
        deadline = time.monotonic() + 90
        while not clock.samples and time.monotonic() < deadline:
            time.sleep(0.2)
        if not clock.samples:
            raise SystemExit("the patient never published diagnostics")
        clock.rtf(3.0)  # warm up
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=CHROMIUM_ARGS)
            for _ in range(args.rounds):
                out["rtf_without_view"].append(round(clock.rtf(args.window), 2))
                mon = start([sys.executable, "-u", "-m", "preterm_lung_sim.cli.main", "monitor",
                             "--port", "0"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
                assert mon.stdout is not None
                url = ""
                for line in mon.stdout:
                    if "open http" in line:
                        url = line.split("open ", 1)[1].strip()
                        break
                page = browser.new_page(viewport={"width": 1400, "height": 860},
                                        bypass_csp=True)
                page.goto(url)
                page.wait_for_function("Object.values(window.monitor.beds())"
                                       ".some(b => b.samples > 100)", timeout=60_000)
                rss0 = psutil.Process(mon.pid).memory_info().rss / 2**20
                sim0 = clock.latest()
                out["rtf_with_view"].append(round(clock.rtf(args.window), 2))
                out["page_fps"].append(round(page.evaluate("window.monitor.fps"), 1))
                out["page_refresh_hz"].append(round(page.evaluate("window.monitor.refreshHz"), 1))
                while clock.latest() - sim0 < args.hold_sim_s:
                    time.sleep(1.0)
                rss1 = psutil.Process(mon.pid).memory_info().rss / 2**20
                out["monitor_rss_mb"].append({"start": round(rss0, 1), "end": round(rss1, 1),
                                              "simulated_s": round(clock.latest() - sim0, 1)})
                page.close()
                stop(mon)
            browser.close()
    finally:
        clock.close()
        stop(patient)
    wo, wi = out["rtf_without_view"], out["rtf_with_view"]
    out["rtf_ratio"] = round(sum(wi) / max(sum(wo), 1e-9), 3)
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(f"patient at {args.rtf:g}x: without the view {wo}, with the view {wi} "
          f"(ratio {out['rtf_ratio']}); page {out['page_fps']} fps; monitor RSS "
          f"{out['monitor_rss_mb']}", file=sys.stderr)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
