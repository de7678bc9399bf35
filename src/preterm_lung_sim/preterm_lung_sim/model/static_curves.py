"""Static pressure-volume curves and FRC (section "Parameterization", Fig 2).

FRC is the volume where the respiratory system is at rest,
P_resp = P_el + P_cw = 0, with the lung curve V_A(P_el) of Eq (10) and the
chest-wall curve of Eq (9) evaluated at the same volume. The paper finds the
index where P_resp = 0 on a pressure grid [-20, 40] cmH2O; we solve the same
equation to machine precision with a bracketing root finder (the grid only
adds quantisation). V_c is neglected here as in the paper's procedure (its
initial value is 0.0001 ml, Table 6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import brentq

from .constitutive import alveolar_volume, chest_wall_pressure, chest_wall_volume
from .params import PatientParams


def lung_curve(p: PatientParams, p_el: np.ndarray | float) -> np.ndarray:
    """V_A(P_el), Eq (10), with the nominal recruitment parameters."""
    f = np.vectorize(alveolar_volume.py_func)
    return f(p_el, p.vc_ml, p.lung.k_per_cmh2o, p.volumes.rv_ml, p.alpha,
             p.lung.gamma, p.lung.c_f_cmh2o, p.lung.d_f_cmh2o)


def chest_wall_curve(p: PatientParams, p_cw: np.ndarray | float) -> np.ndarray:
    """V_cw(P_cw), Eq (9)."""
    f = np.vectorize(chest_wall_volume.py_func)
    return f(p_cw, p.a_w_ml, p.b_w_ml, p.chest_wall.c_w_cmh2o, p.chest_wall.d_w_cmh2o)


def respiratory_pressure(p: PatientParams, p_el: float) -> float:
    """P_resp = P_el + P_cw(V_A(P_el)) at the lung's volume for this P_el."""
    v = float(lung_curve(p, p_el))
    if v <= p.a_w_ml:
        return -math.inf
    return p_el + chest_wall_pressure.py_func(
        v, p.a_w_ml, p.b_w_ml, p.chest_wall.c_w_cmh2o, p.chest_wall.d_w_cmh2o
    )


@dataclass(frozen=True)
class RestingPoint:
    """FRC and the lung recoil there (Tables 3 and 6)."""

    frc_ml: float
    p_el_cmh2o: float


def resting_point(p: PatientParams) -> RestingPoint:
    """Solve P_el + P_cw = 0 for P_el on (0, 40] cmH2O (V_A > RV needs P_el > 0)."""
    lo, hi = 1e-3, 40.0
    p_el = brentq(lambda x: respiratory_pressure(p, x), lo, hi, xtol=1e-12)
    return RestingPoint(frc_ml=float(lung_curve(p, p_el)), p_el_cmh2o=float(p_el))


def static_curves(p: PatientParams, n: int = 241) -> dict[str, list[float]]:
    """Fig 2 curves on the paper's pressure grid [-20, 40] cmH2O (lung: P_el >= 0)."""
    pressure = np.linspace(-20.0, 40.0, n)
    lung_p = pressure[pressure >= 0.0]
    return {
        "p_cmh2o": pressure.tolist(),
        "v_cw_ml": chest_wall_curve(p, pressure).tolist(),
        "p_el_cmh2o": lung_p.tolist(),
        "v_a_ml": lung_curve(p, lung_p).tolist(),
    }
