"""The bedside view in a real browser (Debian's chromium driven by Playwright) against a
real patient process, and the Foxglove server spoken to as Foxglove does.

Two beds run for the module: a patient (high C_w, 10x real time, namespace ``/icu1``)
and, in ``/icu2``, a patient in ``publish_mode`` breaths with its waveforms and the
trial's sensor node beside it (what a CPAP device measures, ``device_breath``), and one
``preterm-lung monitor --namespace /icu1 --namespace /icu2 --controls --foxglove``.
The tests go in file order: the page loads and its waveform advances with simulated
time; the second bed shows the device-measured values ROS subscribers receive; a
CPAP from a page without the token is refused and the patient is unchanged; with
the token CPAP 5 reaches the patient (its applied CPAP and P_ao); pause freezes the
waveform and resume moves it again; a page of another origin cannot open the
monitor's WebSocket; the Foxglove client's ``state``, ``breath`` and ``device_breath``
equal what ROS subscribers receive; a recorded bag opened in the page shows the breaths and the TTF
of ``preterm-lung analyze --json``.  The live and the bag screenshots of
docs/monitor.md are written here (docs/img/).

Chromium: /usr/bin/chromium (scripts/setup.sh installs it); these tests never skip.
"""

from __future__ import annotations

import asyncio
import http.server
import json
import queue
import struct
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO, VENV_PY, ProcessGroup
from test_node_support import RosClient, start_node

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
NS = "/icu1"
NS_DEVICE = "/icu2"  # breaths mode + the sensor node: device_breath
IMG = REPO / "docs" / "img"
START_TIMEOUT = 90.0
VIEWPORT = {"width": 1400, "height": 860}


class Monitor:
    """A ``preterm-lung monitor`` process: its URLs and what it logged."""

    def __init__(self, pg: ProcessGroup, args: list[str]) -> None:
        self.proc = pg.start([str(VENV_PY), "-u", "-m", "preterm_lung_sim.cli.main", "monitor",
                              "--port", "0", *args], stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()
        self.url = self.wait_line("open http", START_TIMEOUT).split("open ", 1)[1].strip()
        self.base = self.url.split("?", 1)[0]

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line)

    def wait_line(self, text: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        for line in self.lines:
            if text in line:
                return line
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.2)
            except queue.Empty:
                assert self.proc.poll() is None, "monitor exited:\n" + "\n".join(self.lines)
                continue
            if text in line:
                return line
        raise AssertionError(f"monitor never printed {text!r}:\n" + "\n".join(self.lines))


@pytest.fixture(scope="module")
def group(ros_env: dict[str, str]) -> Iterator[ProcessGroup]:
    with ProcessGroup(env=ros_env) as pg:
        yield pg


