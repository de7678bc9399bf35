"""State equations (4) with the Appendix's loop signs, analytic Jacobian, outputs.

State vector ``y = [V_dot, V_c, P_el, P_ve]`` (ml/s, ml, cmH2O, cmH2O).
Parameters travel as one float64 vector ``p`` in internal units; the index
constants below name its slots and :func:`pack` fills it from
:class:`~preterm_lung_sim.model.params.PatientParams`.

Equations as implemented (docs/model.md explains the sign choice)::

    I_u dV_dot/dt = P_ao - (R_u + R_c) V_dot - P_tm - P_cw - P_mus
    dV_c/dt       = V_dot - V_dot_A
    dP_el/dt      = V_dot_A / C_A(P_el)
    dP_ve/dt      = (V_dot_A - P_ve/R_ve) / C_ve
    V_dot_A       = (P_tm - P_el - P_ve) / R_s(V_A)
    V = V_A(P_el) + V_c = V_cw,  P_cw = P_cw(V),  P_tm = P_tm(V_c)
"""

from __future__ import annotations

import numpy as np
from numba import njit

from . import units
from .constitutive import (
    alveolar_compliance_terms,
    alveolar_volume,
    chest_wall_elastance,
    chest_wall_pressure,
    collapsible_airway_elastance,
    collapsible_airway_resistance,
    muscle_pressure,
    muscle_pressure_rate,
    recruited_fraction,
    small_airway_resistance,
    transmural_pressure,
)
from .params import PatientParams

# ---- parameter vector slots (internal units) --------------------------------
TLC, RV, VC, K = 0, 1, 2, 3
ALPHA, GAMMA, CF, DF = 4, 5, 6, 7
AW, BW, CW, DW = 8, 9, 10, 11
VCMAX, CC, DC, KC = 12, 13, 14, 15
RSM, RSD, KS = 16, 17, 18
IU, RUM_I, KU_I, RUM_E, KU_E = 19, 20, 21, 22, 23
CVE, RVE = 24, 25
PAO, AMUS, PERIOD = 26, 27, 28
BETA = 29
N_PARAMS = 30

# ---- state slots --------------------------------------------------------------
FLOW, VCOL, PEL, PVE = 0, 1, 2, 3
N_STATE = 4

# ---- output slots (one sample of the derived signals) -----------------------
(
    O_PAO, O_PA, O_PPL, O_PEL, O_PVE, O_PLDYN, O_PTM, O_PCW, O_PMUS,
    O_FLOW, O_FLOWA, O_VA, O_VC, O_V, O_FREC, O_RU, O_RC, O_RS,
) = range(18)
N_OUT = 18
OUTPUT_NAMES = (
    "p_ao_cmh2o", "p_a_cmh2o", "p_pl_cmh2o", "p_el_cmh2o", "p_ve_cmh2o",
    "p_ldyn_cmh2o", "p_tm_cmh2o", "p_cw_cmh2o", "p_mus_cmh2o", "flow_ml_s",
    "alveolar_flow_ml_s", "v_a_ml", "v_c_ml", "volume_ml", "f_rec",
    "r_u_cmh2o_s_l", "r_c_cmh2o_s_l", "r_s_cmh2o_s_l",
)


