"""The breath loop's named state: the constants of one infant, and what changes.

Two numpy structured records, each in an array of shape (1,) so the compiled
loop reads and writes them in place (``c = constants[0]`` inside ``njit``
code is a reference into the array; numba compiles field access to a load at
a fixed offset, as fast as the flat vectors they replace):

* :data:`CONSTANTS` -- one infant, built from
  :class:`~preterm_lung_sim.model.params.PatientParams` by :func:`constants`
  (the one place units are converted, :mod:`units`). Nothing in the loop
  writes it; :meth:`Patient.update_parameters` rebuilds it from new
  parameters.
* :data:`STATE` -- everything that changes as the patient breathes: the
  recruitment curve the volume loss shifts (c_F, d_F, gamma, alpha), the
  breath's A_mus and period, the commands in force (P_ao, the expiratory
  larynx R_u,m and its K_u), the ODE state ``y``, the loop's clock, counters
  and flags, the variable-f window head, the current breath's extremes (EI/EE)
  and the integrator's step memory. :func:`initial` builds it at t = 0;
  a mid-run parameter change keeps it whole.

The last V_T values of variable f (``breathing.rate_window_breaths`` of them)
are a separate float64 array: its length is a parameter, and a record's
layout (hence numba's compiled code) must not depend on one.
Field names carry internal units (ml, s, cmH2O; resistances per ml).
"""

from __future__ import annotations

from typing import Any, TypeAlias

import numpy as np
from numba import njit

from . import units
from .params import PatientParams
from .static_curves import resting_point
from .volume_loss import DRIVES, GAMMA_UPDATES, OPEN_FRACTIONS, RULES

#: A record of :data:`CONSTANTS` or :data:`STATE` (``array[0]``: numpy's structured
#: scalar, a view into the array; in numba a reference). Any: numpy's stubs type
#: field attributes loosely.
Record: TypeAlias = Any

# ---- slots of the ODE state y = [V_dot, V_c, P_el, P_ve] (ml/s, ml, cmH2O, cmH2O) ----
FLOW, VCOL, PEL, PVE = 0, 1, 2, 3
N_STATE = 4

#: The constants of one infant (internal units).
CONSTANTS = np.dtype([
    # volumes and the alveolar curve, Eqs (10)-(12)
    ("tlc_ml", "f8"), ("rv_ml", "f8"), ("vc_ml", "f8"), ("k_per_cmh2o", "f8"), ("beta", "f8"),
    # chest wall, Eq (9) (a_w = RV)
    ("a_w_ml", "f8"), ("b_w_ml", "f8"), ("c_w_cmh2o", "f8"), ("d_w_cmh2o", "f8"),
    # collapsible airway, Eqs (6), (8)
    ("v_c_max_ml", "f8"), ("c_c_cmh2o", "f8"), ("d_c_cmh2o", "f8"), ("k_c_cmh2o_s_ml", "f8"),
    # small airways, Eq (7)
    ("r_s_m_cmh2o_s_ml", "f8"), ("r_s_d_cmh2o_s_ml", "f8"), ("k_s", "f8"),
    # upper airway, Eq (5): inertance and the inspiratory Rohrer coefficients
    ("i_u_cmh2o_s2_ml", "f8"), ("r_u_m_cmh2o_s_ml", "f8"), ("k_u_cmh2o_s2_ml2", "f8"),
    # viscoelastic tissue
    ("c_ve_ml_cmh2o", "f8"), ("r_ve_cmh2o_s_ml", "f8"),
    # breathing pattern (Computational procedures): nominal A_mus and period
    ("a_mus_cmh2o", "f8"), ("period_s", "f8"), ("rate_variable", "?"),
    ("target_minute_ventilation_ml_min", "f8"),
    ("apnea", "?"), ("apnea_start_s", "f8"), ("apnea_duration_s", "f8"),
    # CPAP trigger
    ("cpap_trigger_f_rec", "f8"), ("cpap_trigger_pressure_cmh2o", "f8"),
    # progressive volume loss (volume_loss.py; enums are its RULES, DRIVES, ... codes)
    ("volume_loss", "?"), ("loss_rule", "i8"), ("loss_drive", "i8"), ("open_fraction", "i8"),
    ("gamma_update", "i8"), ("brown_volume_ratio", "f8"), ("gain", "f8"),
    ("permanent_closure_fraction", "f8"), ("d_f_rate", "f8"), ("gamma0", "f8"),
    ("alpha_from_beta", "?"), ("failure_volume_loss", "f8"),
    # integrator
    ("rtol", "f8"), ("atol", "f8"), ("max_step_s", "f8"),
], align=True)

