"""Stiff integrator: Rodas4 (Hairer & Wanner) with the analytic Jacobian, compiled.

The system is stiff (fastest time constant ~1 ms against a 1 s breath), so an
L-stable, stiffly accurate Rosenbrock method with an embedded error estimate
and adaptive steps is used; each step costs one 4x4 LU and five right-hand
sides. Coefficients: RODAS4 in the KPP formulation (Sandu et al. 1997), i.e.
stage k_i solves (I/(h g) - J) k_i = f(y + sum a_ij k_j) + sum (c_ij/h) k_j
+ h gamma_i df/dt.

While stepping, the breath's extremes in the state record (``y_ei``, ``v_ei_ml``,
``y_ee`` ..., :mod:`.state`) record the instants of maximum
and minimum total volume V = V_A + V_c (end-inspiration and end-expiration):
V has an extremum where the airway-opening flow V_dot (a state) crosses zero,
and the crossing is located on the step's cubic Hermite interpolant, so EI/EE
values are 4th-order accurate rather than quantised to step points.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from . import units
from .equations import jacobian_at, lung_volume, rhs_at, upper_airway_terms
from .state import FLOW, N_STATE, PEL, VCOL, Record

# ---- RODAS4 coefficients (KPP Rosenbrock, method RODAS-4) ----
_S = 6
_ALPHA = np.array([0.0, 0.386, 0.210, 0.630, 1.0, 1.0])
_GAMMA = np.array([0.25, -0.1043, 0.1035, -0.3620000000000023e-01, 0.0, 0.0])
_A = np.array([
    0.1544e01, 0.9466785280815826, 0.2557011698983284, 0.3314825187068521e01,
    0.2896124015972201e01, 0.9986419139977817, 0.1221224509226641e01,
    0.6019134481288629e01, 0.1253708332932087e02, -0.6878860361058950,
    0.1221224509226641e01, 0.6019134481288629e01, 0.1253708332932087e02,
    -0.6878860361058950, 1.0,
])
_C = np.array([
    -0.56688e01, -0.2430093356833875e01, -0.2063599157091915, -0.1073529058151375,
    -0.9594562251023355e01, -0.2047028614809616e02, 0.7496443313967647e01,
    -0.1024680431464352e02, -0.3399990352819905e02, 0.1170890893206160e02,
    0.8083246795921522e01, -0.7981132988064893e01, -0.3152159432874371e02,
    0.1631930543123136e02, -0.6058818238834054e01,
])
_M = np.array([
    0.1221224509226641e01, 0.6019134481288629e01, 0.1253708332932087e02,
    -0.6878860361058950, 1.0, 1.0,
])
_E = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
_ELO = 4.0
_GAMMA1 = 0.25

# ---- status codes ----
OK, STEP_TOO_SMALL, DOMAIN_ERROR = 0, 1, 2


@njit(cache=True)
def in_domain(y: np.ndarray, c: Record, s: Record) -> bool:
    """State inside the constitutive relations' domain (0 < V_c < V_c,max, V > RV)."""
    v_a = domain_volume(y, c, s)
    return v_a == v_a  # not NaN


@njit(cache=True)
def domain_volume(y: np.ndarray, c: Record, s: Record) -> float:
    """V_A = lung_volume(y[PEL]) if ``y`` is in the domain (:func:`in_domain`), else NaN.

    The integrator checks every stage and step state, then evaluates the
    right-hand side (and the breath's extremes) there: V_A is computed once.
    """
    for i in range(N_STATE):
        if not math.isfinite(y[i]):
            return math.nan
    if y[VCOL] <= 0.0 or y[VCOL] >= c.v_c_max_ml:
        return math.nan
    v_a = lung_volume(y[PEL], c, s)
    return v_a if v_a + y[VCOL] > c.a_w_ml else math.nan


