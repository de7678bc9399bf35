"""Periodic steady state without volume loss: the outputs of Table 4.

Breathe with volume loss off until the end-expiratory state repeats (EELV
change below 1e-7 ml per breath), then sample one more breath every 1 ms for
the signal ranges. Flow is airway-opening flow (+ = inspiration); "p_el" is
the static recoil P_el and "p_ldyn" the dynamic P_el + P_ve (docs/model.md
discusses which of the two Table 4's "P_el" row reports).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import PatientParams
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, SolverError
from preterm_lung_sim.model.static_curves import resting_point
from preterm_lung_sim.runner.engine import BREATHS, Cut, Engine

#: Table 4, per preset: (value) or (low, high) as printed (P_pl of the last column
#: printed "0 to 6.4" is read as 0 to -6.4, a sign typo).
TABLE4: dict[str, dict[str, Any]] = {
    "high_cw": {"c_l": 2.7, "c_w": 9.9, "c_rs": 2.1, "r_rs": (34, 41),
                "minute_ventilation_ml_min": 359.2, "tidal_volume_ml": 5.99,
                "flow": (-19.4, 20.8), "p_a": (-0.75, 0.84), "p_el": (0.9, 3.6),
                "p_pl": (-3.8, -0.6), "frc_ml": 24.9, "p_el_frc": 0.954},
    "high_cw_braking": {"c_l": 2.1, "c_w": 16.0, "c_rs": 1.9, "r_rs": (32, 223),
                        "minute_ventilation_ml_min": 358.2, "tidal_volume_ml": 5.97,
                        "flow": (-16.4, 28.9), "p_a": (-0.96, 3.63), "p_el": (2.7, 5.9),
                        "p_pl": (-6.2, 0.0), "frc_ml": 24.9, "p_el_frc": 0.954},
    "low_cw": {"c_l": 2.3, "c_w": 2.7, "c_rs": 1.2, "r_rs": (33, 36),
               "minute_ventilation_ml_min": 360.0, "tidal_volume_ml": 6.00,
               "flow": (-20.3, 20.4), "p_a": (-0.69, 0.69), "p_el": (1.8, 4.8),
               "p_pl": (-4.9, -1.5), "frc_ml": 28.1, "p_el_frc": 2.015},
    "low_cw_braking": {"c_l": 2.1, "c_w": 3.3, "c_rs": 1.3, "r_rs": (32, 223),
                       "minute_ventilation_ml_min": 360.0, "tidal_volume_ml": 6.00,
                       "flow": (-17.1, 26.4), "p_a": (-0.89, 3.80), "p_el": (2.8, 6.1),
                       "p_pl": (-6.4, 0.0), "frc_ml": 28.1, "p_el_frc": 2.015},
}

KEYS = (
    "c_l", "c_w", "c_rs", "r_rs_min", "r_rs_max", "minute_ventilation_ml_min",
    "tidal_volume_ml", "flow_min_ml_s", "flow_max_ml_s", "alveolar_flow_min_ml_s",
    "alveolar_flow_max_ml_s", "p_a_min", "p_a_max", "p_el_min", "p_el_max",
    "p_ldyn_min", "p_ldyn_max", "p_pl_min", "p_pl_max", "frc_ml", "p_el_frc",
    "eelv_ml", "eilv_ml",
)


class SteadyStateError(SolverError):
    """The periodic steady state was not reached (EELV still changing)."""


def settle(engine: Engine, max_breaths: int = 400, tol_ml: float = 1e-7) -> np.ndarray:
    """Breathe (one breath per step) until EELV repeats to ``tol_ml``; return that breath.

    Raises SteadyStateError if EELV still changes after ``max_breaths`` breaths
    (e.g. a patient that never settles), instead of returning the last breath.
    """
    last = None
    change = float("nan")
    for _ in range(max_breaths):
        step = engine.step()
        assert step is not None and len(step.breaths) == 1  # no horizon, no stop at failure
        row = step.breaths[0]
        if last is not None:
            change = abs(row[bl.M_EELV] - last[bl.M_EELV])
            if change < tol_ml:
                return row
        last = row
    raise SteadyStateError(f"no periodic steady state within {max_breaths} breaths: EELV "
                           f"still changes by {change:.3g} ml per breath (tolerance "
                           f"{tol_ml:g} ml)")


def steady_state(params: PatientParams, sample_period_s: float = 0.001,
                 max_breaths: int = 400) -> dict[str, float]:
    """Table 4 outputs of the periodic steady state (volume loss off).

    Raises SteadyStateError if EELV has not converged within ``max_breaths``.
    """
    p = params.replace(volume_loss={"enabled": False})
    engine = Engine(Scenario("steady state", p), cut=BREATHS, stop_on_failure=False)
    settle(engine, max_breaths)
    period = 60.0 / p.breathing.rate_br_min
    engine.cut = Cut(chunk_s=period, sample_rate_hz=1.0 / sample_period_s, max_breaths=1)
    chunk = engine.step()
    assert chunk is not None
    row = chunk.breaths[-1]
    col = {name: chunk.samples[:, i] for i, name in enumerate(SAMPLE_COLUMNS)}
    rest = resting_point(params)

    def rng(name: str) -> tuple[float, float]:
        return float(col[name].min()), float(col[name].max())

    out = {
        "c_l": row[bl.M_CL], "c_w": row[bl.M_CW], "c_rs": row[bl.M_CRS],
        "r_rs_min": row[bl.M_RMIN], "r_rs_max": row[bl.M_RMAX],
        "minute_ventilation_ml_min": row[bl.M_VE], "tidal_volume_ml": row[bl.M_VT],
        "eelv_ml": row[bl.M_EELV], "eilv_ml": row[bl.M_EILV],
    }
    for key, column in (("flow", "flow_ml_s"), ("alveolar_flow", "alveolar_flow_ml_s")):
        out[f"{key}_min_ml_s"], out[f"{key}_max_ml_s"] = rng(column)
    for key in ("p_a", "p_el", "p_ldyn", "p_pl"):
        out[f"{key}_min"], out[f"{key}_max"] = rng(f"{key}_cmh2o")
    out["frc_ml"] = rest.frc_ml
    out["p_el_frc"] = rest.p_el_cmh2o
    return {k: float(out[k]) for k in KEYS}


#: KEYS -> (Table 4 row, index in a printed range or None). Table 4's "V_A dot"
#: row is compared with airway-opening flow and its "P_el" row with the dynamic
#: lung pressure P_l,dyn = P_el + P_ve (docs/model.md, "Table 4 rows": both
#: match the printed ranges within 3%, the alternatives are 5-20% off); alveolar
#: flow and the static P_el have no row.
PAPER_ROWS: dict[str, tuple[str, int | None]] = {
    "c_l": ("c_l", None), "c_w": ("c_w", None), "c_rs": ("c_rs", None),
    "r_rs_min": ("r_rs", 0), "r_rs_max": ("r_rs", 1),
    "minute_ventilation_ml_min": ("minute_ventilation_ml_min", None),
    "tidal_volume_ml": ("tidal_volume_ml", None),
    "flow_min_ml_s": ("flow", 0), "flow_max_ml_s": ("flow", 1),
    "p_a_min": ("p_a", 0), "p_a_max": ("p_a", 1),
    "p_ldyn_min": ("p_el", 0), "p_ldyn_max": ("p_el", 1),
    "p_pl_min": ("p_pl", 0), "p_pl_max": ("p_pl", 1),
    "frc_ml": ("frc_ml", None), "p_el_frc": ("p_el_frc", None),
}


def paper_value(table4_column: dict[str, Any], key: str) -> float | None:
    """The paper's value of one steady-state output (None: not in Table 4)."""
    if key not in PAPER_ROWS:
        return None
    row, index = PAPER_ROWS[key]
    value = table4_column[row]
    return float(value if index is None else value[index])
