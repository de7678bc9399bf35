"""State equations (4) with the Appendix's loop signs, analytic Jacobian, outputs.

State vector ``y = [V_dot, V_c, P_el, P_ve]`` (ml/s, ml, cmH2O, cmH2O; slots
:data:`~.state.FLOW` ... :data:`~.state.PVE`). Every function takes the
infant's constants ``c`` and the state in force ``s`` (c_F, d_F, gamma, alpha,
A_mus, period, P_ao, the expiratory larynx): the named records of
:mod:`.state`, in internal units.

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
from .state import FLOW, PEL, PVE, VCOL, Record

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


@njit(cache=True)
def lung_volume(p_el: float, c: Record, s: Record) -> float:
    """V_A(P_el) of Eq (10) with the current recruitment parameters."""
    return alveolar_volume(p_el, c.vc_ml, c.k_per_cmh2o, c.rv_ml, s.alpha, s.gamma,
                           s.c_f_cmh2o, s.d_f_cmh2o)


@njit(cache=True)
def upper_airway_terms(flow: float, c: Record, s: Record) -> tuple[float, float]:
    """R_u (Eq 5, expiratory values when flow < 0) and d(R_u V_dot)/dV_dot."""
    if flow >= 0.0:
        rum, ku = c.r_u_m_cmh2o_s_ml, c.k_u_cmh2o_s2_ml2
    else:
        rum, ku = s.r_u_m_e_cmh2o_s_ml, s.k_u_e_cmh2o_s2_ml2
    a = abs(flow)
    return rum + ku * a, rum + 2.0 * ku * a


@njit(cache=True)
def loop_terms(tau: float, y: np.ndarray, c: Record,
               s: Record) -> tuple[float, float, float, float, float, float, float]:
    """V_A, P_cw, P_tm, P_mus, R_s, R_c, R_u of one state (Eqs 5-13), internal units."""
    return loop_terms_at(tau, y, lung_volume(y[PEL], c, s), c, s)


@njit(cache=True)
def loop_terms_at(tau: float, y: np.ndarray, v_a: float, c: Record,
                  s: Record) -> tuple[float, float, float, float, float, float, float]:
    """:func:`loop_terms` with V_A = lung_volume(y[PEL]) already known (the integrator
    has it from its domain check: the same number, computed once)."""
    flow, v_c = y[FLOW], y[VCOL]
    p_cw = chest_wall_pressure(v_a + v_c, c.a_w_ml, c.b_w_ml, c.c_w_cmh2o, c.d_w_cmh2o)
    p_tm = transmural_pressure(v_c, c.v_c_max_ml, c.c_c_cmh2o, c.d_c_cmh2o)
    p_mus = muscle_pressure(tau, s.period_s, s.a_mus_cmh2o)
    r_s = small_airway_resistance(v_a, c.r_s_m_cmh2o_s_ml, c.r_s_d_cmh2o_s_ml, c.k_s,
                                  c.rv_ml, c.tlc_ml)
    r_c = collapsible_airway_resistance(v_c, c.k_c_cmh2o_s_ml, c.v_c_max_ml)
    r_u = upper_airway_terms(flow, c, s)[0]
    return v_a, p_cw, p_tm, p_mus, r_s, r_c, r_u


@njit(cache=True)
def rhs(tau: float, y: np.ndarray, c: Record, s: Record, out: np.ndarray) -> None:
    """Right-hand side of Eq (4); ``tau`` is the time within the breath."""
    rhs_at(tau, y, lung_volume(y[PEL], c, s), c, s, out)


@njit(cache=True)
def rhs_at(tau: float, y: np.ndarray, v_a: float, c: Record, s: Record,
           out: np.ndarray) -> None:
    """:func:`rhs` with V_A = lung_volume(y[PEL]) already known."""
    flow, p_el, p_ve = y[FLOW], y[PEL], y[PVE]
    _, p_cw, p_tm, p_mus, r_s, r_c, r_u = loop_terms_at(tau, y, v_a, c, s)
    c_a = alveolar_compliance_terms(p_el, c.vc_ml, c.k_per_cmh2o, s.alpha, s.gamma,
                                    s.c_f_cmh2o, s.d_f_cmh2o)[0]
    flow_a = (p_tm - p_el - p_ve) / r_s
    out[FLOW] = (s.p_ao_cmh2o - (r_u + r_c) * flow - p_tm - p_cw - p_mus) / c.i_u_cmh2o_s2_ml
    out[VCOL] = flow - flow_a
    out[PEL] = flow_a / c_a
    out[PVE] = (flow_a - p_ve / c.r_ve_cmh2o_s_ml) / c.c_ve_ml_cmh2o


@njit(cache=True)
def jacobian(tau: float, y: np.ndarray, c: Record, s: Record, jac: np.ndarray,
             dfdt: np.ndarray) -> None:
    """Analytic Jacobian d(rhs)/dy and the explicit time derivative d(rhs)/dt."""
    jacobian_at(tau, y, lung_volume(y[PEL], c, s), c, s, jac, dfdt)


@njit(cache=True)
def jacobian_at(tau: float, y: np.ndarray, v_a: float, c: Record, s: Record,
                jac: np.ndarray, dfdt: np.ndarray) -> None:
    """:func:`jacobian` with V_A = lung_volume(y[PEL]) already known."""
    flow, v_c, p_el, p_ve = y[FLOW], y[VCOL], y[PEL], y[PVE]
    c_a, dc_a = alveolar_compliance_terms(p_el, c.vc_ml, c.k_per_cmh2o, s.alpha, s.gamma,
                                          s.c_f_cmh2o, s.d_f_cmh2o)
    v = v_a + v_c
    e_cw = chest_wall_elastance(v, c.a_w_ml, c.b_w_ml, c.d_w_cmh2o)
    p_tm = transmural_pressure(v_c, c.v_c_max_ml, c.c_c_cmh2o, c.d_c_cmh2o)
    e_tm = collapsible_airway_elastance(v_c, c.v_c_max_ml, c.d_c_cmh2o)
    x = c.k_s / (c.tlc_ml - c.rv_ml)
    ex = c.r_s_d_cmh2o_s_ml * np.exp(x * (v_a - c.rv_ml))
    r_s = ex + c.r_s_m_cmh2o_s_ml
    dr_s = ex * x  # dR_s/dV_A
    r_c = collapsible_airway_resistance(v_c, c.k_c_cmh2o_s_ml, c.v_c_max_ml)
    dr_c = -2.0 * r_c / v_c
    dru = upper_airway_terms(flow, c, s)[1]
    n = p_tm - p_el - p_ve
    flow_a = n / r_s
    # partials of V_dot_A
    fa_c = e_tm / r_s
    fa_a = -1.0 / r_s - n * dr_s * c_a / (r_s * r_s)
    fa_e = -1.0 / r_s
    iu = c.i_u_cmh2o_s2_ml
    c_ve = c.c_ve_ml_cmh2o
    jac[FLOW, FLOW] = -(dru + r_c) / iu
    jac[FLOW, VCOL] = -(dr_c * flow + e_tm + e_cw) / iu
    jac[FLOW, PEL] = -(e_cw * c_a) / iu
    jac[FLOW, PVE] = 0.0
    jac[VCOL, FLOW] = 1.0
    jac[VCOL, VCOL] = -fa_c
    jac[VCOL, PEL] = -fa_a
    jac[VCOL, PVE] = -fa_e
    jac[PEL, FLOW] = 0.0
    jac[PEL, VCOL] = fa_c / c_a
    jac[PEL, PEL] = fa_a / c_a - flow_a * dc_a / (c_a * c_a)
    jac[PEL, PVE] = fa_e / c_a
    jac[PVE, FLOW] = 0.0
    jac[PVE, VCOL] = fa_c / c_ve
    jac[PVE, PEL] = fa_a / c_ve
    jac[PVE, PVE] = (fa_e - 1.0 / c.r_ve_cmh2o_s_ml) / c_ve
    dfdt[FLOW] = -muscle_pressure_rate(tau, s.period_s, s.a_mus_cmh2o) / iu
    dfdt[VCOL] = 0.0
    dfdt[PEL] = 0.0
    dfdt[PVE] = 0.0


@njit(cache=True)
def outputs(tau: float, y: np.ndarray, c: Record, s: Record, out: np.ndarray) -> None:
    """Every derived signal of one state (pressures cmH2O, R in cmH2O s/L)."""
    flow, v_c, p_el, p_ve = y[FLOW], y[VCOL], y[PEL], y[PVE]
    v_a, p_cw, p_tm, p_mus, r_s, r_c, r_u = loop_terms(tau, y, c, s)
    p_pl = p_cw + p_mus
    out[O_PAO] = s.p_ao_cmh2o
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
    out[O_FREC] = recruited_fraction(p_el, s.alpha, s.gamma, s.c_f_cmh2o, s.d_f_cmh2o)
    out[O_RU] = r_u * units.PER_ML_TO_PER_L
    out[O_RC] = r_c * units.PER_ML_TO_PER_L
    out[O_RS] = r_s * units.PER_ML_TO_PER_L