@njit(cache=True)
def lu_solve_inplace(a: np.ndarray, piv: np.ndarray, b: np.ndarray) -> None:
    """Solve with an LU factorisation from :func:`lu_factor` (overwrites b)."""
    n = b.shape[0]
    for i in range(n):
        k = piv[i]
        t = b[i]
        b[i] = b[k]
        b[k] = t
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= a[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= a[i, j] * b[j]
        b[i] = s / a[i, i]


@njit(cache=True)
def lu_factor(a: np.ndarray, piv: np.ndarray) -> bool:
    """In-place LU with partial pivoting; False if singular."""
    n = a.shape[0]
    for k in range(n):
        m = k
        big = abs(a[k, k])
        for i in range(k + 1, n):
            if abs(a[i, k]) > big:
                big = abs(a[i, k])
                m = i
        if big == 0.0:
            return False
        piv[k] = m
        if m != k:
            for j in range(n):
                t = a[k, j]
                a[k, j] = a[m, j]
                a[m, j] = t
        for i in range(k + 1, n):
            a[i, k] /= a[k, k]
            for j in range(k + 1, n):
                a[i, j] -= a[i, k] * a[k, j]
    return True


@njit(cache=True)
def _hermite(y0: np.ndarray, f0: np.ndarray, y1: np.ndarray, f1: np.ndarray,
             h: float, th: float, out: np.ndarray) -> None:
    t2 = th * th
    t3 = t2 * th
    h00 = 2.0 * t3 - 3.0 * t2 + 1.0
    h10 = t3 - 2.0 * t2 + th
    h01 = -2.0 * t3 + 3.0 * t2
    h11 = t3 - t2
    for i in range(N_STATE):
        out[i] = h00 * y0[i] + h10 * h * f0[i] + h01 * y1[i] + h11 * h * f1[i]


@njit(cache=True)
def _flow_root(y0: np.ndarray, f0: np.ndarray, y1: np.ndarray, f1: np.ndarray,
               h: float) -> float:
    """theta in [0, 1] where the Hermite interpolant of V_dot crosses zero."""
    lo, hi = 0.0, 1.0
    qlo, qhi = y0[FLOW], y1[FLOW]
    th = 0.5
    for _ in range(40):
        th = lo + (hi - lo) * qlo / (qlo - qhi) if qlo != qhi else 0.5 * (lo + hi)
        if th <= lo or th >= hi:
            th = 0.5 * (lo + hi)
        t2 = th * th
        t3 = t2 * th
        q = ((2.0 * t3 - 3.0 * t2 + 1.0) * y0[FLOW] + (t3 - 2.0 * t2 + th) * h * f0[FLOW]
             + (-2.0 * t3 + 3.0 * t2) * y1[FLOW] + (t3 - t2) * h * f1[FLOW])
        if (q > 0.0) == (qlo > 0.0):
            lo, qlo = th, q
        else:
            hi, qhi = th, q
        if hi - lo < 1e-13:
            break
    return th


@njit(cache=True)
def _offer_extreme(y: np.ndarray, v_a: float, tau: float, s: Record) -> None:
    """The state ``y`` (V_A = ``v_a``) at ``tau``: a new EI or EE of the breath?"""
    v = v_a + y[VCOL]
    if v > s.v_ei_ml:
        s.v_ei_ml = v
        s.tau_ei_s = tau
        for i in range(N_STATE):
            s.y_ei[i] = y[i]
    if v < s.v_ee_ml:
        s.v_ee_ml = v
        s.tau_ee_s = tau
        for i in range(N_STATE):
            s.y_ee[i] = y[i]


@njit(cache=True)
def total_resistance(y: np.ndarray, c: Record, s: Record) -> float:
    """R_rs = R_u + R_c + R_s (cmH2O s/L), Table 4."""
    return total_resistance_at(y, lung_volume(y[PEL], c, s), c, s)


@njit(cache=True)
def total_resistance_at(y: np.ndarray, v_a: float, c: Record, s: Record) -> float:
    """:func:`total_resistance` with V_A = lung_volume(y[PEL]) known."""
    r_s = (c.r_s_d_cmh2o_s_ml * math.exp(c.k_s * (v_a - c.rv_ml) / (c.tlc_ml - c.rv_ml))
           + c.r_s_m_cmh2o_s_ml)
    ratio = c.v_c_max_ml / y[VCOL]
    r_c = c.k_c_cmh2o_s_ml * ratio * ratio
    r_u = upper_airway_terms(y[FLOW], c, s)[0]
    return (r_u + r_c + r_s) * units.PER_ML_TO_PER_L


@njit(cache=True)
def _offer_resistance(r_rs: float, s: Record) -> None:
    s.r_rs_min_cmh2o_s_l = min(s.r_rs_min_cmh2o_s_l, r_rs)
    s.r_rs_max_cmh2o_s_l = max(s.r_rs_max_cmh2o_s_l, r_rs)


@njit(cache=True)
def accumulate(tau0: float, y0: np.ndarray, f0: np.ndarray, tau1: float,
               y1: np.ndarray, f1: np.ndarray, c: Record, s: Record,
               work: np.ndarray) -> None:
    """Update the breath's extremes with the accepted step [tau0, tau1]."""
    accumulate_at(tau0, y0, f0, tau1, y1, lung_volume(y1[PEL], c, s), f1, c, s, work)


@njit(cache=True)
def accumulate_at(tau0: float, y0: np.ndarray, f0: np.ndarray, tau1: float,
                  y1: np.ndarray, v_a1: float, f1: np.ndarray, c: Record, s: Record,
                  work: np.ndarray) -> None:
    """:func:`accumulate` with V_A at ``y1`` (= lung_volume(y1[PEL])) known."""
    if s.breath_steps == 0:
        v_a0 = lung_volume(y0[PEL], c, s)
        _offer_extreme(y0, v_a0, tau0, s)
        _offer_resistance(total_resistance_at(y0, v_a0, c, s), s)
    s.breath_steps += 1
    h = tau1 - tau0
    if (y0[FLOW] > 0.0) != (y1[FLOW] > 0.0):
        th = _flow_root(y0, f0, y1, f1, h)
        _hermite(y0, f0, y1, f1, h, th, work)
        work[FLOW] = 0.0
        v_aw = lung_volume(work[PEL], c, s)
        _offer_extreme(work, v_aw, tau0 + th * h, s)
        _offer_resistance(total_resistance_at(work, v_aw, c, s), s)
    _offer_extreme(y1, v_a1, tau1, s)
    _offer_resistance(total_resistance_at(y1, v_a1, c, s), s)


@njit(cache=True)
def integrate(tau0: float, tau1: float, y: np.ndarray, c: Record, s: Record) -> int:
    """Advance ``y`` in place from breath time tau0 to tau1 (adaptive Rodas4).

    Tolerances and the largest step come from the constants ``c`` (``rtol``,
    ``atol``, ``max_step_s``); ``s.h_s`` carries the step size between calls,
    the accepted steps update the breath's extremes in ``s``. Returns a status code.
    """
    rtol, atol, hmax = c.rtol, c.atol, c.max_step_s
    n = N_STATE
    jac = np.empty((n, n))
    a = np.empty((n, n))
    piv = np.empty(n, dtype=np.int64)
    dfdt = np.empty(n)
    f0 = np.empty(n)
    f1 = np.empty(n)
    ynew = np.empty(n)
    ystage = np.empty(n)
    fst = np.empty(n)
    k = np.empty((_S, n))
    work = np.empty(n)
    tau = tau0
    h = s.h_s
    if not (h > 0.0):
        h = 1e-4
    v_a = lung_volume(y[PEL], c, s)  # V_A at y (then at each accepted ynew)
    v_a_new = v_a
    rhs_at(tau, y, v_a, c, s, f0)
    s.rhs_evaluations += 1
    rejected_last = False
    while tau < tau1:
        if h > hmax:
            h = hmax
        last = False
        if tau + h >= tau1 - 1e-12 * max(1.0, abs(tau1)):
            h_try = tau1 - tau
            last = True
        else:
            h_try = h
        jacobian_at(tau, y, v_a, c, s, jac, dfdt)
        while True:
            ghinv = 1.0 / (h_try * _GAMMA1)
            for i in range(n):
                for j in range(n):
                    a[i, j] = -jac[i, j]
                a[i, i] += ghinv
            if not lu_factor(a, piv):
                h_try *= 0.5
                last = False
                if h_try < 1e-12:
                    return STEP_TOO_SMALL
                continue
            ok = True
            for stage in range(_S):
                off = stage * (stage - 1) // 2
                if stage == 0:
                    for i in range(n):
                        fst[i] = f0[i]
                else:
                    for i in range(n):
                        ystage[i] = y[i]
                    for j in range(stage):
                        for i in range(n):
                            ystage[i] += _A[off + j] * k[j, i]
                    v_a_stage = domain_volume(ystage, c, s)
                    if v_a_stage != v_a_stage:  # NaN: outside the domain
                        ok = False
                        break
                    rhs_at(tau + _ALPHA[stage] * h_try, ystage, v_a_stage, c, s, fst)
                    s.rhs_evaluations += 1
                for i in range(n):
                    k[stage, i] = fst[i]
                for j in range(stage):
                    coef = _C[off + j] / h_try
                    for i in range(n):
                        k[stage, i] += coef * k[j, i]
                if _GAMMA[stage] != 0.0:
                    hg = h_try * _GAMMA[stage]
                    for i in range(n):
                        k[stage, i] += hg * dfdt[i]
                for i in range(n):
                    work[i] = k[stage, i]
                lu_solve_inplace(a, piv, work)
                for i in range(n):
                    k[stage, i] = work[i]
            err = 0.0
            if ok:
                for i in range(n):
                    ynew[i] = y[i]
                    yerr = 0.0
                    for stage in range(_S):
                        ynew[i] += _M[stage] * k[stage, i]
                        yerr += _E[stage] * k[stage, i]
                    scale = atol + rtol * max(abs(y[i]), abs(ynew[i]))
                    err += (yerr / scale) ** 2
                err = math.sqrt(err / n)
                v_a_new = domain_volume(ynew, c, s)
                ok = v_a_new == v_a_new and math.isfinite(err)
            if ok and err <= 1.0:
                break
            s.steps_rejected += 1
            last = False
            if ok:
                h_try *= min(1.0, max(0.2, 0.9 / err ** (1.0 / _ELO)))
            else:
                h_try *= 0.25
            rejected_last = True
            if h_try < 1e-12:
                return DOMAIN_ERROR if not ok else STEP_TOO_SMALL
        # accepted
        tau_new = tau1 if last else tau + h_try
        rhs_at(tau_new, ynew, v_a_new, c, s, f1)
        s.rhs_evaluations += 1
        accumulate_at(tau, y, f0, tau_new, ynew, v_a_new, f1, c, s, work)
        for i in range(n):
            y[i] = ynew[i]
            f0[i] = f1[i]
        tau = tau_new
        v_a = v_a_new
        s.steps_accepted += 1
        fac = 0.9 / max(err, 1e-10) ** (1.0 / _ELO)
        fac = min(6.0, max(0.2, fac))
        if rejected_last:
            fac = min(fac, 1.0)
        rejected_last = False
        h = max(h_try * fac, h) if last else h_try * fac
    s.h_s = h
    return OK
