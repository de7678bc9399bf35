"""Table 5 (time to failure) with the default volume-loss reading.

Tests that move with the model: every cell within 15% of the paper, or a
strict xfail that names the cell and its measured ratio (so an improvement
turns the xfail into a failure and the list is updated, never widened); every
ordering the paper's effects imply; the permanent-closure factor in 0.85-0.95
for each pair (paper: 0.89-0.91); s12 within 10% of s11 (paper: equal).

Bookkeeping (docs/model.md, "Volume-loss rule"): the gain is fitted on the
cells of calibration.DEFAULT_FIT_CELLS, the readings were compared on the
constant-f column; the variable-f columns are held out. The 42-cell grid is
``slow``; the constant-f cells of s1, s3, s4, s11-s14 run in the fast suite.
"""

from __future__ import annotations

from functools import cache

import pytest

from preterm_lung_sim.model.scenarios import (
    CLOSURE_PAIRS,
    PAPER_ORDERINGS,
    TABLE5,
    VARIANTS,
)
from preterm_lung_sim.paper.calibration import TWO_PARAMETER_FIT_CELLS, two_parameter_overrides
from preterm_lung_sim.paper.table5 import run_cell

#: Cells of the default reading outside 15%, with the ratio measured by
#: `make reproduce` (docs/reproduction.md). Strict: a cell that comes inside fails.
KNOWN_MISSES: dict[tuple[str, str], float] = {
    ("s11", "variable"): 0.824,
    ("s12", "variable"): 0.801,
    ("s12", "variable_apnea"): 0.842,
    ("s13", "constant"): 0.775,
    ("s13", "variable"): 0.732,
    ("s13", "variable_apnea"): 0.747,
    ("s14", "constant"): 0.752,
    ("s14", "variable"): 0.695,
    ("s14", "variable_apnea"): 0.703,
}

FAST_ROWS = ("s1", "s3", "s4", "s11", "s12", "s13", "s14")


@cache
def ttf_hours(name: str, variant: str = "constant") -> float:
    outcome = run_cell(name, variant, max_hours=4.0 * paper(name, variant))
    assert outcome.ttf_hours is not None, f"{name} {variant}: no failure within 4x the paper"
    return outcome.ttf_hours


def paper(name: str, variant: str = "constant") -> float:
    return TABLE5[name].paper_ttf_hours[VARIANTS.index(variant)]


def _cell_params(rows: tuple[str, ...], variants: tuple[str, ...]) -> list[object]:
    out: list[object] = []
    for name in rows:
        for variant in variants:
            marks = [] if (name in FAST_ROWS and variant == "constant") else [pytest.mark.slow]
            if (name, variant) in KNOWN_MISSES:
                marks.append(pytest.mark.xfail(
                    strict=True, reason=f"known departure: {name} {variant} at "
                    f"x{KNOWN_MISSES[(name, variant)]:.2f} of the paper (docs/reproduction.md)"))
            out.append(pytest.param(name, variant, marks=marks, id=f"{name}-{variant}"))
    return out


@pytest.mark.parametrize(("name", "variant"), _cell_params(tuple(TABLE5), VARIANTS))
def test_cell_within_15_percent(name: str, variant: str) -> None:
    ratio = ttf_hours(name, variant) / paper(name, variant)
    assert abs(ratio - 1.0) <= 0.15, f"{name} {variant}: x{ratio:.3f} of the paper"


def _column(variant: str, fast: bool) -> object:
    return pytest.param(variant, marks=[] if fast else [pytest.mark.slow], id=variant)


@pytest.mark.parametrize("variant", [_column(v, False) for v in VARIANTS])
def test_every_ordering_of_the_paper(variant: str) -> None:
    broken = [(a, b, ttf_hours(a, variant), ttf_hours(b, variant)) for a, b in PAPER_ORDERINGS
              if not ttf_hours(a, variant) < ttf_hours(b, variant)]
    assert not broken, broken


def test_fast_orderings_high_chest_wall_and_cpap() -> None:
    """The orderings among the fast rows: high C_w, closure, CPAP, earlier CPAP."""
    assert ttf_hours("s3") < ttf_hours("s1") / 5.0  # paper: 0.30 vs 2.49 h
    assert ttf_hours("s4") < ttf_hours("s3") < ttf_hours("s11") < ttf_hours("s13") \
        < ttf_hours("s14")
    assert ttf_hours("s4") < ttf_hours("s12")


@pytest.mark.parametrize("variant", [_column(v, False) for v in VARIANTS])
@pytest.mark.parametrize(("plain", "closed"), CLOSURE_PAIRS)
def test_permanent_closure_factor(plain: str, closed: str, variant: str) -> None:
    """'time to failure is ~10% faster with the permanent collapse' (paper: 0.89-0.91)."""
    factor = ttf_hours(closed, variant) / ttf_hours(plain, variant)
    assert 0.85 <= factor <= 0.95, f"{closed}/{plain} {variant}: {factor:.3f}"


def test_permanent_closure_factor_high_chest_wall_fast() -> None:
    factor = ttf_hours("s4") / ttf_hours("s3")
    assert 0.85 <= factor <= 0.95, factor


@pytest.mark.parametrize("variant", [_column("constant", True), _column("variable", False),
                                     _column("variable_apnea", False)])
def test_s12_within_10_percent_of_s11(variant: str) -> None:
    """CPAP re-opens what closed: with 10% closure TTF stays that of s11 (paper 0.83, 0.83)."""
    assert ttf_hours("s12", variant) == pytest.approx(ttf_hours("s11", variant), rel=0.10)


@pytest.mark.slow
def test_laryngeal_braking_extends_ttf_about_tenfold() -> None:
    low = ttf_hours("s5") / ttf_hours("s1")  # paper: 24.7 / 2.49 = 9.9
    assert 7.0 < low < 14.0
    high = ttf_hours("s7") / ttf_hours("s3")  # paper: 18.5 / 0.30 = 62
    assert 40.0 < high < 90.0


def test_declared_two_parameter_fit_is_in_force_on_its_fit_cells() -> None:
    """calibration.TWO_PARAMETER_VALUES reproduce s3 and s13 (its fit cells) within 1%."""
    for name in TWO_PARAMETER_FIT_CELLS:
        outcome = run_cell(name, "constant", two_parameter_overrides(),
                           max_hours=2.0 * paper(name))
        assert outcome.ttf_hours is not None
        assert outcome.ttf_hours == pytest.approx(paper(name), rel=0.01), name