#: What changes every breath (or every step).
STATE = np.dtype([
    # the mechanics in force: recruitment curve (volume loss), this breath's muscle
    # pressure and period, the commands (P_ao, expiratory R_u,m and K_u)
    ("c_f_cmh2o", "f8"), ("d_f_cmh2o", "f8"), ("gamma", "f8"), ("alpha", "f8"),
    ("a_mus_cmh2o", "f8"), ("period_s", "f8"), ("p_ao_cmh2o", "f8"),
    ("r_u_m_e_cmh2o_s_ml", "f8"), ("k_u_e_cmh2o_s2_ml2", "f8"),
    # the ODE state [V_dot, V_c, P_el, P_ve]
    ("y", "f8", (N_STATE,)),
    # the loop: start of the breath, time within it, counters, flags
    ("t0_s", "f8"), ("tau_s", "f8"), ("breath", "i8"), ("in_apnea", "?"), ("apnea_done", "?"),
    ("cpap_on", "?"), ("failed", "?"), ("failure_time_s", "f8"), ("vt_count", "i8"),
    ("vt_head", "i8"), ("next_sample_s", "f8"), ("status", "i8"), ("prev_f_rec_ei", "f8"),
    # duration (s) of an apnea requested mid-run (Patient.start_apnea), started at the
    # next breath boundary; 0 = none pending
    ("apnea_request_s", "f8"),
    # this breath's extremes: state at maximum (EI) and minimum (EE) total volume, R_rs range
    ("y_ei", "f8", (N_STATE,)), ("tau_ei_s", "f8"), ("v_ei_ml", "f8"),
    ("y_ee", "f8", (N_STATE,)), ("tau_ee_s", "f8"), ("v_ee_ml", "f8"),
    ("r_rs_min_cmh2o_s_l", "f8"), ("r_rs_max_cmh2o_s_l", "f8"), ("breath_steps", "i8"),
    # integrator: step size carried between calls, statistics
    ("h_s", "f8"), ("steps_accepted", "i8"), ("steps_rejected", "i8"),
    ("rhs_evaluations", "i8"),
], align=True)


def constants(p: PatientParams) -> np.ndarray:
    """The constants of one infant in internal units, shape (1,)."""
    out = np.zeros(1, CONSTANTS)
    c = out[0]
    c["tlc_ml"], c["rv_ml"], c["vc_ml"] = p.volumes.tlc_ml, p.volumes.rv_ml, p.vc_ml
    c["k_per_cmh2o"], c["beta"] = p.lung.k_per_cmh2o, p.lung.beta
    c["a_w_ml"], c["b_w_ml"] = p.a_w_ml, p.b_w_ml
    c["c_w_cmh2o"], c["d_w_cmh2o"] = p.chest_wall.c_w_cmh2o, p.chest_wall.d_w_cmh2o
    ca = p.collapsible_airway
    c["v_c_max_ml"], c["c_c_cmh2o"], c["d_c_cmh2o"] = ca.v_c_max_ml, ca.c_c_cmh2o, ca.d_c_cmh2o
    c["k_c_cmh2o_s_ml"] = ca.k_c_cmh2o_s_l * units.PER_L_TO_PER_ML
    sa = p.small_airways
    c["r_s_m_cmh2o_s_ml"] = sa.r_s_m_cmh2o_s_l * units.PER_L_TO_PER_ML
    c["r_s_d_cmh2o_s_ml"] = sa.r_s_d_cmh2o_s_l * units.PER_L_TO_PER_ML
    c["k_s"] = sa.k_s
    ua = p.upper_airway
    c["i_u_cmh2o_s2_ml"] = ua.i_u_cmh2o_s2_l * units.PER_L_TO_PER_ML
    c["r_u_m_cmh2o_s_ml"] = ua.r_u_m_cmh2o_s_l * units.PER_L_TO_PER_ML
    c["k_u_cmh2o_s2_ml2"] = ua.k_u_cmh2o_s2_l2 * units.PER_L2_TO_PER_ML2
    c["c_ve_ml_cmh2o"] = p.viscoelastic.c_ve_l_cmh2o * units.L_TO_ML
    c["r_ve_cmh2o_s_ml"] = p.viscoelastic.r_ve_cmh2o_s_l * units.PER_L_TO_PER_ML
    b, iv, vl, so = p.breathing, p.interventions, p.volume_loss, p.solver
    c["a_mus_cmh2o"], c["period_s"] = b.a_mus_cmh2o, 60.0 / b.rate_br_min
    c["rate_variable"] = b.rate_mode == "variable"
    c["target_minute_ventilation_ml_min"] = b.target_minute_ventilation_ml_min
    c["apnea"], c["apnea_start_s"], c["apnea_duration_s"] = (
        b.apnea, b.apnea_start_s, b.apnea_duration_s)
    c["cpap_trigger_f_rec"], c["cpap_trigger_pressure_cmh2o"] = (
        iv.cpap_trigger_f_rec, iv.cpap_trigger_pressure_cmh2o)
    c["volume_loss"] = vl.enabled
    c["loss_rule"], c["loss_drive"] = RULES[vl.rule], DRIVES[vl.drive]
    c["open_fraction"], c["gamma_update"] = (
        OPEN_FRACTIONS[vl.open_fraction], GAMMA_UPDATES[vl.gamma_update])
    c["brown_volume_ratio"], c["gain"] = vl.brown_volume_ratio, vl.gain
    c["permanent_closure_fraction"], c["d_f_rate"] = vl.permanent_closure_fraction, vl.d_f_rate
    c["gamma0"], c["alpha_from_beta"] = p.lung.gamma, p.lung.alpha_from_beta
    c["failure_volume_loss"] = vl.failure_volume_loss
    c["rtol"], c["atol"], c["max_step_s"] = so.rtol, so.atol, so.max_step_s
    return out


