"""Table 4: periodic steady state without volume loss, every output vs the paper.

Tolerance (issue 2): 10% of the paper's value; for the ends of printed ranges
10% or 0.3 cmH2O (pressures) / 2 ml/s (flows), whichever is larger.
"""

from __future__ import annotations

import pytest

from preterm_lung_sim.model.scenarios import preset_params
from preterm_lung_sim.paper.steady_state import (
    KEYS,
    PAPER_ROWS,
    TABLE4,
    SteadyStateError,
    paper_value,
    steady_state,
)

PRESETS = ("high_cw", "low_cw", "high_cw_braking", "low_cw_braking")


@pytest.fixture(scope="module")
def results() -> dict[str, dict[str, float]]:
    return {p: steady_state(preset_params(p)) for p in PRESETS}


def tolerance(key: str, paper: float) -> float:
    rel = 0.10 * abs(paper)
    if PAPER_ROWS[key][1] is None:
        return rel
    absolute = 2.0 if "flow" in key else 0.3
    return max(rel, absolute)


@pytest.mark.parametrize("preset", PRESETS)
@pytest.mark.parametrize("key", [k for k in KEYS if k in PAPER_ROWS])
def test_table4_output_within_tolerance(results: dict, preset: str, key: str) -> None:
    paper = paper_value(TABLE4[preset], key)
    ours = results[preset][key]
    assert abs(ours - paper) <= tolerance(key, paper), f"{preset} {key}: {ours:.4g} vs {paper:g}"


@pytest.mark.parametrize("preset", PRESETS)
def test_frc_within_5_percent(results: dict, preset: str) -> None:
    assert results[preset]["frc_ml"] == pytest.approx(TABLE4[preset]["frc_ml"], rel=0.05)
    assert results[preset]["p_el_frc"] == pytest.approx(TABLE4[preset]["p_el_frc"], rel=0.05)


def test_every_json_key_present(results: dict) -> None:
    assert list(results["high_cw"]) == list(KEYS)


def test_braking_raises_alveolar_pressure_and_lung_pressure(results: dict) -> None:
    """Fig 3 text: increased R_u raises P_A almost threefold and P_l,dyn."""
    for cw in ("high_cw", "low_cw"):
        plain, braking = results[cw], results[f"{cw}_braking"]
        assert braking["p_a_max"] > 3.0 * plain["p_a_max"]
        assert braking["p_ldyn_min"] > plain["p_ldyn_min"]
        assert braking["r_rs_max"] > 5.0 * plain["r_rs_max"]


@pytest.mark.parametrize("preset", PRESETS)
def test_alveolar_tidal_volume_matches_table4_within_2_percent(results: dict,
                                                               preset: str) -> None:
    """Evidence for V_T = V_A(EI) - V_A(EE) (docs/model.md, 'Tidal volume')."""
    assert results[preset]["tidal_volume_ml"] == pytest.approx(
        TABLE4[preset]["tidal_volume_ml"], rel=0.02)


def test_end_expiratory_and_inspiratory_volumes_reported(results: dict) -> None:
    for preset in PRESETS:
        r = results[preset]
        # V(EI) - V(EE) is V_T plus the collapsible airway's swing (< 1 ml).
        assert r["tidal_volume_ml"] < r["eilv_ml"] - r["eelv_ml"] < r["tidal_volume_ml"] + 1.0
        assert r["eelv_ml"] > 23.0  # above RV


def test_non_convergence_is_reported_not_returned() -> None:
    with pytest.raises(SteadyStateError, match="no periodic steady state within 3 breaths"):
        steady_state(preset_params("high_cw"), max_breaths=3)
