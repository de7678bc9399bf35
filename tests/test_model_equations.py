"""State equations (4): units in one place, analytic Jacobian, invariants of a run."""

from __future__ import annotations

import numpy as np
import pytest

from preterm_lung_sim.model import equations as eq
from preterm_lung_sim.model import state as st
from preterm_lung_sim.model import units
from preterm_lung_sim.model.params import PatientParams
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, Patient, initial_state
from preterm_lung_sim.model.scenarios import preset_params

COL = {name: i for i, name in enumerate(SAMPLE_COLUMNS)}


def records(params: PatientParams) -> tuple[st.Record, st.Record]:
    """(constants, state at t = 0) of one infant."""
    constants = st.constants(params)
    return constants[0], st.initial(params, constants)[0]


def test_constants_convert_per_litre_units_once() -> None:
    c, _ = records(PatientParams())
    assert units.ML_PER_L == 1000.0
    assert c["r_u_m_cmh2o_s_ml"] == pytest.approx(20.0 / 1000.0)  # cmH2O s/L -> cmH2O s/ml
    assert c["k_u_cmh2o_s2_ml2"] == pytest.approx(60.0 / 1e6)  # cmH2O s^2/L^2 -> s^2/ml^2
    assert c["i_u_cmh2o_s2_ml"] == pytest.approx(0.33 / 1000.0)
    assert c["c_ve_ml_cmh2o"] == pytest.approx(0.005 * 1000.0)  # L/cmH2O -> ml/cmH2O
    assert c["r_s_m_cmh2o_s_ml"] == pytest.approx(12.0 / 1000.0)


def test_every_constant_and_state_field_is_set() -> None:
    """No field of the records is left at a silent zero by omission."""
    params = PatientParams().replace(
        breathing={"rate_mode": "variable", "apnea": True},
        interventions={"p_ao_cmh2o": 2.0, "cpap_trigger_f_rec": 0.9},
        volume_loss={"rule": "brown_pip", "drive": "mid", "open_fraction": "f_rec_over_gamma",
                     "gamma_update": "all_closed", "permanent_closure_fraction": 0.1},
        chest_wall={"c_w_cmh2o": 0.5}, initial={"flow_ml_s": 1.0, "p_ve_cmh2o": 0.1})
    c, s = records(params)
    assert [n for n in st.CONSTANTS.names if c[n] == 0] == []
    loop = {"t0_s", "tau_s", "breath", "in_apnea", "apnea_done", "cpap_on", "failed",
            "failure_time_s", "vt_count", "vt_head", "next_sample_s", "status",
            "apnea_request_s", "tau_ei_s", "tau_ee_s", "breath_steps", "h_s",
            "steps_accepted", "steps_rejected", "rhs_evaluations", "y_ei", "y_ee"}
    assert [n for n in st.STATE.names if n not in loop and np.all(s[n] == 0)] == []
    assert all(np.all(s[n] == 0) for n in loop)  # a new run starts from nothing


def test_braking_scales_expiratory_r_u_and_k_u_together() -> None:
    c, s = records(preset_params("high_cw_braking"))
    assert s["r_u_m_e_cmh2o_s_ml"] / c["r_u_m_cmh2o_s_ml"] == pytest.approx(10.0)
    assert s["k_u_e_cmh2o_s2_ml2"] / c["k_u_cmh2o_s2_ml2"] == pytest.approx(10.0)
    inspiratory, _ = eq.upper_airway_terms(10.0, c, s)
    expiratory, _ = eq.upper_airway_terms(-10.0, c, s)
    assert expiratory / inspiratory == pytest.approx(10.0)


@pytest.mark.parametrize("preset", ["high_cw", "low_cw_braking"])
@pytest.mark.parametrize("state", [
    (0.0, 1e-4, 0.95, 0.0), (15.0, 0.8, 2.0, 0.3), (-12.0, 1.6, 3.5, -0.2),
])
def test_analytic_jacobian_matches_finite_differences(preset: str, state: tuple) -> None:
    c, s = records(preset_params(preset))
    y = np.array(state, dtype=float)
    tau = 0.37
    jac, dfdt = np.zeros((4, 4)), np.zeros(4)
    eq.jacobian(tau, y, c, s, jac, dfdt)
    numeric = np.zeros((4, 4))
    f_plus, f_minus = np.zeros(4), np.zeros(4)
    for j in range(4):
        h = 1e-6 * max(abs(y[j]), 1e-3)
        yp, ym = y.copy(), y.copy()
        yp[j] += h
        ym[j] -= h
        eq.rhs(tau, yp, c, s, f_plus)
        eq.rhs(tau, ym, c, s, f_minus)
        numeric[:, j] = (f_plus - f_minus) / (2 * h)
    scale = np.abs(numeric).max(axis=1, keepdims=True) + 1e-12
    assert np.max(np.abs(jac - numeric) / scale) < 1e-5
    h = 1e-6
    eq.rhs(tau + h, y, c, s, f_plus)
    eq.rhs(tau - h, y, c, s, f_minus)
    assert dfdt == pytest.approx((f_plus - f_minus) / (2 * h), rel=1e-5, abs=1e-6)


