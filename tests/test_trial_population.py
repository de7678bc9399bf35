"""Population trials through the CLI (in-process policies on a Dask LocalCluster) and their
endpoints against independent numbers (no ROS)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import REPO

from preterm_lung_sim.trial import endpoints

CLI = REPO / ".venv" / "bin" / "preterm-lung"
MACHINE = ["wall_s", "cpu_s", "worker"]

POPULATION = """\
/**:
  ros__parameters:
    cohort: {patients: 8, seed: 5, sampler: sobol, max_hours: 0.15}
    arms:
      infant: {scenario: s3, variant: constant}
    distributions:
      chest_wall.d_w_cmh2o: {type: uniform, low: 0.4, high: 0.6}
      breathing.a_mus_cmh2o: {type: uniform, low: 1.6, high: 2.1}
"""


def trial(args: list[str], timeout: float = 400.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(CLI), "trial", *args, "--no-progress", "--workers", "1"],
                          capture_output=True, text=True, timeout=timeout, check=False)


@pytest.fixture(scope="module")
def population(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("pop") / "pop8.yaml"
    path.write_text(POPULATION)
    return path


def test_population_trial_cli_and_resume(population: Path, tmp_path: Path) -> None:
    out = tmp_path / "t"
    args = ["--cohort", str(population), "--policy", "vt_drop", "--policy-params",
            "fraction=0.9", "--observation", "device", "--references", "threshold",
            "--out", str(out)]
    done = trial(args)
    assert done.returncode == 0, done.stderr
    rows = pd.read_parquet(out / "results.parquet")
    assert len(rows) == 16 and set(rows["arm"]) == {"vt_drop", "threshold"}
    assert (rows["status"] == "ok").all()
    # paired: the same infants (sample index, seed, parameters) in both arms
    a, b = (rows[rows["arm"] == arm].set_index("sample_index") for arm in ("vt_drop", "threshold"))
    assert (a["seed"] == b["seed"]).all()
    assert np.array_equal(a["chest_wall.d_w_cmh2o"], b["chest_wall.d_w_cmh2o"])
    assert set(a["observation"]) == {"device"} and set(b["observation"]) == {"truth"}
    assert a["imposed_wob_mj_per_min"].gt(0).all() and b["imposed_wob_mj_per_min"].isna().all()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["reference"] == "threshold" and summary["complete"]
    assert "vt_drop" in summary["versus_reference"]
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 3 and "RMST" in html
    # resume: lose one part file; the rerun recomputes only those rows, identical to before
    parts = sorted((out / "results").glob("part-*.parquet"))
    lost = pd.read_parquet(parts[0])
    parts[0].unlink()
    again = trial(args)
    assert again.returncode == 0, again.stderr
    rerun = pd.read_parquet(out / "results.parquet")
    new_parts = sorted((out / "results").glob("part-*.parquet"))
    assert len(new_parts) == len(parts)
    pd.testing.assert_frame_equal(rerun.drop(columns=MACHINE), rows.drop(columns=MACHINE))
    assert set(lost["patient_id"]) <= set(rerun["patient_id"])
    # a changed trial in the same --out is refused in one line
    changed = trial([*args[:5], "fraction=0.8", *args[6:]])
    assert changed.returncode == 2 and "holds a different cohort" in changed.stderr
    assert "Traceback" not in changed.stderr


@pytest.mark.parametrize(("extra", "message"), [
    (["--policy", "nomodule_xyz:C"], "cannot import module 'nomodule_xyz'"),
    (["--policy", "threshold", "--policy-params", "trigger_frec=2"],
     "'trigger_frec' = 2 is outside the allowed range (0, 1]"),
    (["--policy", "threshold", "--observation", "device"],
     "reads only truth, not device"),
    (["--policy", "pi", "--references", "bogus"], "unknown reference 'bogus'"),
    (["--policy", "pi", "--sensor", "leak_l_min_at_5_cmh2o=99"],
     "'leak_l_min_at_5_cmh2o' = 99 is outside the allowed range [0, 30]"),
    (["--policy", "pi", "--max-horizon-h", "0"], "--max-horizon-h = 0.0 is outside"),
    (["--policy", "pi", "--decision-every-breaths", "0"],
     "--decision-every-breaths = 0 is outside the allowed range [1, 1000]"),
])
def test_population_bad_input_is_one_line(population: Path, extra: list[str],
                                          message: str) -> None:
    """In process (the parser and the checks of the CLI), one line each."""
    import argparse

    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.cli.trial_cmds import add_arguments, population_from_args

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    with pytest.raises(CliError) as info:
        population_from_args(parser.parse_args(["--cohort", str(population), *extra]))
    assert message in str(info.value) and "\n" not in str(info.value)


def test_decision_period_reaches_the_rows(population: Path, tmp_path: Path) -> None:
    """--decision-every-breaths N: part of the trial (its fingerprint) and of every row
    (the controller decides on the same breaths as a lockstep bed at N)."""
    import argparse

    from preterm_lung_sim.cli.trial_cmds import add_arguments, population_from_args
    from preterm_lung_sim.trial.population import plan, run_population_batch

    parser = argparse.ArgumentParser()
    add_arguments(parser)

    def first_batch(every: str) -> tuple[object, dict]:
        spec = population_from_args(parser.parse_args([
            "--cohort", str(population), "--policy", "threshold", "--policy-params",
            "trigger_frec=0.999", "--references", "none", "--decision-every-breaths", every,
            "--out", str(tmp_path / every)]))
        return spec, run_population_batch(next(plan(spec, set(), 3)))

    spec1, rows1 = first_batch("1")
    spec4, rows4 = first_batch("4")
    assert spec1.decision_every_breaths == 1 and spec4.decision_every_breaths == 4
    assert spec1.fingerprint() != spec4.fingerprint()
    assert "decision_every_breaths" not in spec1.as_dict()  # older trials resume as before
    assert rows1["sample_index"] == rows4["sample_index"] and set(rows4["status"]) == {"ok"}
    onsets1, onsets4 = rows1["cpap_start_s"], rows4["cpap_start_s"]
    assert all(np.isfinite(onsets1)) and onsets1 != onsets4  # CPAP waits for a decision
    assert all(b >= a for a, b in zip(onsets1, onsets4, strict=True))


def test_population_bad_input_exit_2(population: Path, tmp_path: Path) -> None:
    done = trial(["--cohort", str(population), "--policy", "nomodule_xyz:C", "--out",
                  str(tmp_path / "x")])
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert done.stderr.strip().splitlines() == [
        "preterm-lung trial: error: policy 'nomodule_xyz:C': cannot import module "
        "'nomodule_xyz' (No module named 'nomodule_xyz')"]


def test_endpoints_against_published_values() -> None:
    """Freireich et al. 6-MP leukaemia data (weeks): log-rank chi2 16.79, Cox (Efron)
    HR 4.82 [2.15, 10.8], KM medians 8 and 23; RMST of the all-event arm = mean time."""
    mp_t = [6, 6, 6, 7, 10, 13, 16, 22, 23, 6, 9, 10, 11, 17, 19, 20, 25, 32, 32, 34, 35]
    mp_e = [1] * 9 + [0] * 12
    ct_t = [1, 1, 2, 2, 3, 4, 4, 5, 5, 8, 8, 8, 8, 11, 11, 12, 12, 15, 17, 22, 23]

    def frame(t: list[int], e: list[int]) -> pd.DataFrame:
        return pd.DataFrame({"observed_s": np.array(t, float) * 3600.0,
                             "failed": np.array(e, bool), "status": "ok",
                             "sample_index": range(len(t))})

    vs = endpoints.compare(frame(mp_t, mp_e), frame(ct_t, [1] * 21))
    assert vs["logrank_chi2"] == pytest.approx(16.79, abs=0.01)
    assert vs["hazard_ratio"] == pytest.approx(4.82, abs=0.01)
    assert vs["hazard_ratio_ci"] == pytest.approx([2.15, 10.81], abs=0.01)
    km_ct = endpoints.km_endpoint(np.array(ct_t, float), np.ones(21, bool))
    km_mp = endpoints.km_endpoint(np.array(mp_t, float), np.array(mp_e, bool))
    assert (km_ct["median_h"], km_mp["median_h"]) == (8.0, 23.0)
    assert km_mp["surviving"][1] == pytest.approx(1 - 3 / 21)  # 3 events of 21 at week 6
    r = endpoints.rmst(np.array(ct_t, float), np.ones(21, bool), 23.0)
    assert r["rmst_h"] == pytest.approx(sum(ct_t) / 21)
    # hand-worked: 4 infants, events at 1 and 3 h, censored at 2 and 4 h, tau 4 h:
    # S = 3/4 on [1, 3), 3/4 * 1/2 = 3/8 on [3, 4]: RMST = 1 + 2 * 0.75 + 1 * 0.375
    r = endpoints.rmst(np.array([1.0, 2.0, 3.0, 4.0]), np.array([1, 0, 1, 0], bool), 4.0)
    assert r["rmst_h"] == pytest.approx(2.875)
