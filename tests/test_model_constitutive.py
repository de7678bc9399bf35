"""Constitutive relations (Eqs 5-13): values, inverses, derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest

from preterm_lung_sim.model import constitutive as c
from preterm_lung_sim.model.params import PatientParams

P = PatientParams()
A_W, B_W, C_W, D_W = P.a_w_ml, P.b_w_ml, P.chest_wall.c_w_cmh2o, P.chest_wall.d_w_cmh2o
VCMAX, CC, DC = (P.collapsible_airway.v_c_max_ml, P.collapsible_airway.c_c_cmh2o,
                 P.collapsible_airway.d_c_cmh2o)
LUNG = (P.vc_ml, P.lung.k_per_cmh2o, P.alpha, P.lung.gamma, P.lung.c_f_cmh2o, P.lung.d_f_cmh2o)


def test_derived_constants_follow_table2_formulas() -> None:
    # V_0 = nu*VC + RV = 0.25*40 + 23 = 33 ml; alpha from beta (F_rec(0) = beta).
    assert P.vc_ml == pytest.approx(40.0)
    assert P.v0_ml == pytest.approx(33.0)
    assert c.recruited_fraction(0.0, P.alpha, P.lung.gamma, P.lung.c_f_cmh2o,
                                P.lung.d_f_cmh2o) == pytest.approx(P.lung.beta, rel=1e-12)
    # Chest wall passes through V_0 at P_cw = 0 (definition of V_0).
    assert c.chest_wall_volume(0.0, A_W, B_W, C_W, D_W) == pytest.approx(P.v0_ml, rel=1e-9)


def test_rohrer_upper_airway() -> None:
    # R_u = R_u,m + K_u |V_dot|, Eq (5), in per-ml units here.
    assert c.upper_airway_resistance(10.0, 0.02, 60e-6) == pytest.approx(0.02 + 60e-6 * 10.0)
    assert c.upper_airway_resistance(-10.0, 0.02, 60e-6) == pytest.approx(0.02 + 60e-6 * 10.0)


def test_collapsible_airway_resistance_eq6() -> None:
    k_c = 0.1
    r = c.collapsible_airway_resistance(1.25, k_c, VCMAX)
    assert r == pytest.approx(k_c * (VCMAX / 1.25) ** 2)
    assert c.collapsible_airway_resistance(VCMAX, k_c, VCMAX) == pytest.approx(k_c)


@pytest.mark.parametrize("p_tm", [-10.0, -2.0, 0.0, 4.4, 9.0, 20.0])
def test_collapsible_airway_sigmoid_inverse(p_tm: float) -> None:
    v_c = c.collapsible_airway_volume(p_tm, VCMAX, CC, DC)
    assert 0.0 < v_c < VCMAX
    assert c.transmural_pressure(v_c, VCMAX, CC, DC) == pytest.approx(p_tm, abs=1e-9)


def test_collapsible_airway_elastance_is_derivative() -> None:
    v, h = 1.1, 1e-6
    numeric = (c.transmural_pressure(v + h, VCMAX, CC, DC)
               - c.transmural_pressure(v - h, VCMAX, CC, DC)) / (2 * h)
    assert c.collapsible_airway_elastance(v, VCMAX, DC) == pytest.approx(numeric, rel=1e-6)


# Physiological range; far below (P_cw << -10 d_w) V - RV underflows in float64.
@pytest.mark.parametrize("p_cw", [-5.0, -3.0, 0.0, 2.0, 10.0])
def test_chest_wall_softplus_inverse(p_cw: float) -> None:
    v = c.chest_wall_volume(p_cw, A_W, B_W, C_W, D_W)
    assert v > A_W
    assert c.chest_wall_pressure(v, A_W, B_W, C_W, D_W) == pytest.approx(p_cw, abs=1e-8)


def test_chest_wall_elastance_is_derivative() -> None:
    v, h = 30.0, 1e-5
    numeric = (c.chest_wall_pressure(v + h, A_W, B_W, C_W, D_W)
               - c.chest_wall_pressure(v - h, A_W, B_W, C_W, D_W)) / (2 * h)
    assert c.chest_wall_elastance(v, A_W, B_W, D_W) == pytest.approx(numeric, rel=1e-6)


def test_chest_wall_is_monotonic_and_bounded_below_by_rv() -> None:
    p_cw = np.linspace(-5, 40, 200)
    v = np.array([c.chest_wall_volume(x, A_W, B_W, C_W, D_W) for x in p_cw])
    assert np.all(np.diff(v) > 0)
    assert v[0] > P.volumes.rv_ml - 1e-6


@pytest.mark.parametrize("p_el", [0.0, 0.5, 1.0, 3.0, 8.0, 20.0])
def test_alveolar_compliance_equals_numerical_derivative(p_el: float) -> None:
    h = 1e-5
    vc, k, alpha, gamma, cf, df = LUNG
    rv = P.volumes.rv_ml

    def v_a(x: float) -> float:
        return c.alveolar_volume(x, vc, k, rv, alpha, gamma, cf, df)

    numeric = (v_a(p_el + h) - v_a(p_el - h)) / (2 * h)
    c_a, dc_a = c.alveolar_compliance_terms(p_el, *LUNG)
    assert c_a == pytest.approx(numeric, rel=1e-6)
    numeric2 = (c.alveolar_compliance(p_el + h, *LUNG)
                - c.alveolar_compliance(p_el - h, *LUNG)) / (2 * h)
    assert dc_a == pytest.approx(numeric2, rel=1e-4, abs=1e-8)


def test_alveolar_volume_limits() -> None:
    vc, k, alpha, gamma, cf, df = LUNG
    rv = P.volumes.rv_ml
    assert c.alveolar_volume(0.0, vc, k, rv, alpha, gamma, cf, df) == pytest.approx(rv)
    # At high P_el, V_A -> VC*gamma + RV = TLC (gamma = 1).
    assert c.alveolar_volume(200.0, vc, k, rv, alpha, gamma, cf, df) == pytest.approx(
        P.volumes.tlc_ml, rel=1e-6)


def test_recruited_fraction_sigmoid() -> None:
    alpha, gamma, cf, df = LUNG[2:]
    assert c.recruited_fraction(cf, alpha, gamma, cf, df) == pytest.approx((alpha + gamma) / 2)
    assert c.recruited_fraction(1e3, alpha, gamma, cf, df) == pytest.approx(gamma)


def test_small_airway_resistance_eq7() -> None:
    rsm, rsd, ks = 12e-3, 20e-3, -15.0
    tlc, rv = P.volumes.tlc_ml, P.volumes.rv_ml
    got = c.small_airway_resistance(rv, rsm, rsd, ks, rv, tlc)
    assert got == pytest.approx(rsm + rsd)  # exp(0) at V_A = RV
    high = c.small_airway_resistance(tlc, rsm, rsd, ks, rv, tlc)
    assert high == pytest.approx(rsm + rsd * math.exp(ks))


def test_muscle_pressure_eq13() -> None:
    assert c.muscle_pressure(0.0, 1.0, 1.85) == pytest.approx(0.0)
    assert c.muscle_pressure(0.5, 1.0, 1.85) == pytest.approx(-3.7)
    h = 1e-6
    numeric = (c.muscle_pressure(0.3 + h, 1.0, 1.85)
               - c.muscle_pressure(0.3 - h, 1.0, 1.85)) / (2 * h)
    assert c.muscle_pressure_rate(0.3, 1.0, 1.85) == pytest.approx(numeric, rel=1e-6)
