"""The four Table 3 infants, recorded by the patient node and fitted (issue 18's acceptance).

Each preset runs as the real ``patient_node`` (a scenario file: the preset with
``horizon_h: 0.02``, 72 s; ``real_time_factor 0``; ``record_path``): the node
records what it publishes into its own rosbag2 MCAP, and ``preterm-lung fit`` reads
that bag blind with ``--prior auto`` (the fit picks the Table 3 prior whose
pre-fit matches best). The fit must name the right infant and every fitted
parameter's 95% interval must hold the preset's value. A cross fit (low C_w from
the high C_w prior, d_w five-fold off) must find it too.

The four nodes run at once, each in its own process group; readiness is the live
bag reaching the horizon (no DDS peer is needed: the node records what it
publishes), then SIGINT and a clean exit. The module uses ``ros_env``, so
``make test`` runs it in its ROS pass (its own xdist group beside the serial
``dds`` group: no test client talks to these nodes).
"""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
import yaml
from conftest import ProcessGroup
from test_node_support import start_node

from preterm_lung_sim.cli.main import main
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.model.params import to_flat_dict
from preterm_lung_sim.recording.analysis import analyze_bag
from preterm_lung_sim.recording.bag_reader import BagError, open_bag

PRESETS = ("high_cw", "high_cw_braking", "low_cw", "low_cw_braking")
HORIZON_H = 0.02  # 72 s of breathing at 60 br/min


def _fit(capsys, bag, out, *extra: str) -> dict:
    capsys.readouterr()
    assert main(["fit", str(bag), "--out", str(out), "--profile", "0", "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def _simulated_hours(bag: Path) -> float:
    """Simulated time readable so far from a bag the node is still writing."""
    try:
        return analyze_bag(bag).simulated_hours
    except BagError:  # not created yet, or its first chunk not flushed yet
        return 0.0


@pytest.fixture(scope="module")
def bags(tmp_path_factory, ros_env):
    root = tmp_path_factory.mktemp("presets")
    out: dict[str, Path] = {}
    procs: dict[str, subprocess.Popen] = {}
    with ProcessGroup(env=ros_env) as pg:
        for name in PRESETS:
            scenario = root / f"{name}.yaml"
            scenario.write_text(yaml.safe_dump({"name": name, "preset": name,
                                                "horizon_h": HORIZON_H}))
            out[name] = root / name
            procs[name] = start_node(pg, "patient_node", [
                "-p", f"scenario:={scenario}", "-p", "real_time_factor:=0.0",
                "-p", f"record_path:={out[name]}"], log=root / f"{name}.log")
        deadline = time.monotonic() + 120.0
        waiting = set(PRESETS)
        while waiting and time.monotonic() < deadline:
            for name in sorted(waiting):
                if procs[name].poll() is not None:
                    pytest.fail(f"{name}: node exited ({procs[name].returncode}): "
                                f"{(root / f'{name}.log').read_text()[-2000:]}")
                if _simulated_hours(out[name]) >= HORIZON_H - 1e-9:
                    waiting.discard(name)
            time.sleep(0.2)
        assert not waiting, f"no horizon in the live bags of {sorted(waiting)}"
        for name in PRESETS:
            procs[name].send_signal(signal.SIGINT)
        for name in PRESETS:
            assert procs[name].wait(timeout=30) == 0, \
                (root / f"{name}.log").read_text()[-2000:]
    for name, bag in out.items():
        meta = open_bag(bag).metadata
        assert meta["run"]["recorder"] == "patient_node", meta["run"]
        analysis = analyze_bag(bag)
        assert not analysis.truncated
        assert analysis.simulated_hours == pytest.approx(HORIZON_H, abs=1e-6), name
    return out


def _within(result: dict, preset: str) -> list[str]:
    truth = to_flat_dict(load_scenario(preset).params)
    bad = []
    for e in result["estimates"]:
        if e["name"] in truth and not e["lower"] <= truth[e["name"]] <= e["upper"]:
            bad.append(f"{e['name']} {e['value']:.6g} [{e['lower']:.6g}, {e['upper']:.6g}] "
                       f"vs {truth[e['name']]:.6g}")
    return bad


@pytest.mark.parametrize("preset", PRESETS)
def test_node_recorded_preset_comes_back_within_its_intervals(bags, preset, tmp_path,
                                                               capsys):
    result = _fit(capsys, bags[preset], tmp_path / "fit")
    assert result["prior"] == preset, result["prior_costs"]
    assert not _within(result, preset)
    assert result["residual_rms"]["flow"] < 1e-3  # the engine's own equations, noise-free
    assert result["duration_s"] > 70.0
    html = (tmp_path / "fit" / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "Identifiability" in html
    again = load_scenario(str(tmp_path / "fit" / "fitted_infant.yaml")).params
    truth = to_flat_dict(load_scenario(preset).params)
    for e in result["estimates"]:
        if e["name"] in truth:
            assert abs(to_flat_dict(again)[e["name"]] - e["value"]) <= 1e-12 * abs(e["value"])


def test_low_cw_from_the_high_cw_prior(bags, tmp_path, capsys):
    result = _fit(capsys, bags["low_cw"], tmp_path / "fit", "--prior", "high_cw")
    assert result["prior"] == "high_cw"
    d_w = next(e for e in result["estimates"] if e["name"] == "chest_wall.d_w_cmh2o")
    assert abs(d_w["value"] / 2.4 - 1.0) < 1e-3
    assert not _within(result, "low_cw")
