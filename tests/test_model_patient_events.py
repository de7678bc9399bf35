"""Mid-run events on the Patient: parameter updates (fatigue, chest wall, airway) and apneas."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import ParameterError, PatientParams
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, Patient
from preterm_lung_sim.model.scenarios import preset_params


@pytest.fixture(scope="module")
def high_cw() -> PatientParams:
    return preset_params("high_cw")


def column(samples: np.ndarray, name: str) -> np.ndarray:
    return samples[:, SAMPLE_COLUMNS.index(name)]


def test_fatigue_update_equals_fresh_run_until_then_differs(high_cw: PatientParams) -> None:
    """A_mus change at a breath boundary: identical history, different breaths after."""
    fresh = Patient(high_cw).run_breaths(60)
    patient = Patient(high_cw)
    before = patient.run_breaths(30)
    patient.update_parameters({"breathing.a_mus_cmh2o": 1.5})
    after = patient.run_breaths(30)
    np.testing.assert_array_equal(before, fresh[:30])
    assert patient.params.breathing.a_mus_cmh2o == 1.5
    # Weaker muscles: every later breath is shallower than in the fresh run.
    assert np.all(after[:, bl.M_VT] < fresh[30:, bl.M_VT] - 0.5)
    # Same as a patient that had the weaker muscles from the start (V_T settles to it).
    weak = Patient(high_cw.replace(breathing={"a_mus_cmh2o": 1.5})).run_breaths(60)
    assert after[-1, bl.M_VT] == pytest.approx(weak[-1, bl.M_VT], rel=0.02)


def test_mid_breath_update_acts_from_the_next_breath(high_cw: PatientParams) -> None:
    """Eq (13) stays continuous: the breath in progress keeps its A_mus."""
    fresh = Patient(high_cw)
    ref = fresh.advance(12.0, sample_period_s=0.01)
    patient = Patient(high_cw)
    first = patient.advance(10.5, sample_period_s=0.01)
    patient.update_parameters({"breathing": {"a_mus_cmh2o": 1.2}})
    second = patient.advance(1.5, sample_period_s=0.01)
    np.testing.assert_array_equal(first.samples, ref.samples[: len(first.samples)])
    joined = np.concatenate([first.breaths, second.breaths])
    np.testing.assert_array_equal(joined[:11], ref.breaths[:11])  # breath 10 unchanged
    p_mus = column(second.samples, "p_mus_cmh2o")
    t = second.samples[:, 0]
    ref_p_mus = column(ref.samples, "p_mus_cmh2o")[len(first.samples):]
    assert np.all(p_mus[t >= 11.0] >= -2 * 1.2 - 1e-12)
    assert np.min(ref_p_mus) < -2 * 1.2 - 0.5  # the fresh run kept the strong breath


@pytest.mark.parametrize("overrides", [
    {},
    {"breathing.a_mus_cmh2o": 1.85, "chest_wall.d_w_cmh2o": 0.48},
    {"upper_airway": {"r_u_m_cmh2o_s_l": 20.0, "k_u_cmh2o_s2_l2": 60.0}},
    {"volume_loss.gain": None},  # filled in with the current gain below
])
def test_no_op_update_changes_nothing(high_cw: PatientParams, overrides: dict[str, Any]) -> None:
    if "volume_loss.gain" in overrides:
        overrides = {"volume_loss.gain": high_cw.volume_loss.gain, "solver.rtol":
                     high_cw.solver.rtol}
    ref = Patient(high_cw)
    ref_a = ref.advance(200.3, sample_period_s=0.05)
    ref_b = ref.advance(100.0, sample_period_s=0.05)
    patient = Patient(high_cw)
    a = patient.advance(200.3, sample_period_s=0.05)
    patient.update_parameters(overrides)
    b = patient.advance(100.0, sample_period_s=0.05)
    np.testing.assert_array_equal(a.breaths, ref_a.breaths)
    np.testing.assert_array_equal(b.breaths, ref_b.breaths)
    np.testing.assert_array_equal(b.samples, ref_b.samples)
    assert patient.params == high_cw


def test_volume_loss_state_and_commands_survive_an_update(high_cw: PatientParams) -> None:
    patient = Patient(high_cw)
    rows = patient.run_breaths(300)
    patient.set_cpap_pressure(4.0)
    patient.set_larynx_resistance(150.0)
    curve = ("c_f_cmh2o", "d_f_cmh2o", "gamma")
    c_f, d_f, gamma = (patient.state[0][n] for n in curve)
    assert c_f > high_cw.lung.c_f_cmh2o  # volume loss has moved the curve
    t, index, y = patient.t_s, patient.breath_index, patient.y.copy()
    patient.update_parameters({"breathing.a_mus_cmh2o": 2.0, "chest_wall.d_w_cmh2o": 1.0,
                               "upper_airway.r_u_m_cmh2o_s_l": 25.0})
    assert (patient.t_s, patient.breath_index) == (t, index)
    np.testing.assert_array_equal(patient.y, y)
    assert tuple(patient.state[0][n] for n in curve) == (c_f, d_f, gamma)
    assert patient.p_ao_cmh2o == 4.0
    assert patient.larynx_resistance_cmh2o_s_l == pytest.approx(150.0, rel=1e-12)
    nxt = patient.run_breaths(1)[0]
    assert nxt[bl.M_INDEX] == rows[-1, bl.M_INDEX] + 1
    assert nxt[bl.M_PAO] == 4.0
    assert nxt[bl.M_LARYNX] == pytest.approx(150.0, rel=1e-12)
    # The new larynx value is a command too.
    patient.update_parameters({"upper_airway.expiratory_r_u_m_cmh2o_s_l": 200.0})
    assert patient.larynx_resistance_cmh2o_s_l == pytest.approx(200.0, rel=1e-12)


def test_chest_wall_compliance_change_mid_run() -> None:
    """High -> low C_w mid-run (d_w 0.48 -> 2.4): C_w and EELV become the low-C_w ones."""
    off = {"volume_loss": {"enabled": False}}
    high = preset_params("high_cw").replace(**off)
    low_ref = Patient(preset_params("low_cw").replace(**off)).run_breaths(60)
    patient = Patient(high)
    before = patient.run_breaths(30)
    patient.update_parameters({"chest_wall.d_w_cmh2o": 2.4, "breathing.a_mus_cmh2o": 2.78})
    after = patient.run_breaths(60)
    assert patient.params.chest_wall.d_w_cmh2o == 2.4
    assert before[-1, bl.M_CW] == pytest.approx(10.0, rel=0.05)  # Table 4: 9.9
    assert after[-1, bl.M_CW] == pytest.approx(low_ref[-1, bl.M_CW], rel=1e-3)
    assert after[-1, bl.M_EELV] == pytest.approx(low_ref[-1, bl.M_EELV], rel=1e-3)


def test_rate_update_sets_the_next_period(high_cw: PatientParams) -> None:
    patient = Patient(high_cw)
    patient.advance(5.5)
    patient.update_parameters({"breathing.rate_br_min": 40.0})
    rows = patient.run_breaths(3)
    assert rows[0, bl.M_DURATION] == 1.0  # the breath in progress
    assert rows[1, bl.M_DURATION] == pytest.approx(1.5)
    assert rows[2, bl.M_RATE] == pytest.approx(40.0)


@pytest.mark.parametrize(("overrides", "needle"), [
    ({"volumes.tlc_ml": 70.0}, "'volumes.tlc_ml' cannot change mid-run"),
    ({"initial": {"p_el_cmh2o": 1.0}}, "'initial.p_el_cmh2o' cannot change mid-run"),
    ({"lung.c_f_cmh2o": 0.2}, "'lung.c_f_cmh2o' cannot change mid-run"),
    ({"lung.gamma": 0.9}, "volume-loss state"),
    ({"interventions.p_ao_cmh2o": 5.0}, "set_cpap_pressure"),
    ({"breathing.rate_window_breaths": 10}, "'breathing.rate_window_breaths'"),
    ({"breathing.a_mus_cmh2o": -1.0}, "'breathing.a_mus_cmh2o' = -1.0 is outside"),
    ({"breathing.a_mus_cmh2o": math.nan}, "'breathing.a_mus_cmh2o'"),
    ({"chest_wall.stiffness": 1.0}, "unknown parameter 'chest_wall.stiffness'"),
    ({"breathing.rate_mode": "fast"}, "constant, variable"),
    ({"collapsible_airway.v_c_max_ml": 0.01}, "outside the new model's domain"),
])
def test_refused_updates_name_the_parameter_and_change_nothing(
        high_cw: PatientParams, overrides: dict[str, Any], needle: str) -> None:
    patient = Patient(high_cw)
    patient.advance(3.3)
    c_before, s_before = patient.constants.copy(), patient.state.copy()
    with pytest.raises(ParameterError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        patient.update_parameters(overrides)
    assert patient.params == high_cw
    assert patient.constants.tobytes() == c_before.tobytes()
    assert patient.state.tobytes() == s_before.tobytes()


def test_apnea_at_a_breath_boundary_is_no_breathing_for_its_duration(
        high_cw: PatientParams) -> None:
    patient = Patient(high_cw)
    patient.run_breaths(20)
    patient.start_apnea(15.0)
    chunk = patient.advance(20.0, sample_period_s=0.01)
    apnea, nxt = chunk.breaths[0], chunk.breaths[1]
    assert apnea[bl.M_APNEA] == 1.0 and nxt[bl.M_APNEA] == 0.0
    assert (apnea[bl.M_START], apnea[bl.M_DURATION]) == (20.0, 15.0)
    t = chunk.samples[:, 0]
    during = (t >= 20.0) & (t <= 35.0)
    assert np.all(column(chunk.samples, "p_mus_cmh2o")[during] == 0.0)
    # No inspiration: the lung only relaxes towards FRC (V never rises).
    assert column(chunk.samples, "flow_ml_s")[during].max() < 1e-9
    assert np.diff(column(chunk.samples, "volume_ml")[during]).max() <= 1e-12
    # Breathing resumes afterwards with a normal tidal volume.
    assert chunk.breaths[2, bl.M_VT] == pytest.approx(5.9, rel=0.05)


def test_apnea_requested_mid_breath_starts_at_the_next_boundary(
        high_cw: PatientParams) -> None:
    patient = Patient(high_cw)
    patient.advance(20.5)
    patient.start_apnea(10.0)
    rows = patient.advance(15.0).breaths
    assert rows[0, bl.M_APNEA] == 0.0 and rows[0, bl.M_DURATION] == 1.0  # breath 20 ends
    assert rows[1, bl.M_APNEA] == 1.0
    assert (rows[1, bl.M_START], rows[1, bl.M_DURATION]) == (21.0, 10.0)
    assert rows[2, bl.M_START] == 31.0 and rows[2, bl.M_APNEA] == 0.0


def test_apnea_is_not_a_breath_for_the_volume_loss(high_cw: PatientParams) -> None:
    patient = Patient(high_cw)
    patient.run_breaths(50)
    c_f = patient.state[0]["c_f_cmh2o"]
    patient.start_apnea(30.0)
    row = patient.run_breaths(1)[0]
    assert row[bl.M_APNEA] == 1.0 and not patient.failed
    assert patient.state[0]["c_f_cmh2o"] == c_f  # no volume-loss update for the apnea


@pytest.mark.parametrize("bad", [0.0, -1.0, 600.5, math.inf, math.nan, True, "20"])
def test_apnea_duration_validated(high_cw: PatientParams, bad: Any) -> None:
    patient = Patient(high_cw)
    with pytest.raises(ParameterError, match=r"^apnea_s = .* \(0, 600\]"):
        patient.start_apnea(bad)
    assert patient.state[0]["apnea_request_s"] == 0.0 and not patient.state[0]["in_apnea"]
