"""A recording made by a different implementation of the same equations fits as well as ours.

The independent implementation below is written from docs/model.md alone (no import
of model/): the four state equations of Eq (4) with the Appendix signs, the
constitutive relations Eqs (5)-(13), Table 2/3 values in the paper's units
converted here, the FRC initial condition by Brent's method, integrated by
``scipy.integrate.solve_ivp`` (LSODA, rtol 1e-8). Volume loss is a breath-to-breath
rule of the project's breath loop, so both sides run without it
(``volume_loss.enabled: false``) for this comparison. The same noise is added to both
recordings; both are fitted blind from the same prior.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from preterm_lung_sim.fitting.data import Channel, Recording, prepare
from preterm_lung_sim.fitting.fit import fit_recording
from preterm_lung_sim.interface.scenario import Scenario, load_scenario
from preterm_lung_sim.model.params import to_flat_dict
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
from preterm_lung_sim.runner.engine import Engine, SampleCollector, sampled

SECONDS = 62.0
NOISE_ML_S = 0.5
TRUTH = {"chest_wall.d_w_cmh2o": 0.6, "breathing.a_mus_cmh2o": 1.75}


def independent_flow(p: dict, t_end: float, rate_hz: float = 100.0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, flow ml/s, P_pl cmH2O) at ``rate_hz`` of the paper's model with parameters ``p``."""
    tlc, rv = p["tlc"], p["rv"]
    vcap = tlc - rv
    k, beta, gam, c_f, d_f = p["k"], p["beta"], p["gamma"], p["c_f"], p["d_f"]
    e = math.exp(c_f / d_f)
    alpha = ((1.0 + e) * beta - gam) / e  # F_rec(0) = beta
    c_w, d_w = p["c_w"], p["d_w"]
    v0 = p["nu"] * vcap + rv
    b_w = (v0 - rv) / math.log1p(math.exp(-c_w / d_w))  # V_cw(0) = V_0
    a_w = rv
    vcmax, c_c, d_c = p["v_c_max"], p["c_c"], p["d_c"]
    k_c = p["k_c"] / 1000.0  # cmH2O s/L -> cmH2O s/ml
    r_sm, r_sd, k_s = p["r_s_m"] / 1000.0, p["r_s_d"] / 1000.0, p["k_s"]
    i_u = p["i_u"] / 1000.0
    r_ui, k_ui = p["r_u_m"] / 1000.0, p["k_u"] / 1e6  # K_u: cmH2O s^2/L^2 -> per ml^2
    braking = p["r_u_m_exp"] / p["r_u_m"]  # expiratory R_u,m and K_u scale together
    c_ve, r_ve = p["c_ve"] * 1000.0, p["r_ve"] / 1000.0
    a_mus, period, p_ao = p["a_mus"], 60.0 / p["rate"], p["p_ao"]

    def f_rec(p_el: float) -> tuple[float, float]:
        s = 1.0 / (1.0 + math.exp(-(p_el - c_f) / d_f))
        return alpha + (gam - alpha) * s, (gam - alpha) * s * (1.0 - s) / d_f

    def v_a(p_el: float) -> float:
        return vcap * (1.0 - math.exp(-k * p_el)) * f_rec(p_el)[0] + rv

    def c_a(p_el: float) -> float:
        fr, dfr = f_rec(p_el)
        return vcap * k * math.exp(-k * p_el) * fr + vcap * (1.0 - math.exp(-k * p_el)) * dfr

    def p_cw(v: float) -> float:
        return c_w + d_w * math.log(math.expm1((v - a_w) / b_w))

    def p_tm(v_c: float) -> float:
        return c_c - d_c * math.log(vcmax / v_c - 1.0)

    def p_mus(t: float) -> float:
        return a_mus * math.cos(2.0 * math.pi * (t % period) / period) - a_mus

    def rhs(t: float, y: np.ndarray) -> list[float]:
        flow, v_c, p_el, p_ve = y
        va = v_a(p_el)
        r_s = r_sd * math.exp(k_s * (va - rv) / (tlc - rv)) + r_sm
        r_c = k_c * (vcmax / v_c) ** 2
        r_u = r_ui + k_ui * abs(flow)
        if flow < 0.0:
            r_u *= braking
        ptm = p_tm(v_c)
        flow_a = (ptm - p_el - p_ve) / r_s
        return [(p_ao - (r_u + r_c) * flow - ptm - p_cw(va + v_c) - p_mus(t)) / i_u,
                flow - flow_a, flow_a / c_a(p_el), (flow_a - p_ve / r_ve) / c_ve]

    p_el0 = brentq(lambda x: x + p_cw(v_a(x)), 1e-6, 40.0)  # FRC: P_el + P_cw = 0
    t_eval = np.arange(0.0, t_end + 1e-9, 1.0 / rate_hz)
    sol = solve_ivp(rhs, (0.0, t_end), [0.0, 1e-4, p_el0, 0.0], method="LSODA",
                    t_eval=t_eval, rtol=1e-8, atol=1e-10, max_step=period / 50.0)
    assert sol.success, sol.message
    flow, v_c, p_el = sol.y[0], sol.y[1], sol.y[2]
    p_pl = np.array([p_cw(v_a(a) + b) + p_mus(t)
                     for a, b, t in zip(p_el, v_c, sol.t, strict=True)])
    return sol.t, flow, p_pl