@pytest.fixture(scope="module")
def bag_run(group: ProcessGroup, tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Path]:
    """A 0.3 h recording, made while the live tests run (started first)."""
    path = tmp_path_factory.mktemp("monitor_bag") / "s3"
    proc = group.start([str(VENV_PY), "-m", "preterm_lung_sim.cli.main", "simulate", "s3",
                        "--record", str(path), "--max-hours", "0.4"],
                       stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return proc, path


@pytest.fixture(scope="module")
def patient(group: ProcessGroup, bag_run: Any, tmp_path_factory: pytest.TempPathFactory) -> Any:
    log = tmp_path_factory.mktemp("monitor_patient") / "patient.log"
    proc = start_node(group, "patient_node", ["--params-file", str(REPO / "config/high_cw.yaml"),
                                              "-p", "real_time_factor:=10.0",
                                              "-r", f"__ns:={NS}"], log=log)
    return proc


@pytest.fixture(scope="module")
def device_bed(group: ProcessGroup, tmp_path_factory: pytest.TempPathFactory) -> Any:
    """The second bed: a patient publishing breaths and their waveforms, and the trial's
    sensor node turning each waveform into what the device measures."""
    logs = tmp_path_factory.mktemp("monitor_device")
    proc = start_node(group, "patient_node", ["--params-file", str(REPO / "config/high_cw.yaml"),
                                              "-p", "real_time_factor:=10.0",
                                              "-p", "publish_mode:=breaths",
                                              "-p", "breath_waveforms:=true",
                                              "-r", f"__ns:={NS_DEVICE}"],
                      log=logs / "patient.log")
    group.start([str(VENV_PY), "-m", "preterm_lung_sim.trial.sensor_node", "--ros-args",
                 "-r", f"__ns:={NS_DEVICE}"], stdout=open(logs / "sensor.log", "w"),  # noqa: SIM115
                stderr=subprocess.STDOUT)
    return proc


@pytest.fixture(scope="module")
def ros(patient: Any, device_bed: Any) -> Iterator[RosClient]:
    from preterm_lung_msgs.msg import BreathMetrics, DeviceBreath, RespiratoryState
    from preterm_lung_sim.interface import contract as c
    from preterm_lung_sim.nodes import _qos

    client = RosClient("monitor_test_client")
    client.state = client.subscribe(f"{NS}/state", RespiratoryState, _qos.STREAM_QOS)  # type: ignore[attr-defined]
    client.breath = client.subscribe(f"{NS}/breath", BreathMetrics, _qos.BREATH_QOS)  # type: ignore[attr-defined]
    client.device = client.subscribe(  # type: ignore[attr-defined]
        f"{NS_DEVICE}/{c.topic('device_breath').name}", DeviceBreath, _qos.BREATH_QOS)
    client.wait_for(lambda: len(client.breath) >= 1, START_TIMEOUT, "the patient's first breath",
                    patient)
    client.wait_for(lambda: len(client.device) >= 1, START_TIMEOUT,  # type: ignore[attr-defined]
                    "the first device breath", device_bed)
    yield client
    client.close()


@pytest.fixture(scope="module")
def monitor(group: ProcessGroup, ros: RosClient) -> Monitor:
    return Monitor(group, ["--namespace", NS, "--namespace", NS_DEVICE, "--controls",
                           "--foxglove", "--foxglove-port", "0"])


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def _bed(page: Any) -> dict[str, Any]:
    return page.evaluate(f"window.monitor.beds()[{json.dumps(NS)}] || null")


def _wait(page: Any, js: str, timeout_s: float = 30.0) -> None:
    page.wait_for_function(js, timeout=timeout_s * 1000)


def _spin_until(client: RosClient, predicate: Any, what: str, timeout: float = 30.0) -> None:
    client.wait_for(predicate, timeout, what)


@pytest.fixture(scope="module")
def page(browser: Any, monitor: Monitor) -> Iterator[Any]:
    """The page opened without the token (as anyone on this machine could open it)."""
    pg = browser.new_page(viewport=VIEWPORT, bypass_csp=True)  # its eval hooks
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(monitor.base)
    yield pg
    assert errors == []
    pg.close()


@pytest.fixture(scope="module")
def control_page(browser: Any, monitor: Monitor) -> Iterator[Any]:
    """The page opened with the URL the monitor printed (``?token=...``)."""
    pg = browser.new_page(viewport=VIEWPORT, bypass_csp=True)  # its eval hooks
    pg.goto(monitor.url)
    _wait(pg, f"window.monitor.connected && window.monitor.beds()[{json.dumps(NS)}]")
    assert "token" not in pg.url  # the page drops it from the address bar
    yield pg
    pg.close()


# --------------------------------------------------------------------- live
def test_page_loads_and_the_waveform_follows_simulated_time(page: Any, ros: RosClient) -> None:
    key = json.dumps(NS)
    _wait(page, f"(window.monitor.beds()[{key}] || {{}}).samples > 100", START_TIMEOUT)
    first = _bed(page)["lastT"]
    _wait(page, f"window.monitor.beds()[{key}].lastT > {first + 5.0}")
    _wait(page, f"window.monitor.beds()[{key}].breath !== null")
    bed = _bed(page)
    assert bed["breath"]["tidal_volume_ml"] > 1.0 and 0.0 < bed["breath"]["f_rec_ei"] <= 1.0
    # the page's time is the patient's simulated time (header stamps), not wall time
    ros.state.clear()  # type: ignore[attr-defined]
    _spin_until(ros, lambda: len(ros.state) > 0, "a state sample")  # type: ignore[attr-defined]
    st = ros.state.last.header.stamp  # type: ignore[attr-defined]
    now_sim = st.sec + st.nanosec * 1e-9
    assert abs(_bed(page)["lastT"] - now_sim) < 5.0
    _wait(page, "window.monitor.fps > 0")  # it draws (the rate itself: bench/monitor_cost.py)
    assert page.locator(f'section.bed[data-bed="{NS}"] .num[data-key="tidal_volume_ml"] .value') \
        .inner_text() != "–"


def test_the_device_bed_shows_what_the_device_measured(page: Any, ros: RosClient) -> None:
    key = json.dumps(NS_DEVICE)
    _wait(page, f"(window.monitor.beds()[{key}] || {{}}).device !== undefined && "
                f"window.monitor.beds()[{key}].device !== null", START_TIMEOUT)
    _wait(page, f"window.monitor.beds()[{key}].samples > 100")  # its breath_waveform
    shown = page.evaluate(f"window.monitor.beds()[{key}].device")
    _spin_until(ros, lambda: any(m.breath_index == shown["breath_index"]  # type: ignore[attr-defined]
                                 for m in ros.device.msgs), "that device breath over ROS")  # type: ignore[attr-defined]
    sent = next(m for m in ros.device.msgs if m.breath_index == shown["breath_index"])  # type: ignore[attr-defined]
    for name in ("tidal_volume_ml", "peep_cmh2o", "leak_l_min", "rate_br_min"):
        assert shown[name] == pytest.approx(getattr(sent, name), abs=1e-4), name
    assert 0.0 < shown["tidal_volume_ml"] < 20.0
    box = page.locator(f'section.bed[data-bed="{NS_DEVICE}"] .num[data-device="tidal_volume_ml"]')
    assert box.is_visible() and box.locator(".value").inner_text() != "–"
    # the bed without a sensor node shows no device numerics
    assert not page.locator(f'section.bed[data-bed="{NS}"] .num.device').first.is_visible()


def test_controls_without_the_token_are_refused(page: Any, ros: RosClient,
                                                monitor: Monitor) -> None:
    bed = page.locator(f'section.bed[data-bed="{NS}"]')
    bed.locator("input.cpap").fill("5")
    bed.locator("button.btn-cpap").click()
    _wait(page, "window.monitor.replies.length > 0")
    reply = page.evaluate("window.monitor.replies")[-1]
    assert reply["ok"] is False and "token" in reply["message"]
    assert "refused" in bed.locator(".reply").inner_text()
    monitor.wait_line("refused a control", 10)
    # the refusal came before anything was sent: the patient's P_ao stays 0
    ros.state.clear()  # type: ignore[attr-defined]
    _spin_until(ros, lambda: len(ros.state) >= 200, "200 state samples")  # type: ignore[attr-defined]
    assert {m.p_ao_cmh2o for m in ros.state.msgs} == {0.0}  # type: ignore[attr-defined]


def test_cpap_5_from_the_page_reaches_the_patient(control_page: Any, ros: RosClient) -> None:
    bed = control_page.locator(f'section.bed[data-bed="{NS}"]')
    bed.locator("input.cpap").fill("5")
    bed.locator("button.btn-cpap").click()
    _wait(control_page, "window.monitor.replies.some(r => r.ok && r.action === 'cpap')")
    ros.state.clear()  # type: ignore[attr-defined]
    _spin_until(ros, lambda: any(m.p_ao_cmh2o == 5.0 for m in ros.state.msgs),  # type: ignore[attr-defined]
                "P_ao = 5 cmH2O at the patient")
    ros.breath.clear()  # type: ignore[attr-defined]
    _spin_until(ros, lambda: any(m.p_ao_cmh2o == 5.0 for m in ros.breath.msgs),  # type: ignore[attr-defined]
                "a breath with the applied CPAP 5")
    key = json.dumps(NS)
    _wait(control_page, f"window.monitor.beds()[{key}].breath.p_ao_cmh2o === 5 && "
                        f"window.monitor.beds()[{key}].status.cpap_pressure_cmh2o === 5")
    # "CPAP applied (now)" is the newest sample's P_ao: the breath's metrics can be read
    # a frame before the samples of its last ~0.1 s (drawn once per frame)
    _wait(control_page, f"document.querySelector('section.bed[data-bed={json.dumps(NS)}] "
                        f".num[data-key=\"applied_cpap\"] .value').textContent === '5.00'", 10)
    # let the trend show the step and the sweep fill, then the picture for the docs
    first = _bed(control_page)["lastT"]
    _wait(control_page, f"window.monitor.beds()[{key}].lastT > {first + 12.0}")
    IMG.mkdir(parents=True, exist_ok=True)
    control_page.screenshot(path=str(IMG / "monitor_live.png"), full_page=True)


def test_pause_freezes_the_waveform_and_resume_moves_it(control_page: Any) -> None:
    key = json.dumps(NS)
    bed = control_page.locator(f'section.bed[data-bed="{NS}"]')
    bed.locator("button.btn-pause").click()
    _wait(control_page, "window.monitor.replies.some(r => r.ok && r.action === 'pause')")
    reply = [r for r in control_page.evaluate("window.monitor.replies") if r["action"] == "pause"]
    stopped = float(reply[-1]["message"].split("sim_time_s=", 1)[1].split()[0])
    # every sample up to the pause point arrives, then nothing
    _wait(control_page, f"window.monitor.beds()[{key}].status.paused === true && "
                        f"window.monitor.beds()[{key}].lastT >= {stopped - 0.011}")
    frozen = _bed(control_page)["lastT"]
    assert frozen <= stopped + 1e-9
    assert "paused" in _bed(control_page)["alarms"]
    # two diagnostics later (1 Hz wall) the patient is still paused and nothing moved,
    # and the page stopped redrawing that bed (nothing new to draw; the other bed runs on)
    other = f"window.monitor.beds()[{json.dumps(NS_DEVICE)}].draws"
    draws, other_draws = _bed(control_page)["draws"], control_page.evaluate(other)
    control_page.wait_for_timeout(2000)
    assert _bed(control_page)["lastT"] == frozen
    assert "stalled" not in _bed(control_page)["alarms"]
    assert _bed(control_page)["draws"] == draws
    assert control_page.evaluate(other) > other_draws
    bed.locator("button.btn-resume").click()
    _wait(control_page, "window.monitor.replies.some(r => r.ok && r.action === 'resume')")
    _wait(control_page, f"window.monitor.beds()[{key}].lastT > {frozen + 1.0}")


def test_another_origin_cannot_open_the_socket(browser: Any, monitor: Monitor) -> None:
    ws_url = monitor.base.replace("http://", "ws://") + "ws"
    body = f"""<!doctype html><script>
      window.result = null;
      const ws = new WebSocket({json.dumps(ws_url)});
      ws.onopen = () => {{ window.result = "open"; }};
      ws.onclose = () => {{ if (window.result === null) window.result = "refused"; }};
    </script>""".encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 - http.server's name
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *args: Any) -> None:
            pass

    other = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=other.serve_forever, daemon=True).start()
    try:
        pg = browser.new_page()
        pg.goto(f"http://127.0.0.1:{other.server_port}/")
        _wait(pg, "window.result !== null")
        assert pg.evaluate("window.result") == "refused"
        pg.close()
    finally:
        other.shutdown()
    monitor.wait_line("refused a WebSocket from origin 'http://127.0.0.1:", 10)


