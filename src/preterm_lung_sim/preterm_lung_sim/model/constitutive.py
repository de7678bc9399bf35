"""Constitutive relations of the paper, Eqs (5)-(13), in internal units.

All functions are scalar, compiled with numba (``njit``) so the right-hand
side can call them without Python overhead; each also works on plain floats
from Python (numba dispatches) and their ``.py_func`` is the pure-Python
original. Units: ml, s, cmH2O; resistances cmH2O s/ml (see :mod:`units`).
"""

from __future__ import annotations

import math

from numba import njit

# ---------------------------------------------------------------- resistances


@njit(cache=True)
def upper_airway_resistance(flow_ml_s: float, r_u_m: float, k_u: float) -> float:
    """Rohrer resistance R_u = R_u,m + K_u |V_dot|, Eq (5)."""
    return r_u_m + k_u * abs(flow_ml_s)


@njit(cache=True)
def collapsible_airway_resistance(v_c_ml: float, k_c: float, v_c_max_ml: float) -> float:
    """R_c = K_c (V_c,max / V_c)^2, Eq (6) (Poiseuille, constant length)."""
    ratio = v_c_max_ml / v_c_ml
    return k_c * ratio * ratio


@njit(cache=True)
def small_airway_resistance(
    v_a_ml: float, r_s_m: float, r_s_d: float, k_s: float, rv_ml: float, tlc_ml: float
) -> float:
    """R_s = R_s,d exp(K_s (V_A - RV)/(TLC - RV)) + R_s,m, Eq (7)."""
    return r_s_d * math.exp(k_s * (v_a_ml - rv_ml) / (tlc_ml - rv_ml)) + r_s_m


# ------------------------------------------------------ collapsible airway V_c


@njit(cache=True)
def collapsible_airway_volume(p_tm: float, v_c_max_ml: float, c_c: float, d_c: float) -> float:
    """Sigmoid V_c = V_c,max / (1 + exp(-(P_tm - c_c)/d_c)), Eq (8)."""
    return v_c_max_ml / (1.0 + math.exp(-(p_tm - c_c) / d_c))


@njit(cache=True)
def transmural_pressure(v_c_ml: float, v_c_max_ml: float, c_c: float, d_c: float) -> float:
    """Inverse of Eq (8): P_tm = c_c - d_c ln(V_c,max/V_c - 1) (Appendix)."""
    return c_c - d_c * math.log(v_c_max_ml / v_c_ml - 1.0)


@njit(cache=True)
def collapsible_airway_elastance(v_c_ml: float, v_c_max_ml: float, d_c: float) -> float:
    """dP_tm/dV_c = d_c V_c,max / (V_c (V_c,max - V_c)) (1 / compliance of Eq 8)."""
    return d_c * v_c_max_ml / (v_c_ml * (v_c_max_ml - v_c_ml))


# ------------------------------------------------------------- chest wall V_cw


@njit(cache=True)
def chest_wall_volume(p_cw: float, a_w: float, b_w: float, c_w: float, d_w: float) -> float:
    """Softplus V_cw = a_w + b_w ln(1 + exp((P_cw - c_w)/d_w)), Eq (9) with a_w = RV."""
    x = (p_cw - c_w) / d_w
    if x > 30.0:
        return a_w + b_w * (x + math.log1p(math.exp(-x)))
    return a_w + b_w * math.log1p(math.exp(x))


@njit(cache=True)
def chest_wall_pressure(v_ml: float, a_w: float, b_w: float, c_w: float, d_w: float) -> float:
    """Inverse of Eq (9): P_cw = c_w + d_w ln(exp((V - a_w)/b_w) - 1) (Appendix).

    Defined for V > a_w (= RV); evaluated stably as ln(expm1(x)).
    """
    x = (v_ml - a_w) / b_w
    if x > 30.0:
        return c_w + d_w * (x + math.log1p(-math.exp(-x)))
    return c_w + d_w * math.log(math.expm1(x))


@njit(cache=True)
def chest_wall_elastance(v_ml: float, a_w: float, b_w: float, d_w: float) -> float:
    """dP_cw/dV = (d_w/b_w) / (1 - exp(-(V - a_w)/b_w))."""
    x = (v_ml - a_w) / b_w
    return (d_w / b_w) / (-math.expm1(-x))


# -------------------------------------------------------- alveolar compartment


@njit(cache=True)
def recruited_fraction(p_el: float, alpha: float, gamma: float, c_f: float, d_f: float) -> float:
    """F_rec = alpha + (gamma - alpha)/(1 + exp(-(P_el - c_F)/d_F)), Eq (12)."""
    return alpha + (gamma - alpha) / (1.0 + math.exp(-(p_el - c_f) / d_f))


@njit(cache=True)
def lung_elastic_volume(p_el: float, vc_ml: float, k: float) -> float:
    """V_el = VC (1 - exp(-k P_el)), Eq (11)."""
    return -vc_ml * math.expm1(-k * p_el)


@njit(cache=True)
def alveolar_volume(
    p_el: float, vc_ml: float, k: float, rv_ml: float,
    alpha: float, gamma: float, c_f: float, d_f: float,
) -> float:
    """V_A = V_el(P_el) F_rec(P_el) + RV, Eq (10)."""
    return lung_elastic_volume(p_el, vc_ml, k) * recruited_fraction(
        p_el, alpha, gamma, c_f, d_f
    ) + rv_ml


@njit(cache=True)
def alveolar_compliance_terms(
    p_el: float, vc_ml: float, k: float,
    alpha: float, gamma: float, c_f: float, d_f: float,
) -> tuple[float, float]:
    """C_A = dV_A/dP_el and its derivative dC_A/dP_el, closed form of Eq (10).

    C_A = VC k e^{-kP} F + V_el F',  F' = (gamma - alpha) s (1 - s)/d_F,
    with s the logistic of Eq (12).
    """
    e = math.exp(-k * p_el)
    v_el = vc_ml * (1.0 - e)
    s = 1.0 / (1.0 + math.exp(-(p_el - c_f) / d_f))
    f = alpha + (gamma - alpha) * s
    f1 = (gamma - alpha) * s * (1.0 - s) / d_f
    f2 = (gamma - alpha) * s * (1.0 - s) * (1.0 - 2.0 * s) / (d_f * d_f)
    dv_el = vc_ml * k * e
    d2v_el = -vc_ml * k * k * e
    c_a = dv_el * f + v_el * f1
    dc_a = d2v_el * f + 2.0 * dv_el * f1 + v_el * f2
    return c_a, dc_a


@njit(cache=True)
def alveolar_compliance(
    p_el: float, vc_ml: float, k: float,
    alpha: float, gamma: float, c_f: float, d_f: float,
) -> float:
    """C_A = dV_A/dP_el (ml/cmH2O), closed form of the derivative of Eq (10)."""
    return alveolar_compliance_terms(p_el, vc_ml, k, alpha, gamma, c_f, d_f)[0]


# ------------------------------------------------------------- muscle pressure


@njit(cache=True)
def muscle_pressure(tau_s: float, period_s: float, a_mus: float) -> float:
    """P_mus = A_mus cos(2 pi tau/T) - A_mus, Eq (13); tau = time within the breath."""
    return a_mus * (math.cos(2.0 * math.pi * tau_s / period_s) - 1.0)


@njit(cache=True)
def muscle_pressure_rate(tau_s: float, period_s: float, a_mus: float) -> float:
    """dP_mus/dt of Eq (13)."""
    w = 2.0 * math.pi / period_s
    return -a_mus * w * math.sin(w * tau_s)
