"""Appendix: steady state under constant muscle pressure and Jacobian eigenvalues.

With P_mus = P_mus,C constant and P_ao = 0, the equilibrium has zero flows,
P_ve = 0 and P_tm = P_el; the remaining unknowns P_el, V_c solve

    P_cw(V_A(P_el) + V_c) + P_mus,C + P_tm(V_c) = 0
    P_cw(V_A(P_el) + V_c) + P_mus,C + P_el      = 0

The Jacobian of Eq (4) at that point is the analytic one used by the
integrator. P_mus,C defaults to -A_mus, the mean of Eq (13) over a breath
(the Appendix does not give its value).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.optimize import fsolve

from . import equations as eq
from . import state as st
from .constitutive import chest_wall_pressure, transmural_pressure
from .params import ParameterError, PatientParams

#: Parameters varied by x2 and x10: (group, field).
VARIED = (
    ("volumes", "tlc_ml"), ("volumes", "rv_ml"), ("lung", "k_per_cmh2o"), ("lung", "beta"),
    ("lung", "c_f_cmh2o"), ("lung", "d_f_cmh2o"), ("chest_wall", "d_w_cmh2o"),
    ("collapsible_airway", "v_c_max_ml"), ("collapsible_airway", "c_c_cmh2o"),
    ("collapsible_airway", "d_c_cmh2o"), ("collapsible_airway", "k_c_cmh2o_s_l"),
    ("small_airways", "r_s_m_cmh2o_s_l"), ("small_airways", "r_s_d_cmh2o_s_l"),
    ("small_airways", "k_s"), ("upper_airway", "i_u_cmh2o_s2_l"),
    ("upper_airway", "r_u_m_cmh2o_s_l"), ("upper_airway", "k_u_cmh2o_s2_l2"),
    ("viscoelastic", "c_ve_l_cmh2o"), ("viscoelastic", "r_ve_cmh2o_s_l"),
    ("breathing", "a_mus_cmh2o"),
)


@dataclass
class StabilityResult:
    parameter: str
    factor: float
    p_el_cmh2o: float | None
    v_c_ml: float | None
    eigenvalues: list[complex]
    stable: bool | None
    note: str = ""


def _records(params: PatientParams) -> tuple[st.Record, st.Record]:
    """(constants, nominal state) with P_ao = 0 and no Eq (13) muscle pressure."""
    constants = st.constants(params)
    s = st.initial(params, constants)[0]
    s["p_ao_cmh2o"] = 0.0
    s["a_mus_cmh2o"] = 0.0  # constant P_mus enters through the equilibrium only
    return constants[0], s


def equilibrium(params: PatientParams, p_mus_c: float | None = None) -> np.ndarray:
    """State [0, V_c, P_el, 0] at equilibrium under constant P_mus."""
    c, s = _records(params)
    pm = -params.breathing.a_mus_cmh2o if p_mus_c is None else p_mus_c
    v_c_max = c["v_c_max_ml"]
    wall = (c["a_w_ml"], c["b_w_ml"], c["c_w_cmh2o"], c["d_w_cmh2o"])
    airway = (v_c_max, c["c_c_cmh2o"], c["d_c_cmh2o"])

    def residual(x: np.ndarray) -> list[float]:
        p_el, log_vc_frac = x
        v_c = v_c_max / (1.0 + np.exp(-log_vc_frac))
        p_cw = chest_wall_pressure(eq.lung_volume(p_el, c, s) + v_c, *wall)
        p_tm = transmural_pressure(v_c, *airway)
        return [p_cw + pm + p_tm, p_cw + pm + p_el]

    x, info, ier, msg = fsolve(residual, [2.0, 0.0], full_output=True)
    if ier != 1:
        raise ParameterError(f"no equilibrium found: {msg}")
    y = np.zeros(st.N_STATE)
    y[st.VCOL] = v_c_max / (1.0 + np.exp(-x[1]))
    y[st.PEL] = x[0]
    return y


def eigenvalues(params: PatientParams,
                p_mus_c: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(equilibrium state, eigenvalues of the Jacobian there)."""
    y = equilibrium(params, p_mus_c)
    c, s = _records(params)
    jac = np.empty((st.N_STATE, st.N_STATE))
    dfdt = np.empty(st.N_STATE)
    eq.jacobian(0.0, y, c, s, jac, dfdt)
    return y, np.linalg.eigvals(jac)


def analyse(params: PatientParams,
            factors: tuple[float, ...] = (2.0, 10.0)) -> list[StabilityResult]:
    """Eigenvalues at the nominal parameters and with each parameter x2, x10."""
    out = [_one(params, "nominal", 1.0)]
    for group, name in VARIED:
        for factor in factors:
            current = getattr(getattr(params, group), name)
            try:
                varied = params.replace(**{group: {name: current * factor}})
            except ParameterError as exc:
                out.append(StabilityResult(f"{group}.{name}", factor, None, None, [], None,
                                           f"not admissible: {exc}"))
                continue
            out.append(_one(varied, f"{group}.{name}", factor))
    return out


def _one(params: PatientParams, label: str, factor: float) -> StabilityResult:
    try:
        y, ev = eigenvalues(dataclasses.replace(params))
    except (ParameterError, ValueError, ZeroDivisionError) as exc:
        return StabilityResult(label, factor, None, None, [], None, f"no equilibrium: {exc}")
    stable = bool(np.all(ev.real < 0.0))
    return StabilityResult(label, factor, float(y[st.PEL]), float(y[st.VCOL]),
                           [complex(e) for e in ev], stable)
