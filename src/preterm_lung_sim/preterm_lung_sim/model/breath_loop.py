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
from .equations import (
    ALPHA,
    AMUS,
    AW,
    BETA,
    BW,
    CF,
    CW,
    DF,
    DW,
    GAMMA,
    N_STATE,
    PAO,
    PERIOD,
    RUM_E,
    lung_volume,
    outputs,
)
from .integrator import (
    ACC_COUNT,
    ACC_R_MAX,
    ACC_R_MIN,
    ACC_V_MAX,
    ACC_V_MIN,
    ACC_Y_MAX,
    ACC_Y_MIN,
    OK,
    ST_H,
    integrate,
    reset_accumulator,
)
from .volume_loss import driving_pressure, shifted_recruitment

#: Tolerance of time comparisons (s): far above double spacing at any run length.
TIME_EPS_S = 1e-9

# ---- scenario constants ----
(
    SC_RATE_VARIABLE, SC_VE_TARGET, SC_WINDOW, SC_APNEA, SC_APNEA_START, SC_APNEA_DUR,
    SC_CPAP_TRIGGER, SC_CPAP_P, SC_LOSS_ON, SC_LOSS_RULE, SC_BROWN_RATIO, SC_GAIN,
    SC_PERMANENT, SC_FAIL_LOSS, SC_AMUS, SC_PERIOD0, SC_RTOL, SC_ATOL, SC_HMAX,
    SC_PERIOD_MIN, SC_PERIOD_MAX, SC_LOSS_DRIVE, SC_CLOSURE_BASIS, SC_OPEN_NORM, SC_DF_RATE,
    SC_GAMMA0, SC_ALPHA_FROM_BETA,
) = range(27)
N_SC = 27

# ---- loop state ----
(
    LS_T0, LS_TAU, LS_BREATH, LS_IN_APNEA, LS_APNEA_DONE, LS_CPAP_ON, LS_FAILED,
    LS_FAIL_TIME, LS_VT_COUNT, LS_VT_HEAD, LS_NEXT_SAMPLE, LS_STATUS, LS_PREV_FREC,
    LS_APNEA_REQUEST,
) = range(14)
N_LS = 14
# LS_APNEA_REQUEST: duration (s) of an apnea requested mid-run (Patient.start_apnea),
# started at the next breath boundary; 0 = none pending.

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
def breath_metrics(p: np.ndarray, ls: np.ndarray, acc: np.ndarray, period: float,
                   out: np.ndarray) -> None:
    """Table 4 metrics of the breath in ``acc`` (EI = max V, EE = min V)."""
    y_ei = acc[ACC_Y_MAX:ACC_Y_MAX + N_STATE]
    y_ee = acc[ACC_Y_MIN:ACC_Y_MIN + N_STATE]
    va_ei = lung_volume(y_ei[2], p)
    va_ee = lung_volume(y_ee[2], p)
    v_ei = acc[ACC_V_MAX]
    v_ee = acc[ACC_V_MIN]
    pcw_ei = chest_wall_pressure(v_ei, p[AW], p[BW], p[CW], p[DW])
    pcw_ee = chest_wall_pressure(v_ee, p[AW], p[BW], p[CW], p[DW])
    c_l = _ratio(va_ei - va_ee, y_ei[2] - y_ee[2])
    c_w = _ratio(v_ei - v_ee, pcw_ei - pcw_ee)
    out[M_INDEX] = ls[LS_BREATH]
    out[M_START] = ls[LS_T0]
    out[M_DURATION] = period
    out[M_RATE] = 60.0 / period
    out[M_APNEA] = ls[LS_IN_APNEA]
    # Tidal volume of the alveolar compartment (numerator of the C_L formula);
    # docs/model.md "Tidal volume": matches Table 4's V_T within 2%, V(EI) - V(EE)
    # including the collapsible airway is 4-7.5% larger.
    out[M_VT] = va_ei - va_ee
    out[M_EELV] = v_ee
    out[M_EILV] = v_ei
    out[M_PIP] = y_ei[2]
    out[M_FREC_EI] = recruited_fraction(y_ei[2], p[ALPHA], p[GAMMA], p[CF], p[DF])
    out[M_CL] = c_l
    out[M_CW] = c_w
    out[M_CRS] = 1.0 / (1.0 / c_l + 1.0 / c_w)
    out[M_RMIN] = acc[ACC_R_MIN]
    out[M_RMAX] = acc[ACC_R_MAX]
    out[M_VE] = out[M_VT] * 60.0 / period
    out[M_CF] = p[CF]
    out[M_DF] = p[DF]
    out[M_GAMMA] = p[GAMMA]
    out[M_LOSS] = 1.0 - out[M_FREC_EI]
    out[M_PAO] = p[PAO]
    out[M_LARYNX] = p[RUM_E] * units.PER_ML_TO_PER_L
    out[M_FAILED] = 0.0