# ------------------------------------------------------------------ Foxglove
async def _foxglove(url: str, topics: dict[str, int],
                    seconds: float) -> dict[str, list[tuple[int, bytes]]]:
    """Speak the Foxglove WebSocket protocol: serverInfo, advertise -> subscribe ->
    binary messageData frames (opcode 1, subscription id, receive time, payload), for
    ``seconds`` after subscribing and until each topic has its count (at most 30 s)."""
    from websockets.asyncio.client import connect

    got: dict[str, list[tuple[int, bytes]]] = {t: [] for t in topics}
    enough = False
    limit = time.monotonic() + 30.0
    async with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],  # type: ignore[list-item]
                       max_size=None) as ws:
        channels: dict[str, dict[str, Any]] = {}
        by_sub: dict[int, str] = {}
        deadline = None
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo"
        while time.monotonic() < limit and (deadline is None or time.monotonic() < deadline
                                            or not enough):
            try:
                msg = await asyncio.wait_for(ws.recv(), 10)
            except TimeoutError:
                break
            if isinstance(msg, str):
                data = json.loads(msg)
                if data["op"] == "advertise":
                    channels.update({c["topic"]: c for c in data["channels"]})
                    if deadline is None and all(t in channels for t in topics):
                        subs = [{"id": i + 1, "channelId": channels[t]["id"]}
                                for i, t in enumerate(topics)]
                        by_sub = {s["id"]: t for s, t in zip(subs, topics, strict=True)}
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        deadline = time.monotonic() + seconds
            elif msg[0] == 0x01:
                sub_id, log_ns = struct.unpack_from("<IQ", msg, 1)
                got[by_sub[sub_id]].append((log_ns, bytes(msg[13:])))
                enough = all(len(got[t]) >= n for t, n in topics.items())
        for t in topics:
            assert channels[t]["encoding"] == "cdr" and channels[t]["schemaEncoding"] == "ros2msg"
        assert channels[f"{NS}/state"]["schemaName"] == "preterm_lung_msgs/msg/RespiratoryState"
        assert "float64 p_ao_cmh2o" in channels[f"{NS}/state"]["schema"]
    return got