def test_initial_state_is_table6() -> None:
    p = preset_params("high_cw")
    y0 = initial_state(p)
    assert y0[st.FLOW] == 0.0 and y0[st.VCOL] == pytest.approx(1e-4) and y0[st.PVE] == 0.0
    assert y0[st.PEL] == pytest.approx(0.954, abs=2e-3)  # P_el at FRC, Table 6 (c_F/d_F 0.125/0.5)


@pytest.fixture(scope="module")
def waveform() -> np.ndarray:
    """10 s at 1 ms with volume loss off (see the breath-boundary test below)."""
    patient = Patient(preset_params("high_cw").replace(volume_loss={"enabled": False}))
    return patient.advance(10.0, 0.001).samples


def test_volume_identity_every_sample(waveform: np.ndarray) -> None:
    """V = V_A + V_c (Eq 4 state) and V = V_cw (chest wall, Eq 9) at every sample."""
    from preterm_lung_sim.model.constitutive import chest_wall_volume

    p = preset_params("high_cw")
    v = waveform[:, COL["volume_ml"]]
    assert np.allclose(v, waveform[:, COL["v_a_ml"]] + waveform[:, COL["v_c_ml"]], rtol=1e-12)
    v_cw = np.array([chest_wall_volume(x, p.a_w_ml, p.b_w_ml, p.chest_wall.c_w_cmh2o,
                                       p.chest_wall.d_w_cmh2o)
                     for x in waveform[:, COL["p_cw_cmh2o"]]])
    assert np.allclose(v, v_cw, rtol=1e-9)


def test_mass_balance_flow_integral_equals_volume_change(waveform: np.ndarray) -> None:
    # From t = 1 s: the first milliseconds from rest (Table 6: V_dot = 0 with P_mus
    # already acting) are a transient faster than the 1 ms trapezoid can follow.
    waveform = waveform[waveform[:, COL["t_s"]] >= 1.0]
    t = waveform[:, COL["t_s"]]
    v = waveform[:, COL["volume_ml"]]
    flow = waveform[:, COL["flow_ml_s"]]
    integral = np.concatenate([[0.0], np.cumsum(np.diff(t) * 0.5 * (flow[1:] + flow[:-1]))])
    # Trapezoid error at 1 ms on ~20 ml/s signals is < 1e-4 ml; V_T is ~6 ml.
    assert np.max(np.abs(integral - (v - v[0]))) < 2e-3
    alveolar = waveform[:, COL["alveolar_flow_ml_s"]]
    v_a = waveform[:, COL["v_a_ml"]]
    steps_a = np.diff(t) * 0.5 * (alveolar[1:] + alveolar[:-1])
    integral_a = np.concatenate([[0.0], np.cumsum(steps_a)])
    assert np.max(np.abs(integral_a - (v_a - v_a[0]))) < 2e-3


def test_pressure_loop_sums(waveform: np.ndarray) -> None:
    """P_pl = P_cw + P_mus, P_A = P_pl + P_el + P_ve (Appendix)."""
    w = {k: waveform[:, i] for k, i in COL.items()}
    assert np.allclose(w["p_pl_cmh2o"], w["p_cw_cmh2o"] + w["p_mus_cmh2o"])
    assert np.allclose(w["p_a_cmh2o"], w["p_pl_cmh2o"] + w["p_el_cmh2o"] + w["p_ve_cmh2o"])
    assert np.allclose(w["p_ldyn_cmh2o"], w["p_el_cmh2o"] + w["p_ve_cmh2o"])


def test_volume_loss_step_moves_v_a_at_fixed_p_el() -> None:
    """At a breath boundary the new c_F, d_F shift V_A(P_el) with P_el (the state)
    carried over, as the paper carries the end state (docs/model.md, 'Mass balance')."""
    patient = Patient(preset_params("high_cw"))
    patient.advance(0.999, 0.0)
    c = patient.constants[0]
    y_before, s_before = patient.y.copy(), patient.state.copy()[0]
    patient.advance(0.002, 0.0)
    assert patient.breath_index == 1
    assert patient.state[0]["c_f_cmh2o"] > s_before["c_f_cmh2o"]
    v_a_old = eq.lung_volume(y_before[st.PEL], c, s_before)
    v_a_new = eq.lung_volume(y_before[st.PEL], c, patient.state[0])
    assert v_a_new < v_a_old
    assert 0.0 < v_a_old - v_a_new < 0.01  # ml per breath, far below V_T = 6 ml
