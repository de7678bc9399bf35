"""The bedside view without ROS and without a browser: the view model, the server's
refusals and limits, the bag view against ``analyze``, the command line's errors.

The page server runs in a thread of the test process with a fake ward (one bed fed
synthetic samples); a ``websockets`` client plays the page.  The browser and the
live patient are in tests/test_monitor_browser.py.
"""

from __future__ import annotations

import asyncio
import http.client
import json
import subprocess
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from conftest import REPO, VENV_PY
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.monitor import view as v
from preterm_lung_sim.monitor.server import (
    CLOSE_TIMEOUT_S,
    INPUT_RATE_PER_S,
    MAX_MESSAGE_BYTES,
    Log,
    MonitorServer,
)

TOKEN = "test-token-123"
RANGES = {"cpap": c.topic("cpap_pressure").value_range, "larynx":
          c.topic("larynx_resistance").value_range}


# ----------------------------------------------------------------- view model
def test_thin_bounds_and_keeps_the_last_sample() -> None:
    rows = np.arange(1000, dtype=float).reshape(-1, 1)
    out = v.thin(rows, 80)
    assert len(out) <= 80 and out[-1, 0] == 999.0
    assert np.all(np.diff(out[:, 0]) > 0)
    assert len(v.thin(rows[:50], 80)) == 50


def test_frec_alarm_levels_are_the_papers_triggers() -> None:
    assert v.FREC_LEVELS == (0.97, 0.95, 0.9)
    assert v.frec_alarm(0.99) is None
    assert v.frec_alarm(0.96).level == "low"     # type: ignore[union-attr]
    assert v.frec_alarm(0.94).level == "medium"  # type: ignore[union-attr]
    hit = v.frec_alarm(0.5)
    assert hit is not None and hit.level == "high" and "< 0.9" in hit.text


def test_wave_fields_are_state_fields() -> None:
    assert set(v.WAVE_FIELDS) <= set(c.STATE_FIELDS)


class FakeWall:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def _rows(t0: float, n: int, rate_hz: float = 100.0) -> np.ndarray:
    t = t0 + np.arange(n) / rate_hz
    return np.column_stack([t, *(np.sin(t + k) for k in range(len(v.WAVE_FIELDS)))])


def test_alarms_missing_stalled_lockstep_paused_failure() -> None:
    wall = FakeWall()
    bed = v.BedState("/bed1", wall=wall)
    assert bed.alarms(wall()) == []
    wall.t += v.MISSING_S + 0.1
    assert [a.id for a in bed.alarms(wall())] == ["missing"]
    bed.add_samples(_rows(0.0, 10))
    bed.add_diagnostics(0, "running", {"sim_time_s": "0.09", "paused": "False",
                                       "breath_sync": "off"})
    assert bed.alarms(wall()) == []
    wall.t += v.STALL_S + 0.1
    bed.add_diagnostics(0, "running", {"sim_time_s": "0.09", "paused": "False",
                                       "breath_sync": "off"})
    assert [a.id for a in bed.alarms(wall())] == ["stalled"]
    bed.add_diagnostics(0, "running", {"sim_time_s": "0.09", "paused": "False",
                                       "breath_sync": "on"})
    assert [a.id for a in bed.alarms(wall())] == ["lockstep_waiting"]
    bed.add_diagnostics(0, "paused", {"sim_time_s": "0.09", "paused": "True"})
    assert [a.id for a in bed.alarms(wall())] == ["paused"]
    bed.add_breath({"f_rec_ei": 0.05, "apnea": True, "failed": True}, 1.0)
    ids = [a.id for a in bed.alarms(wall())]
    assert {"failure", "apnea", "frec_0.9", "paused"} <= set(ids)
    wall.t += v.MISSING_S + 1
    assert "missing" in [a.id for a in bed.alarms(wall())]


class _Controller:
    """A paced-runner sink with ``peers`` breath_ack publishers that never ack."""

    def __init__(self, peers: int) -> None:
        self.peers = peers
        self.reports: list[Any] = []

    def samples(self, *args: Any) -> None:
        pass

    def breaths(self, *args: Any) -> None:
        pass

    def clock(self, *args: Any) -> None:
        pass

    def applied(self, *args: Any) -> None:
        pass

    def log(self, *args: Any) -> None:
        pass

    def diagnostics(self, report: Any) -> None:
        self.reports.append(report)

    def ack_peers(self) -> int:
        return self.peers


