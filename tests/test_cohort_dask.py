"""Virtual cohorts on a Dask LocalCluster of 2 single-threaded worker processes.

Small cohorts of the high-C_w infant (TTF about 0.3 h, ~0.1-0.3 s of CPU per
patient) keep the module well under a minute. TTF values are never pinned:
a cohort row is compared with a direct run of the same parameters instead.
The tests that kill a worker run last but one: they restart shared workers.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import REPO, ProcessGroup

from preterm_lung_sim.cohort import results
from preterm_lung_sim.cohort.engine import RunStats, run_cohort
from preterm_lung_sim.cohort.report import write_report
from preterm_lung_sim.cohort.sampling import design
from preterm_lung_sim.cohort.spec import CohortSpec, load_cohort
from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params
from preterm_lung_sim.runner.engine import run_batch, run_scenario

distributed = pytest.importorskip("distributed")

#: Columns that depend on the machine, not on the patient.
RUN_COLUMNS = ("wall_s", "cpu_s", "worker")
#: Module prefixes of ROS 2 Python packages (and of the project's ROS nodes).
ROS_PACKAGES = ("rclpy", "rcl_", "rosidl", "rmw", "ament_index_python", "builtin_interfaces",
                "std_msgs", "preterm_lung_msgs", "preterm_lung_sim.nodes")


@pytest.fixture(scope="module")
def client() -> Iterator[Any]:
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                           host="127.0.0.1", dashboard_address=None, silence_logs=40)
    cl = Client(cluster)
    try:
        yield cl
    finally:
        cl.close()
        cluster.close()


def write_cohort(path: Path, patients: int, arms: dict[str, Any], distributions: dict,
                 sampler: str = "sobol", max_hours: float = 1.0, seed: int = 11,
                 batch_size: int = 0) -> CohortSpec:
    body = {"cohort": {"patients": patients, "seed": seed, "sampler": sampler,
                       "max_hours": max_hours, "batch_size": batch_size},
            "arms": arms, "distributions": distributions}
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": body}}, sort_keys=False))
    return load_cohort(path)


HIGH_CW = {"chest_wall.d_w_cmh2o": {"type": "triangular", "low": 0.4, "mode": 0.48,
                                    "high": 0.6},
           "breathing.a_mus_cmh2o": {"type": "normal", "mean": 1.85, "sd": 0.1,
                                     "low": 1.7, "high": 2.0}}


def comparable(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.drop(columns=list(RUN_COLUMNS)).sort_values("patient_id").reset_index(
        drop=True)


@pytest.fixture(scope="module")
def two_arm(client: Any, tmp_path_factory: pytest.TempPathFactory) -> tuple[
        CohortSpec, Path, RunStats]:
    """Table 5 s3 and s13 (CPAP at 0.95) for the same 5 infants, 0.5 h horizon."""
    tmp = tmp_path_factory.mktemp("two_arm")
    spec = write_cohort(tmp / "c.yaml", 5, {"no_cpap": {"scenario": "s3"},
                                            "cpap": {"scenario": "s13"}}, HIGH_CW,
                        max_hours=0.5)
    out = tmp / "out"
    return spec, out, run_cohort(spec, out, client=client)


def test_small_cohort_end_to_end(client: Any, two_arm: tuple[CohortSpec, Path, RunStats]
                                 ) -> None:
    """Two arms, summary, report, PNGs; no ROS module in the workers."""
    spec, out, stats = two_arm
    assert stats.complete and stats.rows_written == 10 and not stats.failed_batches
    rows = results.read_results(out)
    assert rows["patient_id"].tolist() == list(range(10))
    assert (rows["status"] == "ok").all()
    # Censoring is exactly "no failure by the horizon".
    assert (rows["failed"] != rows["censored"]).all()
    cens = rows[rows["censored"]]
    assert np.isnan(cens["ttf_s"]).all() and (cens["observed_s"] >= 1800.0 - 1e-6).all()
    fail = rows[rows["failed"]]
    assert (fail["ttf_s"] == fail["observed_s"]).all() and (fail["ttf_s"] <= 1800.0).all()
    # The same infant (sample index) runs in both arms with the same parameters.
    a, b = rows[rows["arm"] == "no_cpap"], rows[rows["arm"] == "cpap"]
    for name in spec.parameter_names:
        assert a[name].tolist() == b[name].tolist()
    assert a["cpap_start_s"].isna().all()
    summary = write_report(spec, rows, out)
    for name in ("report.md", "summary.json", "survival.png", "ttf_histogram.png",
                 "ttf_vs_parameters.png"):
        assert (out / name).stat().st_size > 0, name
    saved = json.loads((out / "summary.json").read_text())
    assert saved["complete"] and set(saved["arms"]) == {"no_cpap", "cpap"}
    pair = saved["paired"]["cpap vs no_cpap"]
    assert pair["pairs"] == 5 and pair["longer"] + pair["shorter"] + pair["undecided"] == 5
    assert "The same infants across arms" in (out / "report.md").read_text()
    for name, arm in summary["arms"].items():
        part = rows[rows["arm"] == name]
        assert arm["failed"] == int(part["failed"].sum())
        surv = arm["survival"]["surviving"]
        assert surv[0] == 1.0 and all(x >= y for x, y in zip(surv, surv[1:], strict=False))
        assert math.isclose(surv[-1], 1.0 - part["failed"].mean())  # one common horizon
    # No ROS in the worker processes after running patients.
    loaded = client.run(lambda: sorted(m for m in sys.modules if m.startswith(ROS_PACKAGES)))
    assert all(mods == [] for mods in loaded.values()), loaded


def test_cohort_row_equals_direct_simulate_run(two_arm: tuple[CohortSpec, Path, RunStats],
                                               tmp_path: Path) -> None:
    """A row's TTF and breaths equal `preterm-lung simulate` on a hand-built scenario YAML.

    The YAML is written here from the row's sampled values and Table 5 s3's definition
    (preset high_cw, constant f, no CPAP, no permanent closure), not by the cohort code.
    """
    spec, out, _ = two_arm
    rows = results.read_results(out)
    failed = rows[(rows["arm"] == "no_cpap") & rows["failed"]]
    assert len(failed), "no s3 patient failed within 0.5 h (s3 fails at ~0.3 h)"
    row = failed.iloc[-1]
    sampled = {n: float(row[n]) for n in spec.parameter_names}
    scenario: dict[str, Any] = {"preset": "high_cw",
                                "breathing": {"rate_mode": "constant", "apnea": False},
                                "interventions": {"cpap_trigger_f_rec": 0.0},
                                "volume_loss": {"permanent_closure_fraction": 0.0}}
    for name, value in sampled.items():
        group, _, key = name.partition(".")
        scenario.setdefault(group, {})[key] = value
    path = tmp_path / "patient.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": scenario}}))
    proc = subprocess.run([sys.executable, "-m", "preterm_lung_sim.cli.main", "simulate",
                           str(path), "--max-hours", "0.5", "--json"],
                          capture_output=True, text=True, timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    direct = json.loads(proc.stdout)
    assert direct["ttf_hours"] is not None
    assert direct["ttf_hours"] == row["ttf_s"] / 3600.0  # simulate prints ttf_s / 3600
    assert direct["breaths"] == row["breaths"]
    # A CPAP row against a direct Patient of Table 5 s13 with the same sampled values:
    # identical TTF (or both censored) and CPAP from the first breath run at 5 cmH2O.
    cp = rows[rows["arm"] == "cpap"].iloc[0]
    outcome, metrics = run_batch(Scenario("s13", scenario_params(
        TABLE5["s13"], overrides={n: float(cp[n]) for n in spec.parameter_names})),
        max_hours=0.5)
    assert (outcome.ttf_s is None) == bool(cp["censored"])
    if outcome.ttf_s is not None:
        assert outcome.ttf_s == cp["ttf_s"]
    assert len(metrics) == cp["breaths"]
    on = np.nonzero(metrics[:, bl.M_PAO] == 5.0)[0]
    if len(on):
        assert metrics[on[0], bl.M_START] == cp["cpap_start_s"]
    assert metrics[0, bl.M_VT] == cp["vt_start_ml"] and metrics[-1, bl.M_EELV] == cp[
        "eelv_end_ml"]


def test_one_bad_patient_is_a_row_and_the_cohort_goes_on(client: Any, tmp_path: Path) -> None:
    """Exactly one inadmissible patient: initial V_c >= V_c,max (2.5 ml).

    A Latin hypercube of 6 points puts exactly one point in each sixth of
    [low, high]; the bounds make the last sixth exactly [2.5, 2.9998] ml, so one
    and only one patient is inadmissible (params.validate), by construction.
    """
    low = 0.001
    high = low + 6 / 5 * (2.5 - low)
    spec = write_cohort(tmp_path / "c.yaml", 6, {"s3": {"scenario": "s3"}},
                        {"initial.v_c_ml": {"type": "uniform", "low": low, "high": high}},
                        sampler="lhs", max_hours=0.1)
    values = design(spec)[:, 0]
    assert int((values >= 2.5).sum()) == 1
    out = tmp_path / "out"
    stats = run_cohort(spec, out, client=client)
    assert stats.complete and not stats.failed_batches
    rows = results.read_results(out)
    assert len(rows) == 6
    bad = rows[rows["status"] != "ok"]
    assert len(bad) == 1
    assert bad["status"].iloc[0] == "invalid"
    assert bad["initial.v_c_ml"].iloc[0] >= 2.5
    assert "initial.v_c_ml" in bad["message"].iloc[0]
    good = rows[rows["status"] == "ok"]
    assert (good["breaths"] > 0).all()
    summary = write_report(spec, rows, out)
    assert summary["arms"]["s3"]["not_ok"] == {"invalid": 1}
    assert "Patients without a result" in (out / "report.md").read_text()


def test_sobol_dominant_parameter_for_high_cw(client: Any, tmp_path: Path) -> None:
    """Finite Sobol indices; A_mus dominates TTF at high C_w (each input +-10% of s3's).

    Prediction from the model, not from the output: failure is volume loss
    1 - F_rec(P_el at EI) >= 0.9 and every volume-loss rule (model/volume_loss.py)
    is driven by the open fraction at a P_el of the breath, so TTF grows with the
    P_el levels of the breath, chiefly PIP. PIP = P_el,EE + the tidal swing; the
    swing is the muscle pressure (Eq 13, amplitude A_mus) shared between lung and
    chest wall in proportion C_w / (C_w + C_L). At high C_w (Table 4: C_w = 10,
    C_L = 2.6 ml/cmH2O) ~80% of the muscle pressure lands on the lung, and the
    swing is ~2/3 of PIP (~2.3 of ~3.4 cmH2O), so +-10% A_mus moves PIP by ~+-7%.
    The chest-wall width d_w (Eq 9) acts only through P_el(FRC) (~1 cmH2O, and
    sub-linearly: x5 d_w between the presets gives x2.2 P_el(FRC)) and, in the
    opposite direction, through C_w's share of the swing (larger d_w = stiffer
    chest wall = smaller share): a few % of PIP at most, partly cancelling.
    R_ve only changes the viscoelastic lag (R_ve C_ve = 0.1 s against a 1 s
    breath). Hence S_T(A_mus) must exceed the others' several-fold.
    """
    pm10 = {"type": "uniform", "low": 0.9, "high": 1.1, "relative": True}
    dists = {"breathing.a_mus_cmh2o": pm10, "chest_wall.d_w_cmh2o": pm10,
             "viscoelastic.r_ve_cmh2o_s_l": pm10}
    spec = write_cohort(tmp_path / "c.yaml", 40, {"s3": {"scenario": "s3"}}, dists,
                        sampler="saltelli", max_hours=1.5, seed=5)
    assert spec.patients == 40 and spec.saltelli_base_samples == 8
    out = tmp_path / "out"
    run_cohort(spec, out, client=client)
    rows = results.read_results(out)
    summary = write_report(spec, rows, out)
    sob = summary["sobol"]["s3"]
    assert sob["fraction_censored"] == 0.0
    values = [v for p in sob["parameters"].values() for v in p.values()]
    assert all(isinstance(v, float) and math.isfinite(v) for v in values)
    st = {k: v["ST"] for k, v in sob["parameters"].items()}
    assert sob["dominant"] == "breathing.a_mus_cmh2o"
    others = st["chest_wall.d_w_cmh2o"] + st["viscoelastic.r_ve_cmh2o_s_l"]
    assert st["breathing.a_mus_cmh2o"] > 4.0 * max(others, 0.0)
    assert (out / "sobol_indices.png").stat().st_size > 0


def _wait_for(cond: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_interrupted_run_resumes_to_the_uninterrupted_table(client: Any,
                                                           tmp_path: Path) -> None:
    """Ctrl-C (SIGINT to the CLI's process group) mid-run, then resume = one clean run.

    The interrupted run is the real CLI with its own local cluster; it must exit 130
    leaving only complete, readable part files, and import no ROS module.
    """
    cohort = tmp_path / "c.yaml"
    spec = write_cohort(cohort, 16, {"s3": {"scenario": "s3"}}, HIGH_CW, batch_size=2)
    reference = tmp_path / "ref"
    run_cohort(spec, reference, client=client)
    ref_rows = results.read_results(reference)
    out = tmp_path / "int"
    code = ("import sys\nfrom preterm_lung_sim.cli.main import main\nrc = main(sys.argv[1:])\n"
            f"mods = sorted(m for m in sys.modules if m.startswith({ROS_PACKAGES!r}))\n"
            "print('ROS_MODULES', mods, flush=True)\nsys.exit(rc)\n")
    env = dict(os.environ)
    with ProcessGroup(env=env) as pg:
        proc = pg.start([sys.executable, "-c", code, "cohort", str(cohort), "--out", str(out),
                         "--workers", "2"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                        text=True)
        _wait_for(lambda: len(list((out / "results").glob("part-*.parquet"))) >= 2
                  or proc.poll() is not None, 90, "two finished batches")
        os.killpg(proc.pid, signal.SIGINT)  # as Ctrl-C in a terminal: the whole group
        stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr and "Traceback" not in stderr, stderr
    assert "ROS_MODULES []" in stdout
    partial = results.read_results(out)  # every part file readable
    assert 2 <= len(partial) < 16
    seen: list[int] = []

    def record(stats: RunStats) -> None:
        seen.append(stats.rows_written)

    stats = run_cohort(spec, out, client=client, on_batch=record)
    assert stats.done_before == len(partial)
    assert stats.rows_written == 16 - len(partial) and seen
    resumed = results.read_results(out)
    pd.testing.assert_frame_equal(comparable(resumed), comparable(ref_rows))
    # A second rerun has nothing left to do.
    again = run_cohort(spec, out, client=client)
    assert again.done_before == 16 and again.rows_written == 0


def test_killed_worker_loses_no_rows(client: Any, tmp_path: Path) -> None:
    """SIGKILL one worker process while it runs a batch: every row still arrives once."""
    spec = write_cohort(tmp_path / "c.yaml", 24, {"s3": {"scenario": "s3"}}, HIGH_CW,
                        batch_size=3, seed=12)
    pids = client.run(os.getpid)
    victim_addr, victim_pid = sorted(pids.items())[0]
    out = tmp_path / "out"
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["stats"] = run_cohort(spec, out, client=client)
        except BaseException as exc:  # noqa: BLE001 - reported by the assertion below
            box["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    _wait_for(lambda: any((out / "results").glob("part-*.parquet")) if (
        out / "results").exists() else False, 90, "a first finished batch")
    _wait_for(lambda: bool(client.processing().get(victim_addr)), 30,
              "a batch running on the victim")
    os.kill(victim_pid, signal.SIGKILL)
    thread.join(timeout=180)
    assert not thread.is_alive(), "cohort did not finish after the worker was killed"
    assert "error" not in box, box.get("error")
    stats = box["stats"]
    assert stats.complete and not stats.failed_batches
    rows = results.read_results(out)
    assert rows["patient_id"].tolist() == list(range(24))
    assert (rows["status"] == "ok").all()
    assert f":{victim_pid}" not in " ".join(client.run(lambda: f":{os.getpid()}").values())
    # The rerun batches give the same patients as a direct run would: spot-check one.
    row = rows.iloc[-1]
    outcome = run_scenario(Scenario("s3", scenario_params(TABLE5["s3"], overrides={
        n: float(row[n]) for n in spec.parameter_names})), max_hours=1.0)
    if row["failed"]:
        assert outcome.ttf_s == row["ttf_s"]
    else:
        assert outcome.ttf_s is None


def test_an_infant_that_kills_its_worker_is_an_error_row(client: Any, tmp_path: Path) -> None:
    """A controller that SIGKILLs its worker on one infant (a crash, the OOM killer): the
    scheduler gives up on the batch (KilledWorker), the engine reruns its infants one at a
    time; the others are rows as usual, the crashing one is a row of status error saying
    why. Nothing is lost, nothing is written twice."""
    from preterm_lung_sim.trial.population import (
        ArmSpec,
        infant_seed,
        make_population,
        run_population,
    )

    cohort = write_cohort(tmp_path / "c.yaml", 3, {"infant": {"scenario": "s3"}}, HIGH_CW,
                          max_hours=0.05)
    spec = make_population(cohort, [ArmSpec("crash", "crashing_controller:CrashOnInfant",
                                            (("sample", 1),))])
    scheduler = client.cluster.scheduler  # in this process (LocalCluster)
    allowed = scheduler.allowed_failures
    scheduler.allowed_failures = 0  # KilledWorker at the first death (default: the 4th)
    out = tmp_path / "out"
    try:
        stats = run_population(spec, out, client=client, batch_size=3)
    finally:
        scheduler.allowed_failures = allowed
    assert stats.complete and not stats.failed_batches
    ids = [i for p in sorted((out / "results").glob("part-*.parquet"))
           for i in pd.read_parquet(p)["patient_id"]]
    assert sorted(ids) == [0, 1, 2]  # each row once
    rows = results.read_results(out)
    assert rows["status"].tolist() == ["ok", "error", "ok"], rows["message"].tolist()
    assert rows.loc[1, "message"].startswith("KilledWorker: the worker process died")
    assert rows.loc[1, "seed"] == infant_seed(cohort.seed, 1)  # the same infant, paired


def test_existing_scheduler_and_worker_processes(client: Any, tmp_path: Path) -> None:
    """`dask scheduler` + `dask worker` on 127.0.0.1, used via --scheduler: same table."""
    spec = write_cohort(tmp_path / "c.yaml", 4, {"s3": {"scenario": "s3"}}, HIGH_CW,
                        max_hours=0.5, seed=21)
    local = tmp_path / "local"
    run_cohort(spec, local, client=client)
    sched_file = tmp_path / "scheduler.json"
    dask = str(Path(sys.executable).with_name("dask"))
    with ProcessGroup(env=dict(os.environ)) as pg:
        pg.start([dask, "scheduler", "--host", "127.0.0.1", "--port", "0",
                  "--dashboard-address", "127.0.0.1:0", "--scheduler-file", str(sched_file)],
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        _wait_for(sched_file.exists, 60, "the scheduler file")
        _wait_for(lambda: "address" in sched_file.read_text(), 10, "the scheduler address")
        address = json.loads(sched_file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        pg.start([dask, "worker", address, "--nworkers", "1", "--nthreads", "1",
                  "--host", "127.0.0.1", "--dashboard-address", "127.0.0.1:0"],
                 stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        remote = tmp_path / "remote"
        stats = run_cohort(spec, remote, scheduler=address)
        assert stats.complete and stats.workers == 1
    pd.testing.assert_frame_equal(comparable(results.read_results(remote)),
                                  comparable(results.read_results(local)))
