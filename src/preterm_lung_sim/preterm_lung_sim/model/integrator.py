"""Stiff integrator: Rodas4 (Hairer & Wanner) with the analytic Jacobian, compiled.

The system is stiff (fastest time constant ~1 ms against a 1 s breath), so an
L-stable, stiffly accurate Rosenbrock method with an embedded error estimate
and adaptive steps is used; each step costs one 4x4 LU and five right-hand
sides. Coefficients: RODAS4 in the KPP formulation (Sandu et al. 1997), i.e.
stage k_i solves (I/(h g) - J) k_i = f(y + sum a_ij k_j) + sum (c_ij/h) k_j
+ h gamma_i df/dt.

While stepping, the breath accumulator ``acc`` records the instants of maximum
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
from .equations import (
    AW,
    KC,
    KS,
    N_STATE,
    RSD,
    RSM,
    RV,
    TLC,
    VCMAX,
    jacobian,
    lung_volume,
    rhs,
    upper_airway_terms,
)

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

# ---- breath accumulator layout ----
ACC_Y_MAX = 0  # 4 slots: state at maximum volume (EI)
ACC_TAU_MAX = 4
ACC_V_MAX = 5
ACC_Y_MIN = 6  # 4 slots: state at minimum volume (EE)
ACC_TAU_MIN = 10
ACC_V_MIN = 11
ACC_R_MIN = 12  # R_rs = R_u + R_c + R_s, cmH2O s/L
ACC_R_MAX = 13
ACC_COUNT = 14
N_ACC = 15

# ---- integrator statistics / step memory ----
ST_H, ST_ACCEPTED, ST_REJECTED, ST_RHS = 0, 1, 2, 3
N_STATS = 4

# ---- status codes ----
OK, STEP_TOO_SMALL, DOMAIN_ERROR = 0, 1, 2


def new_accumulator() -> np.ndarray:
    """Empty breath accumulator (extremes not yet seen)."""
    acc = np.zeros(N_ACC)
    reset_accumulator(acc)
    return acc


@njit(cache=True)
def reset_accumulator(acc: np.ndarray) -> None:
    """Forget the extremes of the previous breath."""
    acc[ACC_V_MAX] = -1e300
    acc[ACC_V_MIN] = 1e300
    acc[ACC_R_MIN] = 1e300
    acc[ACC_R_MAX] = -1e300
    acc[ACC_COUNT] = 0.0


@njit(cache=True)
def in_domain(y: np.ndarray, p: np.ndarray) -> bool:
    """State inside the constitutive relations' domain (0 < V_c < V_c,max, V > RV)."""
    for i in range(N_STATE):
        if not math.isfinite(y[i]):
            return False
    if y[1] <= 0.0 or y[1] >= p[VCMAX]:
        return False
    return lung_volume(y[2], p) + y[1] > p[AW]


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
    qlo, qhi = y0[0], y1[0]
    th = 0.5
    for _ in range(40):
        th = lo + (hi - lo) * qlo / (qlo - qhi) if qlo != qhi else 0.5 * (lo + hi)
        if th <= lo or th >= hi:
            th = 0.5 * (lo + hi)
        t2 = th * th
        t3 = t2 * th
        q = ((2.0 * t3 - 3.0 * t2 + 1.0) * y0[0] + (t3 - 2.0 * t2 + th) * h * f0[0]
             + (-2.0 * t3 + 3.0 * t2) * y1[0] + (t3 - t2) * h * f1[0])
        if (q > 0.0) == (qlo > 0.0):
            lo, qlo = th, q
        else:
            hi, qhi = th, q
        if hi - lo < 1e-13:
            break
    return th


@njit(cache=True)
def _offer_extreme(y: np.ndarray, tau: float, p: np.ndarray, acc: np.ndarray) -> None:
    v = lung_volume(y[2], p) + y[1]
    if v > acc[ACC_V_MAX]:
        acc[ACC_V_MAX] = v
        acc[ACC_TAU_MAX] = tau
        for i in range(N_STATE):
            acc[ACC_Y_MAX + i] = y[i]
    if v < acc[ACC_V_MIN]:
        acc[ACC_V_MIN] = v
        acc[ACC_TAU_MIN] = tau
        for i in range(N_STATE):
            acc[ACC_Y_MIN + i] = y[i]


@njit(cache=True)
def total_resistance(y: np.ndarray, p: np.ndarray) -> float:
    """R_rs = R_u + R_c + R_s (cmH2O s/L), Table 4."""
    v_a = lung_volume(y[2], p)
    r_s = p[RSD] * math.exp(p[KS] * (v_a - p[RV]) / (p[TLC] - p[RV])) + p[RSM]
    ratio = p[VCMAX] / y[1]
    r_c = p[KC] * ratio * ratio
    r_u = upper_airway_terms(y[0], p)[0]
    return (r_u + r_c + r_s) * units.PER_ML_TO_PER_L