def test_lockstep_waiting_is_read_from_what_the_patient_reports() -> None:
    """The patient's own runner in lockstep: breath 0 held for a controller, then a
    breath held for its ack; the bed shows lockstep waiting, never 'stalled'."""
    from preterm_lung_sim.interface.scenario import load_scenario
    from preterm_lung_sim.runner.paced import PatientRunner, Settings

    wall = FakeWall()
    sink = _Controller(peers=0)
    runner = PatientRunner(load_scenario("s3"), Settings.from_values(
        {"real_time_factor": 0.0, "breath_sync": True, "breath_sync_timeout_s": 3600.0,
         "breath_sync_start_timeout_s": 3600.0}), sink, monotonic=wall)
    bed = v.BedState("/bed1", wall=wall)

    def show() -> list[str]:
        r = runner.report()
        bed.add_diagnostics(r.level, r.message, r.values)
        return [a.id for a in bed.alarms(wall())]

    runner.run_once()  # no controller yet: breath 0 is held
    assert runner.report().values["breath_sync"] == v.SYNC_GATE
    assert show() == ["lockstep_waiting"]  # at once, not after STALL_S
    wall.t += v.STALL_S + 1.0
    assert show() == ["lockstep_waiting"]  # still held: not 'stalled'
    sink.peers = 1  # a controller appears, never acks: the first breath is held
    while runner.breaths_published == 0:
        runner.run_once()
    runner.run_once()
    assert runner.report().values["breath_sync"] == v.SYNC_ON
    assert show() == []
    wall.t += v.STALL_S + 1.0
    assert show() == ["lockstep_waiting"]


def test_device_measured_values_reach_the_frame() -> None:
    from preterm_lung_sim.recording.definitions import message_text

    fields = message_text(c.DEVICE_BREATH)
    keys = [d["key"] for d in v.layout()["device"]]
    assert keys and all(f" {k}" in fields for k in keys)
    bed = v.BedState("/bed1", wall=FakeWall())
    assert "device" not in bed.frame(80) and bed.snapshot(80)["device"] is None
    bed.add_device({"breath_index": 7, "tidal_volume_ml": 5.5, "leak_l_min": float("nan")},
                   8.0)
    frame = bed.frame(80)
    assert frame["device"]["tidal_volume_ml"] == 5.5 and frame["device"]["t_end_s"] == 8.0
    assert frame["device"]["leak_l_min"] is None  # NaN = not measured
    assert "device" not in bed.frame(80)  # sent once
    assert bed.snapshot(80)["device"]["breath_index"] == 7


def test_a_missing_patient_is_one_log_line_until_it_is_back() -> None:
    wall = FakeWall()
    bed = v.BedState("/bed9", wall=wall)
    assert bed.presence() is None
    wall.t += v.MISSING_S + 0.1
    assert bed.presence() == "no patient on /bed9"
    assert [bed.presence() for _ in range(5)] == [None] * 5  # once, not every frame
    bed.add_samples(_rows(0.0, 10))
    assert bed.presence() == "patient /bed9 is back"
    wall.t += v.MISSING_S + 0.1
    assert bed.presence() == "patient /bed9 silent for 3 s"
    assert bed.presence() is None


def test_a_new_patient_in_the_namespace_starts_a_new_view() -> None:
    """A patient restarted in the same namespace: its time starts again at 0; the bed
    forgets the old run (window, trend, numerics) instead of waiting, 'stalled', until the
    new time passes the old, and the page is told (epoch)."""
    wall = FakeWall()
    bed = v.BedState("/bed1", wall=wall)
    for k in range(30):
        bed.add_samples(_rows(k * 10.0, 1000))
        bed.add_breath({"f_rec_ei": 0.99}, k * 10.0 + 9.0)
        bed.frame(80)
    assert bed.sim_time_s == pytest.approx(299.99) and bed.frame(80)["status"]["epoch"] == 0
    bed.add_breath({"f_rec_ei": 0.98}, 1.0)  # the new patient's first breath
    bed.add_samples(_rows(0.0, 150))
    wall.t += v.STALL_S + 0.5
    bed.add_samples(_rows(1.5, 50))
    frame = bed.frame(80)
    assert frame["status"]["epoch"] == 1 and frame["status"]["sim_time_s"] == pytest.approx(1.99)
    assert "stalled" not in [a["id"] for a in frame["status"]["alarms"]]
    assert frame["breath"]["f_rec_ei"] == 0.98 and len(bed.trend.points) == 1
    assert max(bed.snapshot(10_000)["samples"]["t"]) < 2.0 and bed.window_rows() <= 80