@njit(cache=True)
def recruitment_alpha(beta: float, gamma: float, c_f: float, d_f: float) -> float:
    """alpha of Eq (12)."""
    e = math.exp(c_f / d_f)
    return ((1.0 + e) * beta - gamma) / e


@njit(cache=True)
def next_period(sc: np.ndarray, ls: np.ndarray, vt_buf: np.ndarray, vt: float,
                apnea: bool) -> float:
    """Period of the next breath: constant, or f = V_E/mean(last V_T) (variable f)."""
    if sc[SC_RATE_VARIABLE] == 0.0:
        return sc[SC_PERIOD0]
    window = vt_buf.shape[0]
    if not apnea:
        vt_buf[int(ls[LS_VT_HEAD])] = vt
        ls[LS_VT_HEAD] = (ls[LS_VT_HEAD] + 1.0) % window
        ls[LS_VT_COUNT] = min(ls[LS_VT_COUNT] + 1.0, window)
    count = int(ls[LS_VT_COUNT])
    if count == 0:
        return sc[SC_PERIOD0]
    mean_vt = 0.0
    for i in range(count):
        mean_vt += vt_buf[i]
    mean_vt /= count
    period = 60.0 * mean_vt / sc[SC_VE_TARGET]
    return min(max(period, sc[SC_PERIOD_MIN]), sc[SC_PERIOD_MAX])


@njit(cache=True)
def finish_breath(p: np.ndarray, sc: np.ndarray, ls: np.ndarray, acc: np.ndarray,
                  vt_buf: np.ndarray, out: np.ndarray) -> None:
    """Close the current breath: metrics into ``out``, then update the patient."""
    period = p[PERIOD]
    apnea = ls[LS_IN_APNEA] != 0.0
    breath_metrics(p, ls, acc, period, out)
    t_end = ls[LS_T0] + period
    f_rec_ei = out[M_FREC_EI]
    # The apnea is not a breath: the breath-to-breath mechanisms (failure
    # check, CPAP trigger, volume-loss update) skip it (docs/model.md, "Apnea").
    if not apnea and ls[LS_FAILED] == 0.0 and out[M_LOSS] >= sc[SC_FAIL_LOSS]:
        ls[LS_FAILED] = 1.0
        ls[LS_FAIL_TIME] = t_end
    out[M_FAILED] = ls[LS_FAILED]
    if (not apnea and sc[SC_CPAP_TRIGGER] > 0.0 and ls[LS_CPAP_ON] == 0.0
            and f_rec_ei < sc[SC_CPAP_TRIGGER]):
        ls[LS_CPAP_ON] = 1.0
        p[PAO] = sc[SC_CPAP_P]
    if sc[SC_LOSS_ON] != 0.0 and not apnea:
        p_drive = driving_pressure(int(sc[SC_LOSS_DRIVE]), acc[ACC_Y_MAX + 2], acc[ACC_Y_MIN + 2])
        f_drive = recruited_fraction(p_drive, p[ALPHA], p[GAMMA], p[CF], p[DF])
        c_f, d_f, gamma = shifted_recruitment(
            p[CF], p[DF], p[GAMMA], f_drive, f_rec_ei, ls[LS_PREV_FREC], out[M_PIP],
            int(sc[SC_LOSS_RULE]), sc[SC_BROWN_RATIO], sc[SC_GAIN], sc[SC_PERMANENT],
            int(sc[SC_CLOSURE_BASIS]), int(sc[SC_OPEN_NORM]), sc[SC_DF_RATE], sc[SC_GAMMA0],
        )
        p[CF], p[DF], p[GAMMA] = c_f, d_f, gamma
        ls[LS_PREV_FREC] = f_rec_ei
        if sc[SC_ALPHA_FROM_BETA] != 0.0:  # F_rec(0) = beta (Eq 12); else alpha constant
            p[ALPHA] = recruitment_alpha(p[BETA], gamma, c_f, d_f)
    new_period = next_period(sc, ls, vt_buf, out[M_VT], apnea)
    ls[LS_T0] = t_end
    ls[LS_TAU] = 0.0
    ls[LS_BREATH] += 1.0
    ls[LS_IN_APNEA] = 0.0
    p[AMUS] = sc[SC_AMUS]
    if ls[LS_APNEA_REQUEST] > 0.0:  # requested mid-run; the scheduled one waits a breath
        ls[LS_IN_APNEA] = 1.0
        p[AMUS] = 0.0
        new_period = ls[LS_APNEA_REQUEST]
        ls[LS_APNEA_REQUEST] = 0.0
    elif sc[SC_APNEA] != 0.0 and ls[LS_APNEA_DONE] == 0.0 and t_end >= sc[SC_APNEA_START] - 1e-9:
        ls[LS_IN_APNEA] = 1.0
        ls[LS_APNEA_DONE] = 1.0
        p[AMUS] = 0.0
        new_period = sc[SC_APNEA_DUR]
    p[PERIOD] = new_period
    reset_accumulator(acc)