@njit(cache=True)
def accumulate(tau0: float, y0: np.ndarray, f0: np.ndarray, tau1: float,
               y1: np.ndarray, f1: np.ndarray, p: np.ndarray, acc: np.ndarray,
               work: np.ndarray) -> None:
    """Update the breath accumulator with the accepted step [tau0, tau1]."""
    if acc[ACC_COUNT] == 0.0:
        _offer_extreme(y0, tau0, p, acc)
        r0 = total_resistance(y0, p)
        acc[ACC_R_MIN] = min(acc[ACC_R_MIN], r0)
        acc[ACC_R_MAX] = max(acc[ACC_R_MAX], r0)
    acc[ACC_COUNT] += 1.0
    h = tau1 - tau0
    if (y0[0] > 0.0) != (y1[0] > 0.0):
        th = _flow_root(y0, f0, y1, f1, h)
        _hermite(y0, f0, y1, f1, h, th, work)
        work[0] = 0.0
        _offer_extreme(work, tau0 + th * h, p, acc)
        r = total_resistance(work, p)
        acc[ACC_R_MIN] = min(acc[ACC_R_MIN], r)
        acc[ACC_R_MAX] = max(acc[ACC_R_MAX], r)
    _offer_extreme(y1, tau1, p, acc)
    r1 = total_resistance(y1, p)
    acc[ACC_R_MIN] = min(acc[ACC_R_MIN], r1)
    acc[ACC_R_MAX] = max(acc[ACC_R_MAX], r1)


@njit(cache=True)
def integrate(tau0: float, tau1: float, y: np.ndarray, p: np.ndarray,
              rtol: float, atol: float, hmax: float, stats: np.ndarray,
              acc: np.ndarray) -> int:
    """Advance ``y`` in place from breath time tau0 to tau1 (adaptive Rodas4).

    ``stats[ST_H]`` carries the step size between calls. Returns a status code.
    """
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
    h = stats[ST_H]
    if not (h > 0.0):
        h = 1e-4
    rhs(tau, y, p, f0)
    stats[ST_RHS] += 1.0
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
        jacobian(tau, y, p, jac, dfdt)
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
            for s in range(_S):
                off = s * (s - 1) // 2
                if s == 0:
                    for i in range(n):
                        fst[i] = f0[i]
                else:
                    for i in range(n):
                        ystage[i] = y[i]
                    for j in range(s):
                        for i in range(n):
                            ystage[i] += _A[off + j] * k[j, i]
                    if not in_domain(ystage, p):
                        ok = False
                        break
                    rhs(tau + _ALPHA[s] * h_try, ystage, p, fst)
                    stats[ST_RHS] += 1.0
                for i in range(n):
                    k[s, i] = fst[i]
                for j in range(s):
                    c = _C[off + j] / h_try
                    for i in range(n):
                        k[s, i] += c * k[j, i]
                if _GAMMA[s] != 0.0:
                    hg = h_try * _GAMMA[s]
                    for i in range(n):
                        k[s, i] += hg * dfdt[i]
                for i in range(n):
                    work[i] = k[s, i]
                lu_solve_inplace(a, piv, work)
                for i in range(n):
                    k[s, i] = work[i]
            err = 0.0
            if ok:
                for i in range(n):
                    ynew[i] = y[i]
                    yerr = 0.0
                    for s in range(_S):
                        ynew[i] += _M[s] * k[s, i]
                        yerr += _E[s] * k[s, i]
                    sc = atol + rtol * max(abs(y[i]), abs(ynew[i]))
                    err += (yerr / sc) ** 2
                err = math.sqrt(err / n)
                ok = in_domain(ynew, p) and math.isfinite(err)
            if ok and err <= 1.0:
                break
            stats[ST_REJECTED] += 1.0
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
        rhs(tau_new, ynew, p, f1)
        stats[ST_RHS] += 1.0
        accumulate(tau, y, f0, tau_new, ynew, f1, p, acc, work)
        for i in range(n):
            y[i] = ynew[i]
            f0[i] = f1[i]
        tau = tau_new
        stats[ST_ACCEPTED] += 1.0
        fac = 0.9 / max(err, 1e-10) ** (1.0 / _ELO)
        fac = min(6.0, max(0.2, fac))
        if rejected_last:
            fac = min(fac, 1.0)
        rejected_last = False
        h = max(h_try * fac, h) if last else h_try * fac
    stats[ST_H] = h
    return OK
