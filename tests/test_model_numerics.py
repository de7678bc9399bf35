"""Numerical honesty: default solver tolerances vs 100x tighter ones."""

from __future__ import annotations

import numpy as np
import pytest

from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import PatientParams
from preterm_lung_sim.model.patient import Patient
from preterm_lung_sim.model.scenarios import TABLE5, preset_params, scenario_params
from preterm_lung_sim.runner.engine import run_scenario


def tighter(p: PatientParams, factor: float = 100.0) -> PatientParams:
    return p.replace(solver={"rtol": p.solver.rtol / factor, "atol": p.solver.atol / factor})


@pytest.mark.parametrize("preset", ["high_cw", "low_cw_braking"])
def test_breath_metrics_agree_with_100x_tighter_tolerance(preset: str) -> None:
    params = preset_params(preset)
    rows = Patient(params).run_breaths(200)
    tight = Patient(tighter(params)).run_breaths(200)
    for col in (bl.M_VT, bl.M_EELV, bl.M_EILV, bl.M_FREC_EI):
        assert np.allclose(rows[:, col], tight[:, col], rtol=1e-3), bl.METRIC_NAMES[col]


def test_time_to_failure_agrees_with_100x_tighter_tolerance() -> None:
    params = scenario_params(TABLE5["s3"], "constant")
    default = run_scenario(Scenario("s3", params), max_hours=5.0)
    tight = run_scenario(Scenario("s3 tight", tighter(params)), max_hours=5.0)
    assert default.failed and tight.failed
    assert default.ttf_s == pytest.approx(tight.ttf_s, rel=5e-3)


def test_chunked_advance_equals_one_long_run() -> None:
    """The node advances in 10 ms chunks; the batch in whole breaths: same breaths.

    Chunk ends cut the adaptive step sequence, so agreement is to the solver
    accuracy (measured ~2e-7 relative), not bit for bit; the issue asks for 0.1%.
    """
    params = preset_params("high_cw")
    batch = Patient(params).run_breaths(20, max_time_s=20.5)
    node = Patient(params)
    parts = [node.advance(0.01, 0.01).breaths for _ in range(2050)]
    chunked = np.concatenate([b for b in parts if len(b)])
    assert len(chunked) == len(batch) == 20
    for col in (bl.M_VT, bl.M_EELV):
        assert np.allclose(chunked[:, col], batch[:, col], rtol=1e-5)
