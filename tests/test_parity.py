"""One scenario means one infant on every path (issue 14's parity test).

One scenario file with a horizon, an apnea, a ``set`` event and a CPAP
event runs through every way the product runs a patient:

* ``run_batch`` (the one loop, breath metrics only) -- the reference;
* an in-process trial policy (``control.loop.run_policy``, the ``none`` policy);
* ``preterm-lung simulate FILE --json``;
* ``preterm-lung simulate FILE --record BAG`` + ``analyze BAG --json``;
* the patient node over DDS in ``publish_mode`` breaths and samples (its own
  ``record_path`` bag, analysed);
* a cohort whose arm is the file: the row of one sampled infant, and
  ``cohort --export-patient`` of that row run again by ``simulate``.

Tolerances, and why: paths that integrate the same steps are bit-identical
(breath cuts of 1 or 5000 breaths end at breath boundaries, which are
integrator stops anyway: ``run_batch``, the policy loop, the node in breaths
mode).  Paths that take 100 Hz samples stop the adaptive integrator at every
sample instant, so they agree with the unsampled ones to the solver's
tolerance (rtol 3e-4: asserted 2e-3 relative on every breath metric) and,
among themselves (the node's 10 ms chunks against ``simulate --record``'s 60 s
chunks, whose ends are sample instants too), to 1e-6.  Every path must apply
all three events and stop at the horizon; none may fail early.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import REPO, ProcessGroup
from test_node_support import RosClient, diag_values, start_node

from preterm_lung_sim.control.loop import run_policy
from preterm_lung_sim.control.policies import NonePolicy
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.recording.analysis import analyze_bag
from preterm_lung_sim.runner.engine import BreathCollector, Engine, run_batch, sampled

HORIZON_H = 0.1
SCENARIO = {
    "name": "parity",
    "preset": "high_cw",
    "horizon_h": HORIZON_H,
    "events": [
        {"at_s": 60.0, "apnea_s": 20.0},
        {"at_s": 150.0, "set": {"breathing.a_mus_cmh2o": 1.7}},
        {"at_s": 240.0, "cpap_pressure_cmh2o": 5.0},
    ],
}
#: analysis series -> breath metric column
SERIES = {"tidal_volume_ml": bl.M_VT, "eelv_ml": bl.M_EELV, "eilv_ml": bl.M_EILV,
          "c_l_ml_cmh2o": bl.M_CL}
CLI = Path(sys.executable).parent / "preterm-lung"


def cli(env: dict[str, str], *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(CLI), *map(str, args)], capture_output=True, text=True,
                          timeout=600, cwd=REPO, env=env)


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("parity") / "parity.yaml"
    path.write_text(yaml.safe_dump(SCENARIO, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def reference(scenario_file: Path) -> tuple[object, np.ndarray]:
    outcome, metrics = run_batch(load_scenario(str(scenario_file)))
    assert not outcome.failed and outcome.stop == "horizon"
    assert outcome.simulated_s == pytest.approx(HORIZON_H * 3600.0)
    assert [c.source for c in outcome.history].count("scenario") == 3
    cpap = metrics[:, bl.M_PAO]
    assert cpap[0] == 0.0 and cpap[-1] == 5.0  # the CPAP event is in force at the end
    assert metrics[:, bl.M_APNEA].sum() == 1.0  # exactly one apnea
    return outcome, metrics


def _breaths_equal(got: dict[str, np.ndarray], metrics: np.ndarray, rtol: float) -> None:
    assert len(got["tidal_volume_ml"]) == len(metrics)
    for key, col in SERIES.items():
        if rtol == 0.0:
            np.testing.assert_array_equal(got[key], metrics[:, col], err_msg=key)
        else:
            np.testing.assert_allclose(got[key], metrics[:, col], rtol=rtol, atol=1e-9,
                                       err_msg=key)


def test_policy_loop_is_bit_identical_to_run_batch(scenario_file: Path, reference) -> None:
    _, metrics = reference
    collector = BreathCollector()
    result = run_policy(NonePolicy(), load_scenario(str(scenario_file)), sinks=[collector])
    assert result.outcome.stop == "horizon" and not result.outcome.failed
    np.testing.assert_array_equal(collector.metrics, metrics)


def test_simulate_json_honours_horizon_and_events(scenario_file: Path, reference,
                                                   ros_env: dict[str, str]) -> None:
    outcome, metrics = reference
    out = cli(ros_env, "simulate", scenario_file, "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["ttf_hours"] is None  # today's main: failure at 0.2997 h (events dropped)
    assert result["simulated_hours"] == pytest.approx(HORIZON_H)
    assert result["events_applied"] == 3
    assert result["breaths"] == len(metrics) == outcome.breaths


def test_simulate_record_and_analyze(scenario_file: Path, reference, ros_env: dict[str, str],
                                     tmp_path: Path) -> None:
    _, metrics = reference
    bag = tmp_path / "cli_bag"
    out = cli(ros_env, "simulate", scenario_file, "--record", bag, "--json")
    assert out.returncode == 0, out.stderr
    analysis = analyze_bag(bag)
    assert analysis.ttf_hours is None and not analysis.truncated
    assert analysis.simulated_hours == pytest.approx(HORIZON_H, abs=1e-4)
    assert [e.kind for e in analysis.events] == ["cpap"]  # today's main: 0 events
    _breaths_equal(analysis.series, metrics, 2e-3)
    # the same cut in process: bit-identical
    collector = BreathCollector()
    Engine(load_scenario(str(scenario_file)), [collector], sampled(100.0, 60.0)).run()
    _breaths_equal(analysis.series, collector.metrics, 0.0)


def _node_bag(env: dict[str, str], scenario_file: Path, bag: Path, mode: str) -> Path:
    from diagnostic_msgs.msg import DiagnosticArray

    from preterm_lung_sim.nodes import _qos

    with ProcessGroup(env=env) as pg:
        proc = start_node(pg, "patient_node", [
            "-p", f"scenario:={scenario_file}", "-p", "real_time_factor:=0.0",
            "-p", f"publish_mode:={mode}", "-p", f"record_path:={bag}"],
            log=bag.parent / f"{mode}.log")
        client = RosClient(f"parity_{mode}")
        try:
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            client.wait_for(lambda: len(diag) > 0 and diag.last.status[0].message
                            .startswith("horizon reached"), 240.0, "the horizon", proc)
            values = diag_values(diag.last)
            assert values["events_applied"] == "3" and values["failed"] == "False"
        finally:
            client.close()
        pg.stop()
        assert proc.returncode == 0, (bag.parent / f"{mode}.log").read_text()[-2000:]
    return bag


@pytest.mark.parametrize("mode", ["breaths", "samples"])
def test_node_over_dds(mode: str, scenario_file: Path, reference, ros_env: dict[str, str],
                       tmp_path: Path) -> None:
    _, metrics = reference
    analysis = analyze_bag(_node_bag(ros_env, scenario_file, tmp_path / f"node_{mode}", mode))
    assert analysis.ttf_hours is None and not analysis.truncated
    if mode == "breaths":  # the same steps as run_batch: bit-identical
        _breaths_equal(analysis.series, metrics, 0.0)
    else:
        _breaths_equal(analysis.series, metrics, 2e-3)
        collector = BreathCollector()
        Engine(load_scenario(str(scenario_file)), [collector], sampled(100.0, 60.0)).run()
        _breaths_equal(analysis.series, collector.metrics, 1e-6)


def test_cohort_row_and_exported_patient(scenario_file: Path, ros_env: dict[str, str],
                                         tmp_path: Path) -> None:
    from preterm_lung_sim.cohort.engine import plan_batches
    from preterm_lung_sim.cohort.spec import spec_from_mapping
    from preterm_lung_sim.cohort.worker import run_batch as run_cohort_batch

    spec_map = {"cohort": {"name": "parity", "patients": 3, "seed": 7, "sampler": "lhs",
                           "max_hours": 1.0},
                "arms": {"file": {"scenario": str(scenario_file)}},
                "distributions": {"chest_wall.d_w_cmh2o": {"type": "uniform", "low": 0.46,
                                                           "high": 0.50}}}
    spec_path = tmp_path / "cohort.yaml"
    spec_path.write_text(yaml.safe_dump({"/**": {"ros__parameters": spec_map}}))
    spec = spec_from_mapping(spec_map)
    arm = spec.arms[0]
    assert arm.max_hours == HORIZON_H and len(arm.events) == 3  # the file's, not dropped
    row = {k: v[1] for k, v in run_cohort_batch(next(plan_batches(spec, set(), 3))).items()}
    assert row["status"] == "ok" and row["censored"]
    out = cli(ros_env, "cohort", spec_path, "--export-patient", "1")
    assert out.returncode == 0, out.stderr
    exported = tmp_path / "p1.yaml"
    exported.write_text(out.stdout)
    sim = cli(ros_env, "simulate", exported, "--json")
    assert sim.returncode == 0, sim.stderr
    result = json.loads(sim.stdout)
    assert result["events_applied"] == 3 and result["ttf_hours"] is None
    assert result["breaths"] == row["breaths"]
    assert result["simulated_hours"] * 3600.0 == pytest.approx(row["observed_s"], abs=1e-9)
