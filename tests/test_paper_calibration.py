"""Calibration bookkeeping: cell parsing, tags, the fit and the cross-validation.

The simulations are replaced by a synthetic TTF law here (fast); the real runs
are ``preterm-lung calibrate`` (docs/model.md, "Volume-loss rule").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import pytest

from preterm_lung_sim.model.params import ParameterError, PatientParams
from preterm_lung_sim.paper import calibration as cal


def test_parse_cells() -> None:
    assert cal.parse_cells(["s3"]) == [("s3", "constant")]
    assert cal.parse_cells(["3:variable, s3:variable"]) == [("s3", "variable")]
    assert cal.parse_cells(["s13:*"]) == [("s13", v) for v in cal.VARIANTS]
    assert len(cal.parse_cells(["constant"])) == 14
    assert len(cal.parse_cells(["all"])) == 42
    for bad, needle in (("s15", "unknown simulation"), ("s3:fast", "unknown variant")):
        with pytest.raises(ParameterError, match=needle):
            cal.parse_cells([bad])


def test_default_bookkeeping_tags() -> None:
    tags = cal.cell_tags()
    counts = {t: sum(1 for v in tags.values() if v == t) for t in ("fit", "selection",
                                                                    "held-out")}
    n_fit = len(cal.parse_cells(cal.DEFAULT_FIT_CELLS))
    assert counts == {"fit": n_fit, "selection": 14 - n_fit if n_fit <= 14 else 0,
                      "held-out": 28}
    assert all(tags[(s, v)] == "held-out" for s, v in tags if v != "constant")


def test_default_is_the_named_candidate() -> None:
    """params.py defaults = calibration.DEFAULT_CANDIDATE's options."""
    p = PatientParams()
    candidate = cal.CANDIDATES[cal.DEFAULT_CANDIDATE]
    for group, values in candidate.items():
        for key, value in values.items():
            assert getattr(getattr(p, group), key) == value, (group, key)


def fake_run_cells(law: dict[str, float]) -> Any:
    """TTF = paper * (g0/gain)^slope * (d_f_rate) ** k per cell: a known optimum."""

    def run(cells: Sequence[cal.Cell], overrides: dict[str, Any], cap: float,
            pool: Any) -> dict[cal.Cell, float | None]:
        vl = overrides["volume_loss"]
        out: dict[cal.Cell, float | None] = {}
        for c in cells:
            k = law.get(c[0], 0.0)
            out[c] = cal.paper_hours(c) * (0.05 / vl["gain"]) * vl.get("d_f_rate", 1.0) ** k
        return out

    return run


def test_one_parameter_fit_recovers_the_gain(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cal, "run_cells", fake_run_cells({}))
    fitted = cal.fit({"volume_loss": {}}, cal.parse_cells(["s3"]), ("gain",))
    assert fitted.values["gain"] == pytest.approx(0.05, rel=0.005)
    many = cal.fit({"volume_loss": {}}, cal.parse_cells(["constant"]), ("gain",))
    assert many.values["gain"] == pytest.approx(0.05, rel=0.005)


def test_two_parameter_fit_and_its_cell_count(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(cal, "run_cells", fake_run_cells({"s13": -1.0}))
    fitted = cal.fit({"volume_loss": {}}, cal.parse_cells(["s3", "s13"]),
                     ("gain", "d_f_rate"), start={"gain": 0.1, "d_f_rate": 0.5})
    assert fitted.values["gain"] == pytest.approx(0.05, rel=0.02)
    assert fitted.values["d_f_rate"] == pytest.approx(1.0, rel=0.02)
    with pytest.raises(ParameterError, match="at least as many fit cells"):
        cal.fit({"volume_loss": {}}, cal.parse_cells(["s3"]), ("gain", "d_f_rate"))
    with pytest.raises(ParameterError, match="cannot fit 'k_per_cmh2o'"):
        cal.fit({"volume_loss": {}}, cal.parse_cells(["s3"]), ("k_per_cmh2o",))


def test_loco_cv_predicts_each_left_out_condition(monkeypatch: pytest.MonkeyPatch) -> None:
    """A law the gain explains everywhere except s14 (x2): only s14's fold misses."""

    def run(cells: Sequence[cal.Cell], overrides: dict[str, Any], cap: float,
            pool: Any) -> dict[cal.Cell, float | None]:
        g = overrides["volume_loss"]["gain"]
        return {c: cal.paper_hours(c) * (0.05 / g) * (2.0 if c[0] == "s14" else 1.0)
                for c in cells}

    monkeypatch.setattr(cal, "run_cells", run)
    cells = cal.parse_cells(["s3", "s11", "s13", "s14"])
    folds, score = cal.loco_cv({"volume_loss": {}}, cells, ("gain",))
    assert [f["left_out"] for f in folds] == ["s3", "s11", "s13", "s14"]
    assert score.within == 0  # every fold's fit is pulled by s14 or misses it
    s14 = folds[-1]
    assert s14["fitted"]["gain"] == pytest.approx(0.05, rel=0.01)
    assert s14["ratios"]["s14:constant"] == pytest.approx(2.0, rel=0.01)
    assert score.rms_log_error > math.log(1.15)


def test_two_parameter_cv_on_the_interpolated_grid(monkeypatch: pytest.MonkeyPatch) -> None:
    """A law exact in (gain, d_f_rate): every fold predicts its condition exactly."""
    monkeypatch.setattr(cal, "run_cells", fake_run_cells({"s13": -1.0, "s14": -2.0}))
    cells = cal.parse_cells(["s3", "s11", "s13", "s14"])
    folds, score = cal.loco_cv({"volume_loss": {}}, cells, ("gain", "d_f_rate"),
                               start={"gain": 0.05, "d_f_rate": 1.0})
    assert score.within == 4
    for fold in folds:
        (ratio,) = fold["ratios"].values()
        assert ratio == pytest.approx(1.0, rel=1e-3), fold