def test_memory_is_flat_over_an_hour_of_simulated_time() -> None:
    """An hour at 100 Hz and a breath per second, read one frame per 4 s of simulated
    time (25x real time): the window and the trend stay bounded."""
    wall = FakeWall()
    bed = v.BedState("/", wall=wall)
    sizes = []
    for k in range(900):
        t0 = k * 4.0
        bed.add_samples(_rows(t0, 400))
        for b in range(4):
            bed.add_breath({"f_rec_ei": 0.99, "eelv_ml": 25.0, "tidal_volume_ml": 6.0,
                            "p_ao_cmh2o": 0.0}, t0 + b + 1)
        wall.t += 0.04
        frame = bed.frame(80)
        assert len(frame["samples"]["t"]) <= 80
        sizes.append((bed.window_rows(), len(bed.trend.points)))
    assert bed.sim_time_s == pytest.approx(3600.0)
    window = [s[0] for s in sizes]
    assert max(window[100:]) == max(window[-100:]) <= 20 * 80
    assert len(bed.trend.points) <= v.TREND_MAX and bed.trend.stride == 1  # 3600 < 4096
    trend = v.Trend(max_points=100)
    for i in range(10_000):
        trend.add([i])
    assert len(trend.points) <= 100 and trend.stride >= 64


# -------------------------------------------------------------- server harness
class FakeWard:
    """A live Source with one bed and a record of the controls it was asked for."""

    mode = "live"

    def __init__(self) -> None:
        self.bed = v.BedState("/")
        self.calls: list[tuple[str, str, float | None]] = []
        self._t = 0.0

    def hello(self) -> dict[str, Any]:
        return {"mode": "live", "beds": ["/"], "layout": v.layout()}

    def snapshot(self, max_points: int) -> dict[str, Any]:
        return {"beds": {"/": self.bed.snapshot(max_points)}}

    def frame(self, max_points: int) -> dict[str, Any] | None:
        self.bed.add_samples(_rows(self._t, 4))
        self._t += 0.04
        return {"beds": {"/": self.bed.frame(max_points)}}

    def seek(self, t_s: float) -> dict[str, Any]:
        raise ValueError

    def control(self, bed: str, action: str, value: float | None) -> tuple[bool, str]:
        self.calls.append((bed, action, value))
        return True, f"{action} done"


class ServerThread:
    def __init__(self, controls: bool = True) -> None:
        self.ward = FakeWard()
        self.lines: list[str] = []
        self.server = MonitorServer(self.ward, controls=controls, token=TOKEN if controls else None,
                                    ranges=RANGES, log=Log(self.lines.append, every_s=0.0))
        self._ready = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self._ready.wait(10)

    def _run(self) -> None:
        async def main() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            await self.server.run(self._stop, lambda url: self._ready.set())
        asyncio.run(main())

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.server.port}/ws"

    def close(self) -> None:
        assert self._loop is not None and self._stop is not None
        self._loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)


@pytest.fixture
def srv() -> Iterator[ServerThread]:
    s = ServerThread()
    yield s
    s.close()


