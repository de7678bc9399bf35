"""``preterm-lung analyze`` / ``preterm-lung replay`` as subprocesses."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO, BackgroundNode, ProcessGroup
from mcap.writer import Writer as McapWriter

from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params
from preterm_lung_sim.recording.batch import record_run
from preterm_lung_sim.runner.engine import run_scenario

_SCRIPT = REPO / ".venv" / "bin" / "preterm-lung"
CLI = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "preterm_lung_sim.cli.main"]
S3 = scenario_params(TABLE5["s3"], "constant")


def run_cli(env: dict[str, str], *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=env)


@pytest.fixture(scope="module")
def bags(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("cli_bags")
    record_run(S3, root / "s3", max_hours=1.0, metadata={"scenario": "s3"})
    record_run(S3, root / "short", max_hours=3.0 / 3600.0)
    record_run(S3, root / "long", max_hours=20.0 / 3600.0)
    return {"s3": root / "s3", "short": root / "short", "long": root / "long"}


def test_analyze_json_plots_csv(bags: dict[str, Path], ros_env: dict[str, str],
                                tmp_path: Path) -> None:
    ref = run_scenario(Scenario("s3", S3), max_hours=1.0)
    out = run_cli(ros_env, "analyze", bags["s3"], "--json", "--plot", tmp_path / "figs",
                  "--csv", tmp_path / "series.csv")
    assert out.returncode == 0, out.stderr
    assert out.stderr == ""
    data = json.loads(out.stdout)
    assert data["ttf_hours"] == pytest.approx(ref.ttf_s / 3600.0, rel=1e-12)
    assert data["ttf_hours"] == data["metadata"]["result"]["ttf_hours"]
    assert data["breaths"] == ref.breaths and data["truncated"] is False
    assert data["metadata"]["run"]["scenario"] == "s3"
    assert "static_curves" not in data["metadata"]
    names = sorted(Path(p).name for p in data["plots"])
    assert names == ["fig2_pv_curves.png", "fig3_waveforms.png", "fig4_volumes.png",
                     "fig5_compliance.png"]
    for p in data["plots"]:
        assert Path(p).read_bytes()[:4] == b"\x89PNG"
    with open(tmp_path / "series.csv", newline="") as fp:
        rows = list(csv.DictReader(fp))
    assert len(rows) == data["breaths"]
    assert float(rows[0]["tidal_volume_ml"]) == data["series_summary"]["first_tidal_volume_ml"]
    assert float(rows[-1]["failed"]) == 1.0


def test_analyze_text(bags: dict[str, Path], ros_env: dict[str, str]) -> None:
    ref = run_scenario(Scenario("s3", S3), max_hours=1.0)
    out = run_cli(ros_env, "analyze", bags["s3"])
    assert out.returncode == 0, out.stderr
    ttf = f"time to failure: {ref.ttf_s / 3600.0:.4f} h\n"
    assert ttf in out.stdout and "scenario: s3" in out.stdout
    assert "truncated" not in out.stdout


def _foreign(path: Path, profile: str) -> Path:
    with open(path, "wb") as fp:
        w = McapWriter(fp)
        w.start(profile=profile, library="test")
        sid = w.register_schema("Point", "jsonschema", b'{"type": "object"}')
        cid = w.register_channel("/points", "json", sid)
        w.add_message(cid, 1, b'{"x": 1}', 1)
        w.finish()
    return path


def _bad(kind: str, tmp: Path, good: Path) -> Path:
    if kind == "missing":
        return tmp / "nope"
    if kind == "empty":
        (tmp / "empty.mcap").write_bytes(b"")
        return tmp / "empty.mcap"
    if kind == "random":
        (tmp / "random.mcap").write_bytes(os.urandom(5000))
        return tmp / "random.mcap"
    if kind == "text":
        (tmp / "notes.txt").write_text("not a bag\n")
        return tmp / "notes.txt"
    if kind == "empty_dir":
        (tmp / "d").mkdir()
        return tmp / "d"
    if kind == "json_profile":
        return _foreign(tmp / "json.mcap", "")
    if kind == "foreign_schema":
        return _foreign(tmp / "ros2json.mcap", "ros2")
    if kind == "corrupt_header":
        data = bytearray((good / "s3_0.mcap").read_bytes()[:300])
        data[8] = 0x77
        (tmp / "hdr.mcap").write_bytes(bytes(data))
        return tmp / "hdr.mcap"
    raise AssertionError(kind)


BAD = ("missing", "empty", "random", "text", "empty_dir", "json_profile", "foreign_schema",
       "corrupt_header")


@pytest.mark.parametrize("kind", BAD)
def test_analyze_bad_files(kind: str, bags: dict[str, Path], ros_env: dict[str, str],
                           tmp_path: Path) -> None:
    out = run_cli(ros_env, "analyze", _bad(kind, tmp_path, bags["s3"]), "--json")
    assert out.returncode == 2
    assert out.stdout == ""
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("preterm-lung analyze: error: "), out.stderr
    assert "Traceback" not in out.stderr


def test_analyze_truncated_copy(bags: dict[str, Path], ros_env: dict[str, str],
                                tmp_path: Path) -> None:
    """A copy cut mid-file (as after a crash): reported as truncated, with what it holds."""
    data = (bags["s3"] / "s3_0.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    out = run_cli(ros_env, "analyze", tmp_path / "cut.mcap", "--json")
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout)
    assert got["truncated"] is True and got["ttf_hours"] is None
    assert 300 < got["breaths"] < 1080
    assert got["metadata"]["parameters"]
    assert out.stderr.startswith("preterm-lung analyze: warning:")


@pytest.mark.parametrize("args,needle", [
    (("--rate", "0"), "--rate must be a finite number > 0"),
    (("--topics", "/no_such_topic"), "topics not in"),
])
def test_replay_bad_arguments(args: tuple[str, ...], needle: str, bags: dict[str, Path],
                              ros_env: dict[str, str]) -> None:
    out = run_cli(ros_env, "replay", bags["short"], *args)
    assert out.returncode == 2
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], out.stderr


def test_replay_bad_file(ros_env: dict[str, str], tmp_path: Path) -> None:
    (tmp_path / "x.mcap").write_text("garbage")
    out = run_cli(ros_env, "replay", tmp_path / "x.mcap")
    assert out.returncode == 2
    assert out.stderr.strip() == f"preterm-lung replay: error: not an MCAP file: {tmp_path}/x.mcap"


class _Listener(BackgroundNode):
    """In-process subscriber: (send time, simulated ns) of /clock and the breath indices."""

    def __init__(self, breath_qos_depth: int = 1000) -> None:
        from rosgraph_msgs.msg import Clock

        from preterm_lung_msgs.msg import BreathMetrics
        from preterm_lung_sim.recording.qos import default_qos
        from preterm_lung_sim.recording.ros_types import dict_to_profile, subscription_qos

        super().__init__("replay_listener")
        self.clock: list[tuple[float, int]] = []
        self.breaths: list[int] = []
        clock_qos = subscription_qos("/clock")
        clock_qos.depth = 5000  # best effort as the replayed publisher; deep: no drops if slow
        self.node.create_subscription(Clock, "/clock", self._on_clock, clock_qos)
        self.node.create_subscription(BreathMetrics, "/breath",
                                      lambda m: self.breaths.append(m.breath_index),
                                      dict_to_profile(default_qos("/breath")[0], "/breath"))
        self.start()

    def _on_clock(self, msg: object, info: dict) -> None:
        # the publisher's send time (independent of this process' scheduling)
        c = msg.clock  # type: ignore[attr-defined]
        self.clock.append((info["source_timestamp"] * 1e-9, c.sec * 1_000_000_000 + c.nanosec))


@pytest.mark.parametrize("rate,bag", [(1.0, "short"), (10.0, "long")])
def test_replay_timing(rate: float, bag: str, bags: dict[str, Path], ros_env: dict[str, str],
                       process_group: ProcessGroup) -> None:
    """Replayed /clock follows the recorded simulated time scaled by the rate (within 5%)."""
    pytest.importorskip("rclpy")
    recorded_s = 3.0 if bag == "short" else 20.0
    listener = _Listener()
    try:
        cmd = [*CLI, "replay", str(bags[bag]), "--rate", str(rate),
               "--wait-for-subscribers", "2", "--delay", "0.2"]  # our /clock and /breath
        proc = process_group.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True)
        out, err = proc.communicate(timeout=60)
        deadline = time.monotonic() + 5  # the last messages may still be in flight
        while len(listener.breaths) < recorded_s and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    n_msgs = int(round(recorded_s * 100)) + 1
    assert out.strip() == f"replayed {n_msgs * 6 + int(recorded_s) + 2} messages from {bags[bag]}"
    assert listener.breaths == list(range(int(recorded_s)))
    clock = listener.clock
    assert len(clock) > 0.9 * n_msgs  # best effort on localhost: (almost) all arrive
    wall = clock[-1][0] - clock[0][0]
    sim = (clock[-1][1] - clock[0][1]) * 1e-9
    assert sim > 0.9 * recorded_s
    assert wall == pytest.approx(sim / rate, rel=0.05), (wall, sim, rate)
    sims = [c[1] for c in clock]
    assert sims == sorted(sims)


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_simulate_record_signal_finalises(sig: int, code: int, ros_env: dict[str, str],
                                          process_group: ProcessGroup, tmp_path: Path) -> None:
    """SIGINT/SIGTERM during ``simulate --record``: a complete (not truncated) bag."""
    from preterm_lung_sim.recording.analysis import analyze_bag
    from preterm_lung_sim.recording.bag_reader import BagError, open_bag

    bag_dir = tmp_path / "sig"
    proc = process_group.start([*CLI, "simulate", "s5", "--max-hours", "24", "--record",
                                str(bag_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)

    def breaths() -> int:
        try:
            return analyze_bag(bag_dir).breaths
        except BagError:
            return 0

    deadline = time.monotonic() + 60
    while breaths() < 120 and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == code, err
    bag = open_bag(bag_dir)
    assert not bag.truncated
    assert bag.metadata["result"]["error"].startswith(
        "KeyboardInterrupt" if sig == signal.SIGINT else "SystemExit")
    assert analyze_bag(bag_dir).breaths >= 120
