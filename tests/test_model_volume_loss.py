"""Progressive volume loss: Brown's proportion and the gamma update."""

from __future__ import annotations

import pytest

from preterm_lung_sim.model.volume_loss import (
    CLOSURE_ALL_CLOSED,
    CLOSURE_FOLLOWS_CLOSED,
    CLOSURE_NEWLY_CLOSED,
    OPEN_F_REC,
    OPEN_F_REC_OVER_GAMMA,
    RULE_BROWN_CF,
    RULE_BROWN_PIP,
    RULE_BROWN_RATIO,
    brown_proportion,
    permanent_closure,
    shifted_recruitment,
)


def test_brown_example_25_to_35_percent() -> None:
    """Three alveoli doubling their volume: +26% radius; one closed: +36% (paper: 25, 35)."""
    all_open = 2.0 ** (1 / 3) - 1.0
    two_open = (1.0 + 1.0 / (2 / 3)) ** (1 / 3) - 1.0
    assert all_open == pytest.approx(0.26, abs=0.01)
    assert two_open == pytest.approx(0.357, abs=0.01)
    assert brown_proportion(2 / 3, 2.0) == pytest.approx(two_open / all_open)
    assert brown_proportion(1.0, 2.0) == pytest.approx(1.0)


def test_gamma_update_literal_limits() -> None:
    """%permanent = 100%: F_rec|EI becomes the new gamma; 0%: gamma unchanged."""
    new, every = 0, 1
    # First breath (no previous F_rec|EI): both readings agree.
    for basis in (new, every):
        assert permanent_closure(0.95, 0.9, -1.0, 1.0, basis) == pytest.approx(0.9)
        assert permanent_closure(1.0, 0.9, -1.0, 0.0, basis) == 1.0
    # Later breaths: only what closed since the previous breath counts (default).
    assert permanent_closure(0.95, 0.9, 0.92, 1.0, new) == pytest.approx(0.95 - 0.02)
    assert permanent_closure(1.0, 0.9, 0.92, 0.1, new) == pytest.approx(1.0 - 0.1 * 0.02)
    assert permanent_closure(1.0, 0.9, 0.92, 0.1, every) == pytest.approx(1.0 - 0.1 * 0.1)
    # Re-opening (F_rec|EI rising) does not reopen permanently closed units.
    assert permanent_closure(0.97, 0.95, 0.9, 0.1, new) == 0.97


@pytest.mark.parametrize("rule", [RULE_BROWN_RATIO, RULE_BROWN_PIP, RULE_BROWN_CF])
def test_every_rule_shifts_the_curve_right(rule: int) -> None:
    c_f, d_f, gamma = shifted_recruitment(0.1, 0.4, 1.0, 0.9, 0.9, -1.0, 3.0, rule, 2.0, 0.05, 0.0)
    assert c_f > 0.1
    assert gamma == 1.0
    if rule == RULE_BROWN_CF:
        assert d_f == 0.4
    else:
        assert d_f > 0.4


def test_zero_gain_or_fully_open_means_no_shift() -> None:
    assert shifted_recruitment(0.1, 0.4, 1.0, 0.9, 0.9, -1.0, 3.0, RULE_BROWN_RATIO, 2.0,
                               0.0, 0.0)[:2] == (0.1, 0.4)
    assert shifted_recruitment(0.1, 0.4, 1.0, 1.0, 1.0, -1.0, 3.0, RULE_BROWN_RATIO, 2.0,
                               1.0, 0.0)[:2] == pytest.approx((0.1, 0.4))


def test_literal_brown_proportion_formula() -> None:
    """m(F) = ((1 + 1/F)^(1/3) - 1)/(2^(1/3) - 1) for Brown's doubling (r = 2)."""
    for f in (0.3, 0.5, 0.9, 0.99):
        expected = ((1.0 + 1.0 / f) ** (1 / 3) - 1.0) / (2.0 ** (1 / 3) - 1.0)
        assert brown_proportion(f, 2.0) == pytest.approx(expected, rel=1e-12)


def test_follows_closed_gamma_tracks_the_current_closed_fraction() -> None:
    """gamma_next = gamma_0 (1 - p (1 - F_rec|EI/gamma_0)): re-opened units count again."""
    p = 0.1
    assert permanent_closure(0.98, 0.8, 0.85, p, CLOSURE_FOLLOWS_CLOSED, 1.0) == \
        pytest.approx(1.0 - p * 0.2)
    # CPAP re-opens: F_rec|EI rises, gamma rises with it (newly_closed would keep it).
    assert permanent_closure(0.98, 0.95, 0.8, p, CLOSURE_FOLLOWS_CLOSED, 1.0) == \
        pytest.approx(1.0 - p * 0.05)
    assert permanent_closure(0.98, 0.95, 0.8, p, CLOSURE_NEWLY_CLOSED, 1.0) == 0.98
    # 100%: F_rec|EI becomes the new gamma (the paper's limit), every breath.
    assert permanent_closure(0.9, 0.7, 0.8, 1.0, CLOSURE_FOLLOWS_CLOSED, 1.0) == \
        pytest.approx(0.7)
    assert permanent_closure(0.9, 0.7, 0.8, 1.0, CLOSURE_ALL_CLOSED, 1.0) == pytest.approx(0.7)


def test_open_fraction_normalisation_and_d_f_rate() -> None:
    args = (0.1, 0.4, 0.9, 0.81, 0.81, -1.0, 3.0, RULE_BROWN_RATIO, 2.0, 0.1, 0.0,
            CLOSURE_NEWLY_CLOSED)
    c_whole, d_whole, _ = shifted_recruitment(*args, OPEN_F_REC, 1.0, 1.0)
    c_norm, _, _ = shifted_recruitment(*args, OPEN_F_REC_OVER_GAMMA, 1.0, 1.0)
    m_whole = brown_proportion(0.81, 2.0)
    m_norm = brown_proportion(0.9, 2.0)  # 0.81/0.9: open part of the recruitable lung
    assert c_whole == pytest.approx(0.1 * (1 + 0.1 * (m_whole - 1)))
    assert c_norm == pytest.approx(0.1 * (1 + 0.1 * (m_norm - 1)))
    assert d_whole == pytest.approx(0.4 * (1 + 0.1 * (m_whole - 1)))
    _, d_slow, _ = shifted_recruitment(*args, OPEN_F_REC, 0.3, 1.0)
    assert d_slow == pytest.approx(0.4 * (1 + 0.3 * 0.1 * (m_whole - 1)))


def test_fixed_recruitment_offset_survives_volume_loss() -> None:
    """lung.alpha_from_beta false: alpha stays put while c_F, d_F move (F_rec(0) drifts)."""
    from preterm_lung_sim.model.patient import Patient
    from preterm_lung_sim.model.scenarios import preset_params

    # d_F slower than c_F changes c_F/d_F, so the derived alpha moves.
    loss = {"d_f_rate": 0.3}
    fixed = Patient(preset_params("high_cw").replace(
        lung={"alpha_from_beta": False, "alpha_value": 0.0}, volume_loss=loss))
    derived = Patient(preset_params("high_cw").replace(volume_loss=loss))
    fixed.run_breaths(100)
    derived.run_breaths(100)
    assert fixed.state[0]["alpha"] == 0.0 and fixed.state[0]["c_f_cmh2o"] > 0.1
    assert derived.state[0]["alpha"] != derived.params.alpha  # re-derived from beta