async def _until(ws: Any, kind: str, timeout: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while True:
        msg = json.loads(await asyncio.wait_for(ws.recv(), deadline - time.monotonic()))
        if msg["type"] == kind:
            return msg


def run(coro: Any) -> Any:
    return asyncio.run(coro)


# ------------------------------------------------------------------- server
def test_page_and_assets_are_served_with_a_strict_policy(srv: ServerThread) -> None:
    with urllib.request.urlopen(srv.url + "/") as resp:
        body = resp.read().decode()
        assert resp.status == 200 and "/static/monitor.js" in body
        assert "default-src 'self'" in resp.headers["Content-Security-Policy"]
        assert resp.headers["Referrer-Policy"] == "no-referrer"
    with urllib.request.urlopen(srv.url + "/static/monitor.js") as resp:
        assert resp.headers["Content-Type"].startswith("text/javascript")
    for path in ("/static/../server.py", "/etc/passwd", "/static/nothing.js"):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(srv.url + path)
        assert err.value.code == 404


def test_a_client_that_keeps_its_socket_does_not_hold_the_exit() -> None:
    """A client holding a connection after a response (here the 404's, as a browser's
    keep-alive does) delays the server's stop by at most CLOSE_TIMEOUT_S (was 10 s)."""
    s = ServerThread()
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(s.url + "/nothing")
    t0 = time.monotonic()
    s.close()
    assert not s.thread.is_alive()
    assert time.monotonic() - t0 < CLOSE_TIMEOUT_S + 2.0
    err.value.close()


def test_other_origin_and_other_host_are_refused(srv: ServerThread) -> None:
    async def go() -> None:
        with pytest.raises(InvalidStatus) as err:
            async with connect(srv.ws, origin="http://evil.example"):  # type: ignore[arg-type]
                pass
        assert err.value.response.status_code == 403
        conn = http.client.HTTPConnection("127.0.0.1", srv.server.port, timeout=5)
        conn.request("GET", "/", headers={"Host": "rebind.example:80"})  # DNS rebinding
        assert conn.getresponse().status == 403
        conn.close()
        # the page's own origin is accepted
        async with connect(srv.ws, origin=srv.url) as ws:  # type: ignore[arg-type]
            hello = await _until(ws, "hello")
            assert hello["beds"] == ["/"] and hello["controls"] is True
            frame = await _until(ws, "frame")
            assert frame["beds"]["/"]["samples"]["t"]
    run(go())
    assert any("refused a WebSocket from origin 'http://evil.example'" in line
               for line in srv.lines)
    assert any("Host 'rebind.example:80'" in line for line in srv.lines)


def test_controls_need_the_token(srv: ServerThread) -> None:
    async def go() -> list[dict[str, Any]]:
        replies = []
        async with connect(srv.ws) as ws:
            for msg in ({"action": "cpap", "value": 5.0},
                        {"action": "cpap", "value": 5.0, "token": "guess"},
                        {"action": "cpap", "value": 50.0, "token": TOKEN},
                        {"action": "cpap", "value": "5", "token": TOKEN},
                        {"action": "cpap", "value": 5.0, "token": TOKEN, "bed": "/other"},
                        {"action": "rm -rf", "token": TOKEN},
                        {"action": "cpap", "value": 5.0, "token": TOKEN},
                        {"action": "pause", "token": TOKEN}):
                await ws.send(json.dumps({"type": "control", "bed": "/", **msg}))
                replies.append(await _until(ws, "control_reply"))
        return replies

    replies = run(go())
    assert [r["ok"] for r in replies] == [False] * 6 + [True, True]
    assert "token" in replies[0]["message"] and "token" in replies[1]["message"]
    assert "outside the allowed range [0, 30]" in replies[2]["message"]
    assert "must be a number" in replies[3]["message"]
    assert "unknown bed" in replies[4]["message"] and "unknown action" in replies[5]["message"]
    assert srv.ward.calls == [("/", "cpap", 5.0), ("/", "pause", None)]


def test_controls_off_refuses_even_the_right_token() -> None:
    s = ServerThread(controls=False)
    try:
        async def go() -> dict[str, Any]:
            async with connect(s.ws) as ws:
                hello = await _until(ws, "hello")
                assert hello["controls"] is False
                await ws.send(json.dumps({"type": "control", "bed": "/", "action": "reset",
                                          "token": TOKEN}))
                return await _until(ws, "control_reply")
        reply = run(go())
        assert not reply["ok"] and "controls are off" in reply["message"]
        assert s.ward.calls == []
    finally:
        s.close()


def test_bad_input_is_one_line_and_everything_stays_up(srv: ServerThread) -> None:
    async def go() -> None:
        async with connect(srv.ws) as ws:
            await ws.send("{not json")
            assert "malformed" in (await _until(ws, "error"))["error"]
            await ws.send(json.dumps([1, 2]))
            assert "malformed" in (await _until(ws, "error"))["error"]
            await ws.send(b"\x00\x01")
            assert "binary" in (await _until(ws, "error"))["error"]
            await ws.send(json.dumps({"type": "launch"}))
            assert "unknown type" in (await _until(ws, "error"))["error"]
        # a flood: beyond the rate the rest is dropped, not queued, and logged once a burst
        async with connect(srv.ws) as ws:
            n = int(INPUT_RATE_PER_S * 6)
            for i in range(n):
                await ws.send(json.dumps({"type": "ping", "seq": i}))
            await ws.send(json.dumps({"type": "ping", "seq": -1}))
            pongs = 0
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline:
                try:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), 0.5))
                except TimeoutError:
                    break
                pongs += msg["type"] == "pong"
            assert 0 < pongs < n
        # an oversized message closes that connection with 1009; the server goes on
        async with connect(srv.ws, max_size=None) as ws:
            await _until(ws, "hello")
            await ws.send("x" * (MAX_MESSAGE_BYTES + 1))
            with pytest.raises(ConnectionClosed) as err:
                for _ in range(1000):
                    await asyncio.wait_for(ws.recv(), 5)
            assert err.value.rcvd is not None and err.value.rcvd.code == 1009
        async with connect(srv.ws) as ws:
            assert (await _until(ws, "frame"))["beds"]["/"]["samples"]["t"]
    run(go())
    text = "\n".join(srv.lines)
    assert "malformed message" in text and "dropping messages" in text
    assert f"a message over {MAX_MESSAGE_BYTES} bytes" in text
    assert all("\n" not in line for line in srv.lines)


