"""Agreement with the authors' later formulation of the same model (no volume loss).

The authors' later parameter-identifiability code (Foster and Ellwein Fix,
"Practical parameter identifiability in the extremely preterm infant",
github.com/RiccaRomano/Param_Ident_Infant, Model.m / load_pars.m) writes the
model in litres with F_rec = 1/(1 + exp(-(P_el - c_F)/d_F)) (alpha = 0,
gamma = 1), b_w = nu VC / ln(1 + exp(-c_w/d_w)) and the same loop equation,
for a surfactant-treated and a surfactant-deficient lung at CPAP 0-8 cmH2O.
Below is an independent transcription of those equations in litres, solved
with scipy's Radau at tight tolerances, against the Patient with
``lung.alpha_from_beta: false, lung.alpha_value: 0`` (docs/model.md,
"Recruitment offset"). Agreement: V_T, C_dyn, flow and pressure extremes of
breath 8 within 0.05%.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import PatientParams
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, Patient

HEALTH = {  # load_pars.m: the two lung-health sets (the rest is shared)
    "treated": {"c_f": 0.1, "d_f": 0.4, "k": 0.07, "tlc": 0.063},
    "deficient": {"c_f": 8.0, "d_f": 3.0, "k": 0.04, "tlc": 0.053},
}
SHARED = {"rv": 0.023, "rr": 60.0, "nu": 0.25, "c_w": 0.0, "d_w": 0.48, "a_mus": 1.85,
          "r_um": 20.0, "k_u": 60.0, "k_c": 0.1, "r_sm": 12.0, "r_sd": 20.0, "k_s": -15.0,
          "i_u": 0.33, "c_c": 4.4, "d_c": 4.4, "v_c_max": 0.0025, "c_ve": 0.005, "r_ve": 20.0}
BREATHS = 8


def later_rhs(t: float, y: np.ndarray, q: dict[str, float], p_ao: float) -> list[float]:
    """Model.m in litres: states V_dot (L/s), P_el, V_c (L), P_ve."""
    v_dot, p_el, v_c, p_ve = y
    period = 60.0 / q["rr"]
    p_mus = q["a_mus"] * math.cos(2.0 * math.pi * t / period) - q["a_mus"]
    vc = q["tlc"] - q["rv"]
    b_w = q["nu"] * vc / math.log(math.exp(-q["c_w"] / q["d_w"]) + 1.0)
    e = math.exp(-(p_el - q["c_f"]) / q["d_f"])
    f_rec = 1.0 / (1.0 + e)
    v_el = vc * (1.0 - math.exp(-q["k"] * p_el))
    v_a = f_rec * v_el + q["rv"]
    c_a = (vc * q["k"] * math.exp(-q["k"] * p_el)) * f_rec + v_el * e / (q["d_f"] * (1 + e) ** 2)
    p_cw = q["c_w"] + q["d_w"] * math.log(math.exp((v_a + v_c - q["rv"]) / b_w) - 1.0)
    p_tm = q["c_c"] - q["d_c"] * math.log(q["v_c_max"] / v_c - 1.0)
    p_pl = p_cw + p_mus
    p_alv = p_el + p_ve + p_pl
    p_c = p_tm + p_pl
    r_c = q["k_c"] * (q["v_c_max"] / v_c) ** 2
    r_s = q["r_sd"] * math.exp(q["k_s"] * (v_a - q["rv"]) / (q["tlc"] - q["rv"])) + q["r_sm"]
    r_u = q["r_um"] + q["k_u"] * abs(v_dot)
    v_a_dot = (p_c - p_alv) / r_s
    return [(p_ao - (v_dot * r_c + p_c) - r_u * v_dot) / q["i_u"], v_a_dot / c_a,
            v_dot - v_a_dot, (v_a_dot - p_ve / q["r_ve"]) / q["c_ve"]]


def patient_params(health: str, p_ao: float) -> PatientParams:
    h = HEALTH[health]
    return PatientParams().replace(
        volumes={"tlc_ml": h["tlc"] * 1000.0, "rv_ml": 23.0},
        lung={"c_f_cmh2o": h["c_f"], "d_f_cmh2o": h["d_f"], "k_per_cmh2o": h["k"],
              "alpha_from_beta": False, "alpha_value": 0.0, "gamma": 1.0},
        chest_wall={"nu": 0.25, "c_w_cmh2o": 0.0, "d_w_cmh2o": 0.48},
        breathing={"a_mus_cmh2o": 1.85, "rate_br_min": 60.0},
        interventions={"p_ao_cmh2o": p_ao},
        volume_loss={"enabled": False},
    )


def breath_summary(t: np.ndarray, flow_ml_s: np.ndarray, v_a_ml: np.ndarray,
                   p_el: np.ndarray, p_ldyn: np.ndarray) -> dict[str, float]:
    i_ei, i_ee = int(np.argmax(v_a_ml)), int(np.argmin(v_a_ml))
    v_t = v_a_ml[i_ei] - v_a_ml[i_ee]
    return {"v_t_ml": v_t, "c_dyn": v_t / (p_el[i_ei] - p_el[i_ee]),
            "flow_max": flow_ml_s.max(), "flow_min": flow_ml_s.min(),
            "p_ldyn_max": p_ldyn.max(), "p_ldyn_min": p_ldyn.min()}


@pytest.mark.parametrize("p_ao", [0.0, 4.0, 8.0])
@pytest.mark.parametrize("health", ["treated", "deficient"])
def test_matches_the_later_formulation_within_0_05_percent(health: str, p_ao: float) -> None:
    params = patient_params(health, p_ao)
    patient = Patient(params)
    y0 = patient.y.copy()
    patient.run_breaths(BREATHS - 1, stop_on_failure=False)
    chunk = patient.advance(1.0, sample_period_s=0.002)
    col = {n: chunk.samples[:, i] for i, n in enumerate(SAMPLE_COLUMNS)}
    ours = breath_summary(col["t_s"], col["flow_ml_s"], col["v_a_ml"], col["p_el_cmh2o"],
                          col["p_ldyn_cmh2o"])
    assert chunk.breaths[0, bl.M_INDEX] == BREATHS - 1

    q: dict[str, Any] = {**SHARED, **HEALTH[health]}
    start = [y0[0] / 1000.0, y0[2], y0[1] / 1000.0, y0[3]]  # same initial state, litres
    t_eval = col["t_s"]
    sol = solve_ivp(later_rhs, (0.0, float(t_eval[-1])), start, method="Radau",
                    t_eval=t_eval, rtol=1e-10, atol=1e-13, args=(q, p_ao))
    assert sol.success, sol.message
    v_dot, p_el, v_c, p_ve = sol.y
    vc = q["tlc"] - q["rv"]
    v_a = (vc * (1.0 - np.exp(-q["k"] * p_el)) / (1.0 + np.exp(-(p_el - q["c_f"]) / q["d_f"]))
           + q["rv"]) * 1000.0
    ref = breath_summary(t_eval, v_dot * 1000.0, v_a, p_el, p_el + p_ve)
    for key, value in ref.items():
        assert ours[key] == pytest.approx(value, rel=5e-4), (health, p_ao, key, ours[key], value)