@njit(cache=True, nogil=True)  # releases the GIL: the node's executor thread keeps running
def advance(t_target: float, y: np.ndarray, p: np.ndarray, sc: np.ndarray,
            ls: np.ndarray, acc: np.ndarray, vt_buf: np.ndarray, stats: np.ndarray,
            sample_period: float, samples: np.ndarray, metrics: np.ndarray,
            stop_on_failure: bool) -> tuple[int, int]:
    """Integrate up to simulated time ``t_target`` (s), breath by breath.

    Samples at multiples of ``sample_period`` (0 = none) go into ``samples``
    rows as [t, breath_index, outputs...]; completed breaths into ``metrics``
    rows. Stops early when either buffer is full, on failure if asked, or on
    solver trouble (``ls[LS_STATUS]`` != 0). Returns (n_samples, n_breaths).
    """
    n_s = 0
    n_b = 0
    o = np.empty(samples.shape[1] - 2 if samples.shape[1] > 2 else 18)
    sampling = sample_period > 0.0
    while True:
        # Compare times within the breath (tau), never absolute times: at
        # t ~ 1e5 s the spacing of doubles (1.5e-11 s) exceeds any fixed
        # 1e-12 tolerance and (T0 + P) - T0 != P.
        tau_target = t_target - ls[LS_T0]
        if ls[LS_TAU] >= tau_target - TIME_EPS_S:
            break
        if stop_on_failure and ls[LS_FAILED] != 0.0:
            break
        if n_b >= metrics.shape[0]:
            break
        tau_stop = min(tau_target, p[PERIOD])
        hit_sample = False
        if sampling:
            if n_s >= samples.shape[0]:
                break
            t_now = ls[LS_T0] + ls[LS_TAU]
            if ls[LS_NEXT_SAMPLE] < t_now - TIME_EPS_S:
                ls[LS_NEXT_SAMPLE] = math.ceil(t_now / sample_period - 1e-6) * sample_period
            tau_sample = ls[LS_NEXT_SAMPLE] - ls[LS_T0]
            if tau_sample <= tau_stop + TIME_EPS_S:
                tau_stop = max(min(tau_sample, tau_stop), ls[LS_TAU])
                hit_sample = True
        if tau_stop > ls[LS_TAU]:
            status = integrate(ls[LS_TAU], tau_stop, y, p, sc[SC_RTOL], sc[SC_ATOL],
                               sc[SC_HMAX], stats, acc)
            if status != OK:
                ls[LS_STATUS] = status
                stats[ST_H] = 0.0
                break
            ls[LS_TAU] = tau_stop
        if hit_sample:
            outputs(ls[LS_TAU], y, p, o)
            samples[n_s, 0] = ls[LS_NEXT_SAMPLE]
            samples[n_s, 1] = ls[LS_BREATH]
            for i in range(o.shape[0]):
                samples[n_s, 2 + i] = o[i]
            n_s += 1
            # Next multiple of the period, by index (no accumulated rounding).
            ls[LS_NEXT_SAMPLE] = (round(ls[LS_NEXT_SAMPLE] / sample_period) + 1.0) * sample_period
        if ls[LS_TAU] >= p[PERIOD] - TIME_EPS_S:
            if acc[ACC_COUNT] == 0.0:
                reset_accumulator(acc)
            finish_breath(p, sc, ls, acc, vt_buf, metrics[n_b])
            n_b += 1
    return n_s, n_b