# ------------------------------------------------------------------ bag view
@pytest.fixture(scope="module")
def bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("monitor") / "s3"
    subprocess.run([str(VENV_PY), "-m", "preterm_lung_sim.cli.main", "simulate", "s3",
                    "--record", str(path), "--max-hours", "0.4"], cwd=REPO, check=True,
                   capture_output=True, timeout=240)
    return path


@pytest.mark.slow  # simulates and records 0.3 h (~10 s), analyses it twice
def test_bag_view_is_analyze(bag: Path) -> None:
    from preterm_lung_sim.monitor.bag import BagView

    out = subprocess.run([str(VENV_PY), "-m", "preterm_lung_sim.cli.main", "analyze", str(bag),
                          "--json"], cwd=REPO, check=True, capture_output=True, text=True,
                         timeout=120)
    expected = json.loads(out.stdout)
    view = BagView(bag)
    summary = view.summary()
    assert summary["breaths"] == expected["breaths"] > 100
    assert summary["ttf_hours"] == expected["ttf_hours"] is not None
    start, end = view.span_s
    window = view.window(end)
    t = np.asarray(window["samples"]["t"])
    assert len(t) > 1000 and t[-1] == pytest.approx(end) and t[0] >= end - v.WINDOW_S - 0.011
    assert window["breath"]["breaths_so_far"] == expected["breaths"]
    assert [a["id"] for a in window["status"]["alarms"]][:1] == ["failure"]
    early = view.window(start + 30.0)
    assert early["status"]["alarms"] == [] and early["breath"]["breaths_so_far"] < 40
    # bounded memory: every 2nd, 4th, ... sample beyond the cap, the same span
    small = BagView(bag, max_samples=10_000)
    assert small.stride >= 8 and len(small.samples) <= 10_000
    assert small.span_s[0] == pytest.approx(start) and small.span_s[1] == pytest.approx(
        end, abs=small.stride * 0.01)


# --------------------------------------------------------------- command line
@pytest.mark.parametrize(("args", "words"), [
    (["--bag", "/nonexistent/bag"], "no such bag"),
    (["--bag", "x", "--controls"], "need a live patient"),
    (["--namespace", "bad ns"], "not a ROS namespace"),
    (["--host", "example.org"], "not an IP address"),
    (["--port", "70000"], "outside [0, 65535]"),
])
def test_cli_errors_are_one_line(args: list[str], words: str,
                                capsys: pytest.CaptureFixture[str],
                                monkeypatch: pytest.MonkeyPatch) -> None:
    from preterm_lung_sim.cli.main import main

    monkeypatch.chdir(REPO)
    try:
        code = main(["monitor", *args])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert words in lines[-1] and "Traceback" not in err, err


# ------------------------------------------------------------------ Foxglove
def test_shipped_foxglove_layout_is_generated_and_names_real_fields() -> None:
    from preterm_lung_sim.monitor.foxglove_relay import LAYOUT_PATH, patient_layout, shipped_layouts
    from preterm_lung_sim.recording.definitions import message_text

    assert LAYOUT_PATH in shipped_layouts()
    for path_, text in shipped_layouts().items():
        assert (REPO / path_).read_text() == text, f"regenerate {path_} with patient_layout()"
    shipped = (REPO / LAYOUT_PATH).read_text()
    assert shipped == patient_layout()
    fields = {t.recorded_name: message_text(t.msg_type) for t in c.TOPICS}  # the contract's
    paths = [p["value"] for p in _walk_paths(json.loads(shipped))]
    assert len(paths) >= 8
    for path in paths:
        topic, field = path.split(".", 1)
        assert f" {field}" in fields[topic], path
    assert {p.split(".", 1)[0] for p in paths} == {"/state", "/breath", "/device_breath"}
    assert '"/bed2/device_breath.tidal_volume_ml"' in patient_layout("/bed2")


