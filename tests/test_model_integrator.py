"""The compiled Rodas4 integrator against scipy's Radau on the same equations (Eqs 1-13).

The right-hand side (``equations.rhs``) and its analytic Jacobian
(``equations.jacobian``) are the problem; ``integrator.integrate`` is the
method.  scipy's Radau (order 5, implicit) integrates the same ``rhs`` with
the same Jacobian at tight tolerances as the reference.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from preterm_lung_sim.model import equations as eq
from preterm_lung_sim.model import integrator as ig
from preterm_lung_sim.model import state as st
from preterm_lung_sim.model.scenarios import preset_params


def problem(preset: str, p_ao_cmh2o: float = 0.0):
    params = preset_params(preset)
    constants = st.constants(params)
    state = st.initial(params, constants)
    c, s = constants[0], state[0]
    s["p_ao_cmh2o"] = p_ao_cmh2o
    y0 = st.initial_y(params)
    n = len(y0)

    def f(t: float, y: np.ndarray) -> np.ndarray:
        out = np.empty(n)
        eq.rhs(t, np.ascontiguousarray(y), c, s, out)
        return out

    def jac(t: float, y: np.ndarray) -> np.ndarray:
        out, dfdt = np.empty((n, n)), np.empty(n)
        eq.jacobian(t, np.ascontiguousarray(y), c, s, out, dfdt)
        return out

    return (c, s), y0, f, jac


@pytest.mark.parametrize("preset,p_ao", [("high_cw", 0.0), ("low_cw", 5.0),
                                         ("high_cw_braking", 0.0)])
def test_one_breath_matches_radau(preset: str, p_ao: float) -> None:
    (c, s), y0, f, jac = problem(preset, p_ao)
    c["rtol"], c["atol"], c["max_step_s"] = 1e-8, 1e-10, 0.01
    period = float(s["period_s"])
    times = np.linspace(0.0, period, 11)[1:]
    y = y0.copy()
    ours = []
    t = 0.0
    for t_next in times:
        assert ig.integrate(t, t_next, y, c, s) == ig.OK
        ours.append(y.copy())
        t = t_next
    ref = solve_ivp(f, (0.0, period), y0, method="Radau", jac=jac, t_eval=times,
                    rtol=1e-10, atol=1e-12)
    assert ref.success
    scale = np.maximum(np.abs(ref.y).max(axis=1), 1e-3)
    err = np.max(np.abs(np.array(ours).T - ref.y) / scale[:, None])
    assert err < 1e-5, err


def test_analytic_jacobian_matches_finite_differences() -> None:
    (_, s), y0, f, jac = problem("high_cw")
    rng = np.random.default_rng(1)
    for tau in rng.uniform(0.0, float(s["period_s"]), 5):
        y = y0 * (1.0 + 0.05 * rng.standard_normal(len(y0)))
        y[1] = abs(y[1]) + 0.01  # V_c > 0
        num = np.empty((len(y), len(y)))
        for j in range(len(y)):
            h = 1e-6 * max(1.0, abs(y[j]))
            yp, ym = y.copy(), y.copy()
            yp[j] += h
            ym[j] -= h
            num[:, j] = (f(tau, yp) - f(tau, ym)) / (2 * h)
        np.testing.assert_allclose(jac(tau, y), num, rtol=1e-4, atol=1e-6 * np.abs(num).max())
