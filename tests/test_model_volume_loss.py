"""Progressive volume loss: Brown's proportion and the gamma update."""

from __future__ import annotations

import pytest

from preterm_lung_sim.model.volume_loss import (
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