def _paper_units(flat: dict) -> dict:
    return dict(
        tlc=flat["volumes.tlc_ml"], rv=flat["volumes.rv_ml"], k=flat["lung.k_per_cmh2o"],
        beta=flat["lung.beta"], gamma=flat["lung.gamma"], c_f=flat["lung.c_f_cmh2o"],
        d_f=flat["lung.d_f_cmh2o"], nu=flat["chest_wall.nu"], c_w=flat["chest_wall.c_w_cmh2o"],
        d_w=flat["chest_wall.d_w_cmh2o"], v_c_max=flat["collapsible_airway.v_c_max_ml"],
        c_c=flat["collapsible_airway.c_c_cmh2o"], d_c=flat["collapsible_airway.d_c_cmh2o"],
        k_c=flat["collapsible_airway.k_c_cmh2o_s_l"],
        r_s_m=flat["small_airways.r_s_m_cmh2o_s_l"],
        r_s_d=flat["small_airways.r_s_d_cmh2o_s_l"], k_s=flat["small_airways.k_s"],
        i_u=flat["upper_airway.i_u_cmh2o_s2_l"], r_u_m=flat["upper_airway.r_u_m_cmh2o_s_l"],
        k_u=flat["upper_airway.k_u_cmh2o_s2_l2"],
        r_u_m_exp=flat["upper_airway.expiratory_r_u_m_cmh2o_s_l"],
        c_ve=flat["viscoelastic.c_ve_l_cmh2o"], r_ve=flat["viscoelastic.r_ve_cmh2o_s_l"],
        a_mus=flat["breathing.a_mus_cmh2o"], rate=flat["breathing.rate_br_min"],
        p_ao=flat["interventions.p_ao_cmh2o"])


@pytest.fixture(scope="module")
def recordings():
    truth = load_scenario("high_cw", {**TRUTH, "volume_loss.enabled": False}).params
    t, flow_ind, _ = independent_flow(_paper_units(to_flat_dict(truth)), SECONDS)
    s = SampleCollector()
    Engine(Scenario("ours", truth, horizon_s=SECONDS), [s], sampled(100.0, SECONDS)).run()
    ours = s.samples
    flow_ours = ours[:, SAMPLE_COLUMNS.index("flow_ml_s")]
    assert len(flow_ours) == len(flow_ind)
    noise = np.random.default_rng(11).normal(0.0, NOISE_ML_S, len(t))
    return truth, t, flow_ind, flow_ours, noise


def _fit(t, flow, name):
    prior = load_scenario("high_cw", {"volume_loss.enabled": False}).params
    rec = Recording(name, Channel("flow", t, flow), Channel("p_ao", t, 0.0 * t))
    return fit_recording(prepare(rec), prior, profile=0)


def test_the_two_implementations_agree(recordings):
    _, t, flow_ind, flow_ours, _ = recordings
    late = t > 1.0  # after the initial transient (V_c filling in the first samples)
    diff = float(np.sqrt(np.mean((flow_ind[late] - flow_ours[late]) ** 2)))
    assert diff < 1e-3 * float(np.std(flow_ours)), diff


def test_independent_recording_fits_with_the_same_residual_level(recordings):
    truth, t, flow_ind, flow_ours, noise = recordings
    ours = _fit(t, flow_ours + noise, "ours")
    ind = _fit(t, flow_ind + noise, "independent")
    assert abs(ours.rms["flow"] / NOISE_ML_S - 1.0) < 0.03
    assert abs(ind.rms["flow"] / ours.rms["flow"] - 1.0) < 0.01, (ind.rms, ours.rms)
    tf = to_flat_dict(truth)
    for e in ind.model_estimates:
        assert e.covers(tf[e.name]), e
    # noise-free: the independent recording's residual is the implementations' difference
    exact = _fit(t, flow_ind, "independent, noise-free")
    assert exact.rms["flow"] < 1e-3, exact.rms