def initial_y(p: PatientParams) -> np.ndarray:
    """Table 6: V_dot(0), V_c(0), P_el(0) = P_el at FRC, P_ve(0)."""
    p_el0 = resting_point(p).p_el_cmh2o if p.initial.p_el_from_frc else p.initial.p_el_cmh2o
    return np.array([p.initial.flow_ml_s, p.initial.v_c_ml, p_el0, p.initial.p_ve_cmh2o])


def initial(p: PatientParams, c: np.ndarray) -> np.ndarray:
    """The state at t = 0 (nominal recruitment curve, no breath yet), shape (1,).

    ``c`` is :func:`constants` of ``p`` (the larynx command scales its K_u).
    """
    out = np.zeros(1, STATE)
    s = out[0]
    s["c_f_cmh2o"], s["d_f_cmh2o"] = p.lung.c_f_cmh2o, p.lung.d_f_cmh2o
    s["gamma"], s["alpha"] = p.lung.gamma, p.alpha
    s["a_mus_cmh2o"], s["period_s"] = c[0]["a_mus_cmh2o"], c[0]["period_s"]
    s["p_ao_cmh2o"] = p.interventions.p_ao_cmh2o
    set_larynx(c[0], s, p.upper_airway.expiratory_r_u_m_cmh2o_s_l)
    s["y"] = initial_y(p)
    s["prev_f_rec_ei"] = -1.0  # no previous breath
    reset_extremes(s)
    return out


def set_larynx(c: Record, s: Record, expiratory_r_u_m_cmh2o_s_l: float) -> None:
    """Expiratory R_u,m (cmH2O s/L); K_u during expiration scales by the same factor.

    Table 3: braking is R_u,m 20 -> 200 together with K_u 60 -> 600.
    """
    factor = expiratory_r_u_m_cmh2o_s_l * units.PER_L_TO_PER_ML / c["r_u_m_cmh2o_s_ml"]
    s["r_u_m_e_cmh2o_s_ml"] = c["r_u_m_cmh2o_s_ml"] * factor
    s["k_u_e_cmh2o_s2_ml2"] = c["k_u_cmh2o_s2_ml2"] * factor


@njit(cache=True)
def reset_extremes(s: Record) -> None:
    """Forget the extremes of the previous breath (EI/EE not yet seen)."""
    s.v_ei_ml = -1e300
    s.v_ee_ml = 1e300
    s.r_rs_min_cmh2o_s_l = 1e300
    s.r_rs_max_cmh2o_s_l = -1e300
    s.breath_steps = 0
