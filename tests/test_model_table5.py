"""Table 5 (time to failure): values of simulations 1, 3, 11 and every ordering.

Tolerance: the issue's goal of 15% per cell. Simulation 3 (constant f) is the
calibration target of the volume-loss gain (docs/model.md), so its value
checks the calibration is still in force rather than the model; simulations 1
and 11 are predictions. The full 42-cell grid runs in ``make reproduce``.
"""

from __future__ import annotations

from functools import cache

import pytest

from preterm_lung_sim.model.scenarios import TABLE5, VARIANTS, run_to_failure


@cache
def ttf_hours(name: str, variant: str = "constant") -> float:
    patient = run_to_failure(name, variant, max_hours=4.0 * paper(name, variant))
    assert patient.failed, f"{name} {variant} did not fail"
    return patient.failure_time_s / 3600.0


def paper(name: str, variant: str = "constant") -> float:
    return TABLE5[name].paper_ttf_hours[VARIANTS.index(variant)]


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("name", ["s1", "s3"])
def test_ttf_within_15_percent(name: str, variant: str) -> None:
    assert ttf_hours(name, variant) == pytest.approx(paper(name, variant), rel=0.15)


@pytest.mark.xfail(strict=True, reason="known departure: CPAP benefit under-predicted by the "
                   "calibrated rule (s11 about -21%), docs/reproduction.md")
def test_s11_cpap_ttf_within_15_percent() -> None:
    assert ttf_hours("s11") == pytest.approx(paper("s11"), rel=0.15)


def test_s11_cpap_departure_is_what_the_docs_state() -> None:
    """The documented departure (-21%) must stay a departure of that size."""
    assert 0.70 < ttf_hours("s11") / paper("s11") < 0.90


def test_high_chest_wall_compliance_fails_sooner() -> None:
    assert ttf_hours("s3") < ttf_hours("s1") / 5.0  # paper: 0.30 vs 2.49 h


def test_cpap_extends_and_earlier_cpap_gains_more() -> None:
    assert ttf_hours("s3") < ttf_hours("s11") < ttf_hours("s13")


@pytest.mark.parametrize(("plain", "permanent"), [("s3", "s4"), ("s1", "s2")])
def test_permanent_closure_shortens_ttf(plain: str, permanent: str) -> None:
    assert ttf_hours(permanent) < ttf_hours(plain)
    assert ttf_hours(permanent) == pytest.approx(paper(permanent), rel=0.15)


@pytest.mark.xfail(strict=True, reason="known departure: the 'newly closed' gamma reading "
                   "shortens TTF by 1-2%, the paper by 10% (docs/model.md, 'Permanent closure')")
def test_permanent_closure_shortens_ttf_by_about_ten_percent() -> None:
    for plain, permanent in (("s3", "s4"), ("s1", "s2")):
        ratio = ttf_hours(permanent) / ttf_hours(plain)
        assert 0.8 < ratio < 0.97, (plain, permanent, ratio)  # paper: 0.90


def test_variable_rate_and_apnea_change_ttf_little() -> None:
    for variant in ("variable", "variable_apnea"):
        assert ttf_hours("s3", variant) == pytest.approx(ttf_hours("s3"), rel=0.15)


def test_laryngeal_braking_extends_ttf_about_tenfold() -> None:
    low = ttf_hours("s5") / ttf_hours("s1")  # paper: 24.7 / 2.49 = 9.9
    assert 7.0 < low < 14.0
    high = ttf_hours("s7") / ttf_hours("s3")  # paper: 18.5 / 0.30 = 62
    assert high > 10.0
