"""Model speed: cost per simulated breath, real-time factor, speedup vs scipy BDF.

Run: ``.venv/bin/python bench/model_speed.py``. Everything is measured in this
run on this machine: the product's compiled Rodas4 loop (``Patient``) and a
straightforward ``scipy.integrate.solve_ivp(method="BDF")`` of the same
equations (the same compiled right-hand side and analytic Jacobian, so the
baseline is not handicapped by a slow Python RHS) at matched accuracy (both
reproduce a 1e-9 reference V_T to better than 1e-4 relative; the error is printed).
The last line is one JSON object.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
from numba import njit
from scipy.integrate import solve_ivp

from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model import equations as eq
from preterm_lung_sim.model import state as st
from preterm_lung_sim.model.patient import Patient
from preterm_lung_sim.model.scenarios import TABLE5, preset_params

N_BREATHS = 20000


def cold_compile_s() -> float:
    """Wall time to first breath in a fresh process with an empty numba cache."""
    code = ("import time; t=time.perf_counter(); from preterm_lung_sim.model.patient import "
            "Patient; from preterm_lung_sim.model.scenarios import preset_params; "
            "Patient(preset_params('high_cw')).run_breaths(1); print(time.perf_counter()-t)")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                             text=True, check=True)
    return float(out.stdout.strip())


def us_per_breath(preset: str, n: int = N_BREATHS) -> tuple[float, float]:
    """(microseconds per breath, breath period s) with volume loss off, best of 3."""
    params = preset_params(preset).replace(volume_loss={"enabled": False})
    Patient(params).run_breaths(10)  # compile / load cache
    best = np.inf
    for _ in range(3):
        patient = Patient(params)
        start = time.perf_counter()
        patient.run_breaths(n, stop_on_failure=False)
        best = min(best, time.perf_counter() - start)
    return best / n * 1e6, 60.0 / params.breathing.rate_br_min


@njit(cache=True)
def _rhs(t: float, y: np.ndarray, constants: np.ndarray, state: np.ndarray,
         out: np.ndarray) -> None:
    # Records go in as (1,) arrays: numba unboxes an array in ~3 us, a bare record
    # scalar in ~25-50 us, which would slow the baseline by the call cost alone.
    eq.rhs(t, y, constants[0], state[0], out)


@njit(cache=True)
def _jacobian(t: float, y: np.ndarray, constants: np.ndarray, state: np.ndarray,
              jac: np.ndarray, dfdt: np.ndarray) -> None:
    eq.jacobian(t, y, constants[0], state[0], jac, dfdt)


@njit(cache=True)
def _alveolar_volumes(p_el: np.ndarray, constants: np.ndarray,
                      state: np.ndarray) -> np.ndarray:
    out = np.empty(p_el.shape[0])
    for i in range(p_el.shape[0]):
        out[i] = eq.lung_volume(p_el[i], constants[0], state[0])
    return out


def scipy_bdf_ms_per_breath(preset: str, n: int = 20, rtol: float = 1e-6,
                            atol: float = 1e-8) -> tuple[float, float]:
    """solve_ivp(BDF) breath by breath from the carried end state; (ms/breath, V_T)."""
    params = preset_params(preset).replace(volume_loss={"enabled": False})
    constants = st.constants(params)
    state = st.initial(params, constants)
    period = 60.0 / params.breathing.rate_br_min
    f, jac, dfdt = np.zeros(4), np.zeros((4, 4)), np.zeros(4)

    def fun(t: float, y: np.ndarray) -> np.ndarray:
        _rhs(t, y, constants, state, f)
        return f.copy()

    def jacobian(t: float, y: np.ndarray) -> np.ndarray:
        _jacobian(t, y, constants, state, jac, dfdt)
        return jac.copy()

    y = st.initial_y(params)
    fun(0.0, y)
    jacobian(0.0, y)
    start = time.perf_counter()
    v_t = np.nan
    for _ in range(n):
        sol = solve_ivp(fun, (0.0, period), y, method="BDF", jac=jacobian, rtol=rtol,
                        atol=atol, dense_output=True)
        tt = np.linspace(0.0, period, 2001)
        yy = sol.sol(tt)
        # The product's V_T: alveolar V_A(EI) - V_A(EE), EI/EE at max/min total volume.
        v_a = _alveolar_volumes(np.ascontiguousarray(yy[st.PEL]), constants, state)
        v = v_a + yy[st.VCOL]
        v_t = float(v_a[int(np.argmax(v))] - v_a[int(np.argmin(v))])
        y = sol.y[:, -1]
    return (time.perf_counter() - start) / n * 1e3, v_t


def our_vt(preset: str, rtol: float, n: int = 20) -> float:
    params = preset_params(preset).replace(volume_loss={"enabled": False},
                                           solver={"rtol": rtol, "atol": rtol * 1e-2})
    return float(Patient(params).run_breaths(n)[-1, bl.M_VT])


def table5_estimated_minutes(normal_us: float, braking_us: float, jobs: int = 2) -> float:
    """Paper TTFs x breaths per hour x measured cost, 42 cells over ``jobs`` cores."""
    total_s = 0.0
    for row in TABLE5.values():
        cost = braking_us if "braking" in row.preset else normal_us
        total_s += sum(h * 3600.0 for h in row.paper_ttf_hours) * cost * 1e-6
    return total_s / jobs / 60.0


def main() -> None:
    compile_s = cold_compile_s()
    normal_us, period = us_per_breath("high_cw")
    braking_us, _ = us_per_breath("high_cw_braking", N_BREATHS // 4)
    bdf_ms, bdf_vt = scipy_bdf_ms_per_breath("high_cw")
    ref_vt = our_vt("high_cw", 1e-9)
    ours_vt = our_vt("high_cw", preset_params("high_cw").solver.rtol)
    result = {
        "us_per_breath": round(normal_us, 2),
        "us_per_breath_braking": round(braking_us, 2),
        "real_time_factor": round(period / (normal_us * 1e-6)),
        "scipy_bdf_ms_per_breath": round(bdf_ms, 3),
        "speedup_vs_scipy_bdf": round(bdf_ms * 1e3 / normal_us, 1),
        "vt_rel_error_ours": abs(ours_vt - ref_vt) / ref_vt,
        "vt_rel_error_scipy_bdf": abs(bdf_vt - ref_vt) / ref_vt,
        "table5_estimated_minutes": round(table5_estimated_minutes(normal_us, braking_us), 2),
        "cold_compile_s": round(compile_s, 2),
    }
    print(f"normal breathing: {normal_us:.1f} us/breath = {result['real_time_factor']:,}x real "
          f"time; braking: {braking_us:.1f} us/breath")
    print(f"scipy BDF (same compiled RHS + Jacobian): {bdf_ms:.2f} ms/breath -> "
          f"{result['speedup_vs_scipy_bdf']}x slower than ours")
    print(f"V_T error vs 1e-9 reference: ours {result['vt_rel_error_ours']:.1e}, "
          f"BDF {result['vt_rel_error_scipy_bdf']:.1e}")
    print(f"Table 5 grid (42 cells, 2 cores) estimated {result['table5_estimated_minutes']} min; "
          f"cold numba compile {compile_s:.1f} s (cached afterwards)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
