"""Breath-to-breath loop: integrate, measure each breath, then update the patient.

Compiled so that neither the batch CLI nor the node has Python in the inner
loop, and shared by both (:func:`advance` is the only way time moves forward),
so a node run and a batch run of one scenario execute the same code.

Per breath (Computational procedures): integrate Eq (4) over [0, T] from the
previous end state; take EI/EE at the instants of maximum/minimum total volume;
compute the Table 4 metrics; check failure (volume loss = 1 - F_rec|EI >= 0.9);
fire the CPAP trigger; shift c_F, d_F, gamma (volume_loss.py); choose the next
period (constant, or f = V_E / mean of the last 60 V_T); schedule the apnea.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import units
from .constitutive import chest_wall_pressure, recruited_fraction
from .equations import N_OUT, lung_volume, outputs
from .integrator import OK, integrate
from .state import PEL, Record, reset_extremes
from .volume_loss import driving_pressure, shifted_recruitment

#: Tolerance of time comparisons (s): far above double spacing at any run length.
TIME_EPS_S = 1e-9
#: Bounds of the variable-f breath period (s): 6-300 breaths/min.
PERIOD_MIN_S = 0.2
PERIOD_MAX_S = 10.0
#: Columns of a sample row before the outputs: time (s), breath index.
SAMPLE_LEAD = 2

# ---- per-breath metrics (order = BreathMetrics.msg fields after the header) ----
METRIC_NAMES = (
    "breath_index", "start_time_s", "duration_s", "rate_br_min", "apnea",
    "tidal_volume_ml", "eelv_ml", "eilv_ml", "pip_cmh2o", "f_rec_ei",
    "c_l_ml_cmh2o", "c_w_ml_cmh2o", "c_rs_ml_cmh2o", "r_rs_min_cmh2o_s_l",
    "r_rs_max_cmh2o_s_l", "minute_ventilation_ml_min", "c_f_cmh2o", "d_f_cmh2o",
    "gamma", "volume_loss_fraction", "p_ao_cmh2o", "larynx_resistance_cmh2o_s_l",
    "failed",
)
(
    M_INDEX, M_START, M_DURATION, M_RATE, M_APNEA, M_VT, M_EELV, M_EILV, M_PIP, M_FREC_EI,
    M_CL, M_CW, M_CRS, M_RMIN, M_RMAX, M_VE, M_CF, M_DF, M_GAMMA, M_LOSS, M_PAO,
    M_LARYNX, M_FAILED,
) = range(23)
N_MET = 23


@njit(cache=True)
def _ratio(num: float, den: float) -> float:
    return num / den if abs(den) > 1e-12 else np.nan


@njit(cache=True)
def breath_metrics(c: Record, s: Record, out: np.ndarray) -> None:
    """Table 4 metrics of the breath just integrated (EI = max V, EE = min V)."""
    period = s.period_s
    p_el_ei = s.y_ei[PEL]
    p_el_ee = s.y_ee[PEL]
    va_ei = lung_volume(p_el_ei, c, s)
    va_ee = lung_volume(p_el_ee, c, s)
    v_ei = s.v_ei_ml
    v_ee = s.v_ee_ml
    pcw_ei = chest_wall_pressure(v_ei, c.a_w_ml, c.b_w_ml, c.c_w_cmh2o, c.d_w_cmh2o)
    pcw_ee = chest_wall_pressure(v_ee, c.a_w_ml, c.b_w_ml, c.c_w_cmh2o, c.d_w_cmh2o)
    c_l = _ratio(va_ei - va_ee, p_el_ei - p_el_ee)
    c_w = _ratio(v_ei - v_ee, pcw_ei - pcw_ee)
    out[M_INDEX] = s.breath
    out[M_START] = s.t0_s
    out[M_DURATION] = period
    out[M_RATE] = 60.0 / period
    out[M_APNEA] = s.in_apnea
    # Tidal volume of the alveolar compartment (numerator of the C_L formula);
    # docs/model.md "Tidal volume": matches Table 4's V_T within 2%, V(EI) - V(EE)
    # including the collapsible airway is 4-7.5% larger.
    out[M_VT] = va_ei - va_ee
    out[M_EELV] = v_ee
    out[M_EILV] = v_ei
    out[M_PIP] = p_el_ei
    out[M_FREC_EI] = recruited_fraction(p_el_ei, s.alpha, s.gamma, s.c_f_cmh2o, s.d_f_cmh2o)
    out[M_CL] = c_l
    out[M_CW] = c_w
    out[M_CRS] = 1.0 / (1.0 / c_l + 1.0 / c_w)
    out[M_RMIN] = s.r_rs_min_cmh2o_s_l
    out[M_RMAX] = s.r_rs_max_cmh2o_s_l
    out[M_VE] = out[M_VT] * 60.0 / period
    out[M_CF] = s.c_f_cmh2o
    out[M_DF] = s.d_f_cmh2o
    out[M_GAMMA] = s.gamma
    out[M_LOSS] = 1.0 - out[M_FREC_EI]
    out[M_PAO] = s.p_ao_cmh2o
    out[M_LARYNX] = s.r_u_m_e_cmh2o_s_ml * units.PER_ML_TO_PER_L
    out[M_FAILED] = 0.0


@njit(cache=True)
def recruitment_alpha(beta: float, gamma: float, c_f: float, d_f: float) -> float:
    """alpha of Eq (12)."""
    e = math.exp(c_f / d_f)
    return ((1.0 + e) * beta - gamma) / e


@njit(cache=True)
def next_period(c: Record, s: Record, vt_buf: np.ndarray, vt: float) -> float:
    """Period of the next breath: constant, or f = V_E/mean(last V_T) (variable f)."""
    if not c.rate_variable:
        return c.period_s
    window = vt_buf.shape[0]
    if not s.in_apnea:
        vt_buf[s.vt_head] = vt
        s.vt_head = (s.vt_head + 1) % window
        s.vt_count = min(s.vt_count + 1, window)
    count = s.vt_count
    if count == 0:
        return c.period_s
    mean_vt = 0.0
    for i in range(count):
        mean_vt += vt_buf[i]
    mean_vt /= count
    period = 60.0 * mean_vt / c.target_minute_ventilation_ml_min
    return min(max(period, PERIOD_MIN_S), PERIOD_MAX_S)


@njit(cache=True)
def finish_breath(c: Record, s: Record, vt_buf: np.ndarray, out: np.ndarray) -> None:
    """Close the current breath: metrics into ``out``, then update the patient."""
    apnea = s.in_apnea
    breath_metrics(c, s, out)
    t_end = s.t0_s + s.period_s
    f_rec_ei = out[M_FREC_EI]
    # The apnea is not a breath: the breath-to-breath mechanisms (failure
    # check, CPAP trigger, volume-loss update) skip it (docs/model.md, "Apnea").
    if not apnea and not s.failed and out[M_LOSS] >= c.failure_volume_loss:
        s.failed = True
        s.failure_time_s = t_end
    out[M_FAILED] = s.failed
    if (not apnea and c.cpap_trigger_f_rec > 0.0 and not s.cpap_on
            and f_rec_ei < c.cpap_trigger_f_rec):
        s.cpap_on = True
        s.p_ao_cmh2o = c.cpap_trigger_pressure_cmh2o
    if c.volume_loss and not apnea:
        p_drive = driving_pressure(c.loss_drive, s.y_ei[PEL], s.y_ee[PEL])
        f_drive = recruited_fraction(p_drive, s.alpha, s.gamma, s.c_f_cmh2o, s.d_f_cmh2o)
        c_f, d_f, gamma = shifted_recruitment(
            s.c_f_cmh2o, s.d_f_cmh2o, s.gamma, f_drive, f_rec_ei, s.prev_f_rec_ei, out[M_PIP],
            c.loss_rule, c.brown_volume_ratio, c.gain, c.permanent_closure_fraction,
            c.gamma_update, c.open_fraction, c.d_f_rate, c.gamma0,
        )
        s.c_f_cmh2o, s.d_f_cmh2o, s.gamma = c_f, d_f, gamma
        s.prev_f_rec_ei = f_rec_ei
        if c.alpha_from_beta:  # F_rec(0) = beta (Eq 12); else alpha constant
            s.alpha = recruitment_alpha(c.beta, gamma, c_f, d_f)
    new_period = next_period(c, s, vt_buf, out[M_VT])
    s.t0_s = t_end
    s.tau_s = 0.0
    s.breath += 1
    s.in_apnea = False
    s.a_mus_cmh2o = c.a_mus_cmh2o
    if s.apnea_request_s > 0.0:  # requested mid-run; the scheduled one waits a breath
        s.in_apnea = True
        s.a_mus_cmh2o = 0.0
        new_period = s.apnea_request_s
        s.apnea_request_s = 0.0
    elif c.apnea and not s.apnea_done and t_end >= c.apnea_start_s - TIME_EPS_S:
        s.in_apnea = True
        s.apnea_done = True
        s.a_mus_cmh2o = 0.0
        new_period = c.apnea_duration_s
    s.period_s = new_period
    reset_extremes(s)


@njit(cache=True, nogil=True)  # releases the GIL: the node's executor thread keeps running
def advance(t_target: float, constants: np.ndarray, state: np.ndarray, vt_buf: np.ndarray,
            sample_period: float, samples: np.ndarray, metrics: np.ndarray,
            stop_on_failure: bool) -> tuple[int, int]:
    """Integrate up to simulated time ``t_target`` (s), breath by breath.

    ``constants`` and ``state`` are the records of :mod:`.state` (shape (1,),
    ``state`` updated in place); ``vt_buf`` the last V_T of variable f.
    Samples at multiples of ``sample_period`` (0 = none) go into ``samples``
    rows as [t, breath_index, outputs...] (:data:`SAMPLE_LEAD` + N_OUT
    columns); completed breaths into ``metrics`` rows. Stops early when either
    buffer is full, on failure if asked, or on solver trouble
    (``state.status`` != OK). Returns (n_samples, n_breaths).
    """
    c = constants[0]
    s = state[0]
    y = s.y
    n_s = 0
    n_b = 0
    o = np.empty(N_OUT)
    sampling = sample_period > 0.0
    while True:
        # Compare times within the breath (tau), never absolute times: at
        # t ~ 1e5 s the spacing of doubles (1.5e-11 s) exceeds any fixed
        # 1e-12 tolerance and (T0 + P) - T0 != P.
        tau_target = t_target - s.t0_s
        if s.tau_s >= tau_target - TIME_EPS_S:
            break
        if stop_on_failure and s.failed:
            break
        if n_b >= metrics.shape[0]:
            break
        tau_stop = min(tau_target, s.period_s)
        hit_sample = False
        if sampling:
            if n_s >= samples.shape[0]:
                break
            t_now = s.t0_s + s.tau_s
            if s.next_sample_s < t_now - TIME_EPS_S:
                s.next_sample_s = math.ceil(t_now / sample_period - 1e-6) * sample_period
            tau_sample = s.next_sample_s - s.t0_s
            if tau_sample <= tau_stop + TIME_EPS_S:
                tau_stop = max(min(tau_sample, tau_stop), s.tau_s)
                hit_sample = True
        if tau_stop > s.tau_s:
            status = integrate(s.tau_s, tau_stop, y, c, s)
            if status != OK:
                s.status = status
                s.h_s = 0.0
                break
            s.tau_s = tau_stop
        if hit_sample:
            outputs(s.tau_s, y, c, s, o)
            samples[n_s, 0] = s.next_sample_s
            samples[n_s, 1] = s.breath
            for i in range(N_OUT):
                samples[n_s, SAMPLE_LEAD + i] = o[i]
            n_s += 1
            # Next multiple of the period, by index (no accumulated rounding).
            s.next_sample_s = (round(s.next_sample_s / sample_period) + 1.0) * sample_period
        if s.tau_s >= s.period_s - TIME_EPS_S:
            if s.breath_steps == 0:
                reset_extremes(s)
            finish_breath(c, s, vt_buf, metrics[n_b])
            n_b += 1
    return n_s, n_b