def _classic_layout_faults(layout: dict[str, Any], namespace: str = "/") -> list[str]:
    """What keeps a layout from loading as the classic Studio JSON (Foxglove's *Import from
    file*, Lichtblick): every leaf of the binary split tree a ``configById`` panel and back,
    every Plot path on a contract topic, a ``playbackConfig``, titles without empty units."""
    faults: list[str] = []
    for key in ("configById", "layout", "globalVariables", "userNodes"):
        if key not in layout:
            faults.append(f"no {key}")
    playback = layout.get("playbackConfig")
    if not isinstance(playback, dict) or "speed" not in playback:
        faults.append("no playbackConfig.speed")
    config_by_id = layout.get("configById", {})
    leaves: list[str] = []

    def walk(node: Any) -> None:
        if isinstance(node, str):
            leaves.append(node)
        elif isinstance(node, dict) and {"first", "second", "direction"} <= node.keys():
            if node["direction"] not in ("row", "column"):
                faults.append(f"direction {node['direction']}")
            walk(node["first"])
            walk(node["second"])
        else:
            faults.append(f"not a split node or panel id: {str(node)[:60]}")

    walk(layout.get("layout"))
    if not leaves:
        faults.append("no panels in layout")
    faults += [f"{leaf} not in configById" for leaf in leaves if leaf not in config_by_id]
    faults += [f"{pid} not in layout" for pid in config_by_id if pid not in leaves]
    topics = {v.resolve(namespace, t.name) for t in c.TOPICS}  # the contract's, in the bed
    for pid, config in config_by_id.items():
        if "!" not in pid:
            faults.append(f"panel id {pid} is not Type!name")
        titles = {config.get(k) for k in ("foxglovePanelTitle", "lichtblickPanelTitle")}
        if len(titles) != 1 or None in titles or "()" in str(titles):
            faults.append(f"{pid} titles {titles}")
        if pid.startswith("Plot!"):
            if config.get("legendDisplay") != "floating":
                faults.append(f"{pid} legend {config.get('legendDisplay')}")
            for series in config.get("paths", []):
                if series["value"].split(".", 1)[0] not in topics:
                    faults.append(f"{pid} path {series['value']} not on a contract topic")
    return faults


def test_shipped_foxglove_layouts_are_classic_studio_layouts() -> None:
    from preterm_lung_sim.monitor import foxglove_relay as fr

    for path_, text in fr.shipped_layouts().items():
        assert _classic_layout_faults(json.loads(text)) == [], path_
    bed = json.loads(fr.patient_layout("/bed2"))
    assert _classic_layout_faults(bed, "/bed2") == []
    assert _classic_layout_faults(bed) != []  # not the default bed's topics
    assert {s["value"].split(".")[0] for s in _walk_paths(bed)} == {
        "/bed2/state", "/bed2/breath", "/bed2/device_breath"}
    # the whole-run layout has no following window (Lichtblick: stuck on a bag), the live one 15 s
    widths = {path_: {cfg.get("followingViewWidth")
                      for cfg in json.loads(text)["configById"].values() if cfg.get("isSynced")}
              for path_, text in fr.shipped_layouts().items()}
    assert widths == {fr.LAYOUT_PATH: {None}, fr.LIVE_LAYOUT_PATH: {v.WINDOW_S}}
    # the previous shipped file (foxglove-sdk's layout model) is refused
    sdk_format = {"version": 1, "content": {"type": "split", "direction": "row", "items": [
        {"proportion": 1, "content": {"type": "panel", "panelType": "Plot", "title": "F_rec,EI ()",
                                      "config": {"paths": [{"value": "/breath.f_rec_ei"}]}}}]}}
    assert {"no configById", "no layout", "no playbackConfig.speed"} <= set(
        _classic_layout_faults(sdk_format))


def _walk_paths(node: Any) -> Iterator[dict[str, Any]]:
    if isinstance(node, dict):
        for key, value in node.items():
            if key == "paths":
                yield from value
            else:
                yield from _walk_paths(value)
    elif isinstance(node, list):
        for item in node:
            yield from _walk_paths(item)
