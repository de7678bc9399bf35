"""Virtual cohorts without Dask: cohort files, distributions, designs, survival, rows.

The Dask engine (LocalCluster, resume, killed worker, Sobol) is in
test_cohort_dask.py.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import REPO

from preterm_lung_sim.cohort import worker as runner
from preterm_lung_sim.cohort.distributions import Distribution
from preterm_lung_sim.cohort.sampling import design, unit_design
from preterm_lung_sim.cohort.spec import load_cohort, spec_from_mapping
from preterm_lung_sim.cohort.survival import Z95, kaplan_meier
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.model.patient import SolverError
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params

EXAMPLES = sorted((REPO / "config" / "cohorts").glob("*.yaml"))


def mapping(**cohort: object) -> dict:
    head = {"patients": 8, "seed": 3, "sampler": "sobol", "max_hours": 1.0, **cohort}
    return {"cohort": head, "arms": {"s3": {"scenario": "s3"}},
            "distributions": {"chest_wall.d_w_cmh2o":
                              {"type": "uniform", "low": 0.4, "high": 0.6}}}


def test_example_cohorts_load() -> None:
    assert len(EXAMPLES) >= 2
    for path in EXAMPLES:
        spec = load_cohort(path)
        assert spec.n_rows == spec.patients * len(spec.arms) > 0
        assert spec.distributions
        if spec.sampler == "saltelli":
            assert spec.patients % (len(spec.distributions) + 2) == 0


@pytest.mark.parametrize("change, needle", [
    (lambda m: m["distributions"].update({"lung.nope": {"type": "uniform", "low": 0, "high": 1}}),
     "unknown parameter 'lung.nope'"),
    (lambda m: m["distributions"].update(
        {"lung.d_f_cmh2o": {"type": "uniform", "low": 0.0, "high": 1.0}}),
     "distributions.lung.d_f_cmh2o.low"),
    (lambda m: m["distributions"].update(
        {"lung.d_f_cmh2o": {"type": "gamma", "low": 0.1, "high": 1.0}}),
     "must be one of uniform, normal, lognormal, triangular"),
    (lambda m: m["distributions"].update(
        {"lung.d_f_cmh2o": {"type": "normal", "mean": 2.0, "sd": 0.1, "low": 0.1, "high": 1}}),
     "mean = 2: must lie in [low, high]"),
    (lambda m: m["distributions"].update(
        {"breathing.rate_window_breaths": {"type": "uniform", "low": 10, "high": 20}}),
     "not a real-valued parameter"),
    (lambda m: m["cohort"].pop("seed"), "missing 'cohort.seed'"),
    (lambda m: m["cohort"].update(sampler="random"), "cohort.sampler = 'random'"),
    (lambda m: m["cohort"].update(patients=0), "cohort.patients = 0"),
    (lambda m: m["cohort"].update(sampler="saltelli", patients=2), "needs at least 3"),
    (lambda m: m["arms"].update(bad={"scenario": "s99"}), "arms.bad: scenario = 's99'"),
    (lambda m: m["arms"].update(bad={"preset": "high_cw", "lung": {"gamma": 2.0}}),
     "arms.bad: parameter 'lung.gamma' = 2.0 is outside the allowed range"),
    (lambda m: m["cohort"].update(max_hours=-1), "cohort.max_hours = -1"),
])
def test_bad_cohort_files_give_one_line_errors(change, needle) -> None:
    m = mapping()
    change(m)
    with pytest.raises(ParameterError) as err:
        spec_from_mapping(m, source="f.yaml")
    assert needle in str(err.value)
    assert "\n" not in str(err.value)


def test_cli_bad_file_exit_2_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from preterm_lung_sim.cli.main import main

    m = mapping()
    m["distributions"]["lung.d_f_cmh2o"] = {"type": "uniform", "low": 0.3, "high": 200.0}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump({"/**": {"ros__parameters": m}}))
    code = main(["cohort", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "lung.d_f_cmh2o.high" in lines[0] and "(0, 100]" in lines[0]
    assert not (tmp_path / "o").exists()


def test_distributions_respect_bounds_and_shape() -> None:
    u = (np.arange(20000) + 0.5) / 20000
    tri = Distribution.from_mapping("t", {"type": "triangular", "low": 1, "mode": 2, "high": 6})
    x = tri.ppf(u)
    assert x.min() >= 1 and x.max() <= 6
    assert abs(x.mean() - 3.0) < 0.01  # (low + mode + high) / 3
    norm = Distribution.from_mapping("n", {"type": "normal", "mean": 5, "sd": 1,
                                           "low": 4, "high": 6})
    x = norm.ppf(u)
    assert x.min() >= 4 and x.max() <= 6 and abs(np.median(x) - 5) < 1e-3
    logn = Distribution.from_mapping("l", {"type": "lognormal", "median": 2.0, "sigma": 0.5,
                                           "low": 1.0, "high": 4.0})
    x = logn.ppf(u)
    assert x.min() >= 1 and x.max() <= 4
    assert abs(np.median(x) - 2.0) < 1e-3  # bounds symmetric in log space
    uni = Distribution.from_mapping("u", {"type": "uniform", "low": -1, "high": 3})
    assert uni.ppf(np.array([0.0, 0.25, 1.0])).tolist() == [-1.0, 0.0, 3.0]


def test_designs_are_deterministic_and_stratified() -> None:
    spec = spec_from_mapping(mapping(sampler="lhs", patients=10))
    a, b = design(spec), design(spec)
    assert np.array_equal(a, b)
    strata = np.floor(unit_design(spec)[:, 0] * 10).astype(int)
    assert sorted(strata.tolist()) == list(range(10))  # one point per Latin stratum
    other = spec_from_mapping(mapping(sampler="lhs", patients=10, seed=4))
    assert not np.array_equal(design(other), a)
    sob = spec_from_mapping(mapping(sampler="saltelli", patients=13))
    assert sob.patients == 12 and sob.saltelli_base_samples == 4  # N (D + 2), D = 1
    assert design(sob).shape == (12, 1)


def test_kaplan_meier_with_censoring() -> None:
    # failures at 1, 2 (two), censored at 3 and at the horizon 5, failure at 4.
    t = np.array([1.0, 2.0, 2.0, 3.0, 4.0, 5.0])
    failed = np.array([True, True, True, False, True, False])
    km = kaplan_meier(t, failed)
    # 6 at risk: 1 fails at t=1 -> 5/6; 5 at risk, 2 fail at t=2 -> 5/6 * 3/5 = 1/2;
    # one censored at 3 leaves 2 at risk; 1 fails at t=4 -> 1/2 * 1/2 = 1/4.
    assert km.t.tolist() == [0.0, 1.0, 2.0, 4.0]
    assert np.allclose(km.surviving, [1.0, 5 / 6, 0.5, 0.25])
    assert km.quantile(0.5) == 2.0  # S = 1/2 exactly at 2: the first time S <= 1/2
    assert km.quantile(0.8) is None  # never reached: "> horizon"
    # Common horizon only: KM is the plain fraction not yet failed.
    t2 = np.array([1.0, 2.0, 9.0, 9.0])
    assert np.allclose(kaplan_meier(t2, np.array([True, True, False, False])).surviving,
                       [1.0, 0.75, 0.5])
    # No failure at all (or no row): S = 1 throughout, no median.
    flat = kaplan_meier(np.array([3.0, 3.0]), np.array([False, False]))
    assert flat.t.tolist() == [0.0] and flat.surviving.tolist() == [1.0]
    assert flat.quantile(0.5) is None and flat.restricted_mean(3.0).value == 3.0


def test_kaplan_meier_hand_worked_table_with_ties_and_censoring() -> None:
    """A table worked by hand: a censoring tied with two failures at t = 2 (still at risk
    there), Greenwood standard error, the log(-log) band, quantiles and RMST."""
    t = np.array([1.0, 2.0, 2.0, 2.0, 3.0, 4.0, 5.0])
    failed = np.array([True, True, True, False, False, True, False])
    km = kaplan_meier(t, failed)
    #  t   n  d   S
    #  1   7  1   6/7
    #  2   6  2   6/7 * 4/6 = 4/7      (the censored 2 is at risk at 2)
    #  4   2  1   4/7 * 1/2 = 2/7      (3 censored; 5 censored at the horizon)
    assert km.t.tolist() == [0.0, 1.0, 2.0, 4.0]
    assert km.at_risk.tolist() == [7, 7, 6, 2] and km.failures.tolist() == [0, 1, 2, 1]
    assert np.allclose(km.surviving, [1.0, 6 / 7, 4 / 7, 2 / 7])
    assert (km.quantile(0.25), km.quantile(0.5), km.quantile(0.8)) == (2.0, 4.0, None)
    # Greenwood at t = 2: var = S^2 (1/(7*6) + 2/(6*4)); band on the log(-log) scale.
    s = 4 / 7
    se = s * math.sqrt(1 / 42 + 2 / 24)
    width = Z95 * se / (s * abs(math.log(s)))
    lower = math.exp(-math.exp(math.log(-math.log(s)) + width))
    upper = math.exp(-math.exp(math.log(-math.log(s)) - width))
    assert (km.lower[2], km.upper[2]) == pytest.approx((lower, upper), rel=1e-12)
    assert km.lower[2] < s < km.upper[2]
    # RMST to tau = 5: 1 + 1 * 6/7 + 2 * 4/7 + 1 * 2/7 = 23/7; variance sum A_i^2 d/(n(n-d))
    # with A_i the area from t_i to tau: 16/7 (t=1), 10/7 (t=2), 2/7 (t=4).
    r = km.restricted_mean(5.0)
    assert r.value == pytest.approx(23 / 7, rel=1e-12)
    var = (16 / 7) ** 2 / 42 + (10 / 7) ** 2 * 2 / 24 + (2 / 7) ** 2 / 2
    assert r.se == pytest.approx(math.sqrt(var), rel=1e-12)
    assert (r.lower, r.upper) == pytest.approx((23 / 7 - Z95 * r.se, 23 / 7 + Z95 * r.se))
    # Order of the input does not matter.
    perm = np.array([6, 3, 0, 5, 2, 4, 1])
    assert np.array_equal(kaplan_meier(t[perm], failed[perm]).surviving, km.surviving)


def test_inadmissible_patient_is_a_row_not_an_exception() -> None:
    base = scenario_params(TABLE5["s3"])
    row = runner.run_patient(base, {"volumes.rv_ml": 70.0}, 0.1)  # RV >= TLC = 63
    assert row["status"] == "invalid"
    assert "volumes.rv_ml" in row["message"] and "\n" not in row["message"]
    assert math.isnan(row["ttf_s"]) and not row["failed"] and not row["censored"]


def test_solver_failure_and_other_errors_are_rows(monkeypatch: pytest.MonkeyPatch) -> None:
    base = scenario_params(TABLE5["s3"])

    def solver_fails(*_args: object, **_kwargs: object) -> None:
        raise SolverError("integrator stopped at t = 1.000 s: step size underflow")

    monkeypatch.setattr(runner, "run_batch_of", solver_fails)
    row = runner.run_patient(base, {}, 0.1)
    assert row["status"] == "solver_error" and "step size underflow" in row["message"]

    def crashes(*_args: object, **_kwargs: object) -> None:
        raise ZeroDivisionError("boom")

    monkeypatch.setattr(runner, "run_batch_of", crashes)
    row = runner.run_patient(base, {}, 0.1)
    assert row["status"] == "error" and row["message"] == "ZeroDivisionError: boom"


def test_batch_rows_carry_ids_and_sampled_values() -> None:
    spec = spec_from_mapping(mapping(patients=2, max_hours=0.01))
    arm = spec.arms[0]
    batch = runner.Batch(arm=arm.name, base=arm.base, max_hours=0.01,
                         parameter_names=("chest_wall.d_w_cmh2o",), patient_ids=(0, 1),
                         sample_indices=(0, 1), values=((0.45,), (0.55,)))
    cols = runner.run_batch(batch)
    frame = pd.DataFrame(cols)
    assert frame["patient_id"].tolist() == [0, 1]
    assert frame["chest_wall.d_w_cmh2o"].tolist() == [0.45, 0.55]
    assert (frame["status"] == "ok").all() and frame["censored"].all()  # 36 s horizon
    assert (frame["observed_s"] >= 36.0 - 1e-6).all()
    assert (frame["breaths"] > 30).all() and frame["vt_start_ml"].gt(0).all()


def test_relative_distributions_scale_each_arm_and_are_range_checked(tmp_path: Path) -> None:
    m = mapping()
    m["arms"] = {"high": {"scenario": "s3"}, "low": {"scenario": "s1"}}
    m["distributions"] = {"chest_wall.d_w_cmh2o": {"type": "uniform", "low": 0.8, "high": 1.2,
                                                   "relative": True}}
    spec = spec_from_mapping(m)
    unit = design(spec)
    assert unit.min() >= 0.8 and unit.max() <= 1.2  # multipliers
    high, low = spec.arm_values(0, unit)[:, 0], spec.arm_values(1, unit)[:, 0]
    d_w = {a.name: a.base.chest_wall.d_w_cmh2o for a in spec.arms}  # 0.48 and 2.4 presets
    assert np.allclose(high, unit[:, 0] * d_w["high"]) and np.allclose(low, unit[:, 0] * d_w["low"])
    m["distributions"]["chest_wall.d_w_cmh2o"]["high"] = 50.0  # 2.4 x 50 > 100
    with pytest.raises(ParameterError, match=r"x50 of arm 'low' value 2.4 = 120 is outside"):
        spec_from_mapping(m)
    m["distributions"] = {"chest_wall.c_w_cmh2o": {"type": "uniform", "low": 0.8, "high": 1.2,
                                                   "relative": True}}
    with pytest.raises(ParameterError, match="whose value is 0"):
        spec_from_mapping(m)


def test_export_patient_yaml_rebuilds_the_row_parameters(tmp_path: Path) -> None:
    from preterm_lung_sim.cli.cohort_cmds import export_patient
    from preterm_lung_sim.interface.scenario import load_scenario

    spec = load_cohort(REPO / "config" / "cohorts" / "high_cw_variability.yaml")
    pid = spec.patients + 5  # second arm (CPAP), sample 5
    path = tmp_path / "p.yaml"
    path.write_text(export_patient(spec, pid))
    values = spec.arm_values(1, design(spec))[5]
    expected = spec.arms[1].params(dict(zip(spec.parameter_names, map(float, values),
                                            strict=True)))
    scenario = load_scenario(str(path))
    assert scenario.params == expected
    assert scenario.horizon_s == spec.arms[1].max_hours * 3600.0


def test_paired_comparison_respects_censoring() -> None:
    from preterm_lung_sim.cohort.summary import paired_comparison

    def frame(obs: list[float], failed: list[bool]) -> pd.DataFrame:
        return pd.DataFrame({"sample_index": range(len(obs)), "status": "ok",
                             "observed_s": obs, "failed": failed})

    # infant 0: 10 -> 20 both failed (longer, ratio 2); 1: 10 -> censored 50 (longer);
    # 2: censored 50 in both (undecided); 3: 30 -> 15 (shorter, ratio 0.5);
    # 4: censored 50 -> failed 40 (shorter); 5: not ok in the other arm (no pair).
    ref = frame([10, 10, 50, 30, 50, 10], [True, True, False, True, False, True])
    other = frame([20, 50, 50, 15, 40, 10], [True, False, False, True, True, True])
    other.loc[5, "status"] = "invalid"
    c = paired_comparison(ref, other)
    assert (c["pairs"], c["longer"], c["shorter"], c["undecided"]) == (5, 2, 2, 1)
    assert c["both_failed"] == 2 and c["ttf_ratio_median"] == 1.25


def test_fingerprint_follows_the_arms_model_parameters() -> None:
    import dataclasses

    spec = spec_from_mapping(mapping())
    same = spec_from_mapping(mapping(batch_size=7))  # batch size does not change rows
    assert spec.fingerprint() == same.fingerprint()
    arm = spec.arms[0]
    moved = dataclasses.replace(arm, base=arm.base.replace(lung={"d_f_cmh2o": 0.77}))
    changed = dataclasses.replace(spec, arms=(moved,))  # e.g. a new model default
    assert changed.fingerprint() != spec.fingerprint()
