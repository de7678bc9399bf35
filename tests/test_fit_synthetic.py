"""Synthetic truth: blind fits of infants sampled from the high-C_w cohort (reduced set).

The full study (50 infants, bench/fit_coverage.py) is reported in docs/fitting.md; this
runs the first infants of the same design with the same noise and checks the same two
claims: the 95% Jacobian intervals cover the true values for >= 90% of (infant, fitted
parameter) pairs, and every infant gets the same identifiable subset. With 5 infants (30
pairs) the coverage claim is tested at the 5% level: the test fails when the hits are
fewer than a method with 90% coverage produces with probability 0.95 (binomial, 30 pairs:
at least 24 hits).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from preterm_lung_sim.cohort.survival import KaplanMeier
from preterm_lung_sim.fitting import forecast as fc
from preterm_lung_sim.fitting.data import prepare
from preterm_lung_sim.fitting.fit import fit_recording
from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.model.params import to_flat_dict

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "bench"))
from fit_coverage import run, synthetic  # noqa: E402

N_INFANTS = 5


def test_reduced_coverage_and_stable_subset(capsys):
    result = run(N_INFANTS, 0.5, None)
    out = capsys.readouterr().out
    print(out)
    assert result["pairs"] >= 4 * N_INFANTS
    hits = round(result["coverage_jacobian"] * result["pairs"])
    assert hits >= _binomial_floor(result["pairs"], 0.9, 0.05), out
    assert result["most_common_subset_share"] == 1.0, result
    subset = set(result["most_common_subset"])
    assert {"breathing.a_mus_cmh2o", "breathing.rate_br_min",
            "chest_wall.d_w_cmh2o"} <= subset, subset
    assert abs(result["residual_rms_median"] - 0.5) < 0.02


def _binomial_floor(n: int, p: float, alpha: float) -> int:
    """Smallest k with P(X < k) <= alpha for X ~ Binomial(n, p): fewer hits reject p."""
    from scipy.stats import binom

    k = 0
    while binom.cdf(k, n, p) <= alpha:
        k += 1
    return k


def test_binomial_floor():
    assert _binomial_floor(30, 0.9, 0.05) == 24
    assert _binomial_floor(300, 0.9, 0.05) > 0.86 * 300


@pytest.fixture(scope="module")
def fitted():
    prior = load_scenario("high_cw").params
    truth = load_scenario("high_cw", {"chest_wall.d_w_cmh2o": 0.6,
                                      "breathing.a_mus_cmh2o": 1.7}).params
    res = fit_recording(prepare(synthetic(truth, 0.5, 0.05, 3)), prior, profile=2)
    return truth, res


def test_flow_and_pes_fit_profile_and_scenario(fitted, tmp_path):
    truth, res = fitted
    tf = to_flat_dict(truth)
    assert res.data.channels == ["flow", "p_es"]
    assert abs(res.rms["p_es"] - 0.05) < 0.005 and abs(res.rms["flow"] - 0.5) < 0.02
    profiled = [e for e in res.estimates if e.profile is not None]
    assert len(profiled) == 2
    for e in profiled:  # the profile interval brackets the estimate and is finite
        assert e.profile[0] <= e.value <= e.profile[1]
        assert e.profile_curve is not None and max(d for _, d in e.profile_curve) > 3.84
    a_mus = res.estimate("breathing.a_mus_cmh2o")
    assert a_mus.lower_total <= a_mus.lower <= a_mus.value <= a_mus.upper <= a_mus.upper_total
    assert a_mus.covers(tf["breathing.a_mus_cmh2o"])
    path = fc.write_scenario(res, tmp_path / "twin.yaml")
    again = load_scenario(str(path))
    assert again.params == res.params
    assert again.horizon_s == 60.0 * 3600.0


def test_forecast_runs_every_policy(fitted, tmp_path):
    _, res = fitted
    # a policy setting no infant can take: every row is the cohort's ``invalid``, reported
    broken = fc.Policy("broken", {"volumes.rv_ml": 1e6})
    pols = [*fc.policies([0.95], [5.0]), broken]
    summary = fc.forecast(res, pols, n=3, seed=2, max_hours=1.0, progress=False)
    assert list(summary["policies"]) == ["none", "cpap_trigger_0.95", "cpap_fixed_5", "broken"]
    none = summary["policies"]["none"]
    assert none["failed"] + none["censored"] + none["invalid"] == 3
    assert len(none["not_run"]) == none["invalid"]
    bad = summary["policies"]["broken"]
    assert bad["failed"] == bad["censored"] == 0 and bad["not_run_by_status"] == {"invalid": 3}
    assert [r["infant"] for r in bad["not_run"]] == [0, 1, 2]
    assert all("rv_ml" in r["message"] for r in bad["not_run"]), bad["not_run"]
    assert bad["ttf_hours"] == [None, None, None]
    # the project's one Kaplan-Meier (cohort/survival.py), with its bands
    assert all(isinstance(km, KaplanMeier) for km in summary["curves"].values())
    assert len(none["survival"]["lower"]) == len(none["survival"]["surviving"])
    assert none["failed"] >= 1  # high-C_w infants fail within the hour without CPAP
    ttf_none = [t for t in none["ttf_hours"] if t is not None]
    ttf_cpap = summary["policies"]["cpap_trigger_0.95"]["ttf_hours"]
    # CPAP never shortens the same infant's time to failure
    for t0, t1 in zip(none["ttf_hours"], ttf_cpap, strict=True):
        if t0 is not None and t1 is not None:
            assert t1 >= t0 - 1e-9
    assert ttf_none
    uri = fc.plot_survival(summary, tmp_path / "km.png")
    assert uri.startswith("data:image/png;base64,") and (tmp_path / "km.png").stat().st_size
    samples = fc.sample_infants(res, 200, 0, "jacobian")
    values = np.array([s["breathing.a_mus_cmh2o"] for s in samples])
    e = res.estimate("breathing.a_mus_cmh2o")
    assert e.lower < np.median(values) < e.upper