def _in_thread(coro: Any) -> Any:
    """asyncio.run in a thread of its own (Playwright's sync API holds this thread's loop)."""
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            out["value"] = asyncio.run(coro)
        except BaseException as exc:  # noqa: BLE001 - re-raised below
            out["error"] = exc

    thread = threading.Thread(target=target)
    thread.start()
    thread.join(60)
    if "error" in out:
        raise out["error"]
    return out["value"]


def test_foxglove_state_and_breath_equal_what_ros_receives(monitor: Monitor,
                                                           ros: RosClient) -> None:
    from rclpy.serialization import deserialize_message

    from preterm_lung_msgs.msg import BreathMetrics, DeviceBreath, RespiratoryState

    url = monitor.wait_line("foxglove ws://", 10).split("foxglove ", 1)[1].strip()
    for rec in (ros.state, ros.breath, ros.device):  # type: ignore[attr-defined]
        rec.clear()
    stop = threading.Event()

    def spin() -> None:  # ROS subscribers receive for as long as the Foxglove client does
        while not stop.is_set():
            ros.executor.spin_once(timeout_sec=0.05)

    spinner = threading.Thread(target=spin, daemon=True)
    spinner.start()
    least = {f"{NS}/state": 200, f"{NS}/breath": 3, f"{NS_DEVICE}/device_breath": 3}
    try:
        got = _in_thread(_foxglove(url, {t: 2 * n for t, n in least.items()}, 3.0))
    finally:
        stop.set()
        spinner.join()

    def key(m: Any) -> tuple[int, int]:
        return (m.header.stamp.sec, m.header.stamp.nanosec)

    for topic, cls, rec in ((f"{NS}/state", RespiratoryState, ros.state),  # type: ignore[attr-defined]
                            (f"{NS}/breath", BreathMetrics, ros.breath),  # type: ignore[attr-defined]
                            (f"{NS_DEVICE}/device_breath", DeviceBreath, ros.device)):  # type: ignore[attr-defined]
        ros_by_stamp = {key(m): m for m in rec.msgs}
        decoded = [(ns, deserialize_message(raw, cls)) for ns, raw in got[topic]]
        both = [(ns, m) for ns, m in decoded if key(m) in ros_by_stamp]
        assert len(both) >= least[topic], (topic, len(decoded), len(ros_by_stamp), len(both))
        for log_ns, m in both:
            assert m == ros_by_stamp[key(m)], topic
            assert log_ns == key(m)[0] * 1_000_000_000 + key(m)[1]  # log time = simulated