def pack(p: PatientParams) -> np.ndarray:
    """Parameter vector in internal units: the one place units are converted."""
    v = np.zeros(N_PARAMS)
    v[TLC], v[RV], v[VC], v[K] = p.volumes.tlc_ml, p.volumes.rv_ml, p.vc_ml, p.lung.k_per_cmh2o
    v[BETA], v[GAMMA] = p.lung.beta, p.lung.gamma
    v[CF], v[DF], v[ALPHA] = p.lung.c_f_cmh2o, p.lung.d_f_cmh2o, p.alpha
    v[AW], v[BW], v[CW], v[DW] = p.a_w_ml, p.b_w_ml, p.chest_wall.c_w_cmh2o, p.chest_wall.d_w_cmh2o
    ca = p.collapsible_airway
    v[VCMAX], v[CC], v[DC] = ca.v_c_max_ml, ca.c_c_cmh2o, ca.d_c_cmh2o
    v[KC] = ca.k_c_cmh2o_s_l * units.PER_L_TO_PER_ML
    sa = p.small_airways
    v[RSM] = sa.r_s_m_cmh2o_s_l * units.PER_L_TO_PER_ML
    v[RSD] = sa.r_s_d_cmh2o_s_l * units.PER_L_TO_PER_ML
    v[KS] = sa.k_s
    ua = p.upper_airway
    v[IU] = ua.i_u_cmh2o_s2_l * units.PER_L_TO_PER_ML
    v[RUM_I] = ua.r_u_m_cmh2o_s_l * units.PER_L_TO_PER_ML
    v[KU_I] = ua.k_u_cmh2o_s2_l2 * units.PER_L2_TO_PER_ML2
    set_larynx(v, ua.expiratory_r_u_m_cmh2o_s_l)
    v[CVE] = p.viscoelastic.c_ve_l_cmh2o * units.L_TO_ML
    v[RVE] = p.viscoelastic.r_ve_cmh2o_s_l * units.PER_L_TO_PER_ML
    v[PAO] = p.interventions.p_ao_cmh2o
    v[AMUS] = p.breathing.a_mus_cmh2o
    v[PERIOD] = 60.0 / p.breathing.rate_br_min
    return v


def set_larynx(v: np.ndarray, expiratory_r_u_m_cmh2o_s_l: float) -> None:
    """Expiratory R_u,m (cmH2O s/L); K_u during expiration scales by the same factor.

    Table 3: braking is R_u,m 20 -> 200 together with K_u 60 -> 600.
    """
    factor = expiratory_r_u_m_cmh2o_s_l * units.PER_L_TO_PER_ML / v[RUM_I]
    v[RUM_E] = v[RUM_I] * factor
    v[KU_E] = v[KU_I] * factor


@njit(cache=True)
def lung_volume(p_el: float, p: np.ndarray) -> float:
    """V_A(P_el) of Eq (10) with the current recruitment parameters."""
    return alveolar_volume(p_el, p[VC], p[K], p[RV], p[ALPHA], p[GAMMA], p[CF], p[DF])


@njit(cache=True)
def upper_airway_terms(flow: float, p: np.ndarray) -> tuple[float, float]:
    """R_u (Eq 5, expiratory values when flow < 0) and d(R_u V_dot)/dV_dot."""
    if flow >= 0.0:
        rum, ku = p[RUM_I], p[KU_I]
    else:
        rum, ku = p[RUM_E], p[KU_E]
    a = abs(flow)
    return rum + ku * a, rum + 2.0 * ku * a