# ----------------------------------------------------------------------- bag
def test_a_bag_in_the_page_shows_the_breaths_and_ttf_of_analyze(
        browser: Any, group: ProcessGroup, bag_run: Any) -> None:
    proc, path = bag_run
    assert proc.wait(timeout=240) == 0, proc.stderr.read()
    out = subprocess.run([str(VENV_PY), "-m", "preterm_lung_sim.cli.main", "analyze", str(path),
                          "--json"], cwd=REPO, capture_output=True, text=True, check=True,
                         timeout=120)
    expected = json.loads(out.stdout)
    assert expected["ttf_hours"] is not None and expected["breaths"] > 100
    bag_monitor = Monitor(group, ["--bag", str(path)])
    pg = browser.new_page(viewport=VIEWPORT, bypass_csp=True)  # its eval hooks
    pg.goto(bag_monitor.url)
    _wait(pg, "window.monitor.bag !== null", 60)
    assert pg.evaluate("window.monitor.bag.breaths") == expected["breaths"]
    assert pg.evaluate("window.monitor.bag.ttf_hours") == expected["ttf_hours"]
    assert pg.locator("#bag-breaths").inner_text() == str(expected["breaths"])
    assert pg.locator("#bag-ttf").inner_text() == f"{expected['ttf_hours']:.4f} h"
    # scrub with the slider (keyboard End: the last moment, the failing breath)
    pg.locator("#bag-slider").focus()
    pg.keyboard.press("End")
    _wait(pg, f"document.getElementById('bag-time').textContent.includes("
              f"'breath {expected['breaths']} of {expected['breaths']}')")
    _wait(pg, "window.monitor.beds().bag.alarms.includes('failure')")
    # back to 30 s before the failure: the F_rec,EI alarm, no failure yet
    t = expected["ttf_hours"] * 3600.0 - 30.0
    pg.evaluate(f"window.monitor.seek({t})")
    _wait(pg, f"Math.abs(window.monitor.beds().bag.lastT - {t}) < 1e-6")
    assert "failure" not in _bed_alarms(pg)
    IMG.mkdir(parents=True, exist_ok=True)
    pg.screenshot(path=str(IMG / "monitor_bag.png"))
    pg.close()


def _bed_alarms(pg: Any) -> list[str]:
    return list(pg.evaluate("window.monitor.beds().bag.alarms"))