@njit(cache=True)
def loop_terms(tau: float, y: np.ndarray,
               p: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    """V_A, P_cw, P_tm, P_mus, R_s, R_c, R_u of one state (Eqs 5-13), internal units."""
    flow, v_c, p_el = y[0], y[1], y[2]
    v_a = lung_volume(p_el, p)
    p_cw = chest_wall_pressure(v_a + v_c, p[AW], p[BW], p[CW], p[DW])
    p_tm = transmural_pressure(v_c, p[VCMAX], p[CC], p[DC])
    p_mus = muscle_pressure(tau, p[PERIOD], p[AMUS])
    r_s = small_airway_resistance(v_a, p[RSM], p[RSD], p[KS], p[RV], p[TLC])
    r_c = collapsible_airway_resistance(v_c, p[KC], p[VCMAX])
    r_u = upper_airway_terms(flow, p)[0]
    return v_a, p_cw, p_tm, p_mus, r_s, r_c, r_u


@njit(cache=True)
def rhs(tau: float, y: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """Right-hand side of Eq (4); ``tau`` is the time within the breath."""
    flow, p_el, p_ve = y[0], y[2], y[3]
    v_a, p_cw, p_tm, p_mus, r_s, r_c, r_u = loop_terms(tau, y, p)
    c_a = alveolar_compliance_terms(p_el, p[VC], p[K], p[ALPHA], p[GAMMA], p[CF], p[DF])[0]
    flow_a = (p_tm - p_el - p_ve) / r_s
    out[0] = (p[PAO] - (r_u + r_c) * flow - p_tm - p_cw - p_mus) / p[IU]
    out[1] = flow - flow_a
    out[2] = flow_a / c_a
    out[3] = (flow_a - p_ve / p[RVE]) / p[CVE]


@njit(cache=True)
def jacobian(tau: float, y: np.ndarray, p: np.ndarray, jac: np.ndarray, dfdt: np.ndarray) -> None:
    """Analytic Jacobian d(rhs)/dy and the explicit time derivative d(rhs)/dt."""
    flow, v_c, p_el, p_ve = y[0], y[1], y[2], y[3]
    v_a = lung_volume(p_el, p)
    c_a, dc_a = alveolar_compliance_terms(p_el, p[VC], p[K], p[ALPHA], p[GAMMA], p[CF], p[DF])
    v = v_a + v_c
    e_cw = chest_wall_elastance(v, p[AW], p[BW], p[DW])
    p_tm = transmural_pressure(v_c, p[VCMAX], p[CC], p[DC])
    e_tm = collapsible_airway_elastance(v_c, p[VCMAX], p[DC])
    x = p[KS] / (p[TLC] - p[RV])
    ex = p[RSD] * np.exp(x * (v_a - p[RV]))
    r_s = ex + p[RSM]
    dr_s = ex * x  # dR_s/dV_A
    r_c = collapsible_airway_resistance(v_c, p[KC], p[VCMAX])
    dr_c = -2.0 * r_c / v_c
    dru = upper_airway_terms(flow, p)[1]
    n = p_tm - p_el - p_ve
    flow_a = n / r_s
    # partials of V_dot_A
    fa_c = e_tm / r_s
    fa_a = -1.0 / r_s - n * dr_s * c_a / (r_s * r_s)
    fa_e = -1.0 / r_s
    iu = p[IU]
    jac[0, 0] = -(dru + r_c) / iu
    jac[0, 1] = -(dr_c * flow + e_tm + e_cw) / iu
    jac[0, 2] = -(e_cw * c_a) / iu
    jac[0, 3] = 0.0
    jac[1, 0] = 1.0
    jac[1, 1] = -fa_c
    jac[1, 2] = -fa_a
    jac[1, 3] = -fa_e
    jac[2, 0] = 0.0
    jac[2, 1] = fa_c / c_a
    jac[2, 2] = fa_a / c_a - flow_a * dc_a / (c_a * c_a)
    jac[2, 3] = fa_e / c_a
    jac[3, 0] = 0.0
    jac[3, 1] = fa_c / p[CVE]
    jac[3, 2] = fa_a / p[CVE]
    jac[3, 3] = (fa_e - 1.0 / p[RVE]) / p[CVE]
    dfdt[0] = -muscle_pressure_rate(tau, p[PERIOD], p[AMUS]) / iu
    dfdt[1] = 0.0
    dfdt[2] = 0.0
    dfdt[3] = 0.0


@njit(cache=True)
def outputs(tau: float, y: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """Every derived signal of one state (pressures cmH2O, R in cmH2O s/L)."""
    flow, v_c, p_el, p_ve = y[0], y[1], y[2], y[3]
    v_a, p_cw, p_tm, p_mus, r_s, r_c, r_u = loop_terms(tau, y, p)
    p_pl = p_cw + p_mus
    out[O_PAO] = p[PAO]
    out[O_PPL] = p_pl
    out[O_PA] = p_pl + p_el + p_ve
    out[O_PEL] = p_el
    out[O_PVE] = p_ve
    out[O_PLDYN] = p_el + p_ve
    out[O_PTM] = p_tm
    out[O_PCW] = p_cw
    out[O_PMUS] = p_mus
    out[O_FLOW] = flow
    out[O_FLOWA] = (p_tm - p_el - p_ve) / r_s
    out[O_VA] = v_a
    out[O_VC] = v_c
    out[O_V] = v_a + v_c
    out[O_FREC] = recruited_fraction(p_el, p[ALPHA], p[GAMMA], p[CF], p[DF])
    out[O_RU] = r_u * units.PER_ML_TO_PER_L
    out[O_RC] = r_c * units.PER_ML_TO_PER_L
    out[O_RS] = r_s * units.PER_ML_TO_PER_L
