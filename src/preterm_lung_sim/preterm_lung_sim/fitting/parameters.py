"""The parameters a fit may move: names, transforms, bounds.

Candidates are every *mechanical* model parameter (Tables 2-3) plus the
breathing pattern (A_mus, rate). Not candidates: solver tolerances, the
volume-loss rule and gain (they act over hours, not within one recording),
the CPAP settings (P_ao is the recording's input), initial conditions (the
first breath is not fitted), gamma (1 = every alveolus recruitable, at its
upper bound) and derived values (V_0, b_w follow nu and c_w).

Each parameter is fitted in a transformed coordinate ``x``: ``log`` (positive
parameters: x = ln theta, so a step in x is a relative change), ``neglog``
(negative ones, k_s: x = ln(-theta)) or ``linear`` (c_w, whose prior is 0).
Bounds: the model's declared range (``model/ranges.py`` ``all_ranges()``)
intersected with a plausibility box of a factor :data:`BOX_FACTOR` around the prior (linear ones: +-
:data:`LINEAR_BOX` in their unit), so the optimiser never leaves the domain
the model was written for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from preterm_lung_sim.model.params import PatientParams, to_flat_dict
from preterm_lung_sim.model.ranges import all_ranges

#: Candidate parameters, in a fixed order (the report's and the Jacobian's columns).
CANDIDATES: tuple[str, ...] = (
    "breathing.a_mus_cmh2o",
    "breathing.rate_br_min",
    "chest_wall.d_w_cmh2o",
    "chest_wall.c_w_cmh2o",
    "chest_wall.nu",
    "lung.k_per_cmh2o",
    "lung.c_f_cmh2o",
    "lung.d_f_cmh2o",
    "lung.beta",
    "volumes.tlc_ml",
    "volumes.rv_ml",
    "collapsible_airway.v_c_max_ml",
    "collapsible_airway.c_c_cmh2o",
    "collapsible_airway.d_c_cmh2o",
    "collapsible_airway.k_c_cmh2o_s_l",
    "small_airways.r_s_m_cmh2o_s_l",
    "small_airways.r_s_d_cmh2o_s_l",
    "small_airways.k_s",
    "upper_airway.i_u_cmh2o_s2_l",
    "upper_airway.r_u_m_cmh2o_s_l",
    "upper_airway.k_u_cmh2o_s2_l2",
    "upper_airway.expiratory_r_u_m_cmh2o_s_l",
    "viscoelastic.c_ve_l_cmh2o",
    "viscoelastic.r_ve_cmh2o_s_l",
)
#: Always fitted (the issue: breathing effort and rate are part of every fit).
FORCED: tuple[str, ...] = ("breathing.a_mus_cmh2o", "breathing.rate_br_min")
#: The fitted time offset between the recording and the model (not a model parameter).
OFFSET = "timing.offset_s"

BOX_FACTOR = 30.0
LINEAR_BOX = {"chest_wall.c_w_cmh2o": 5.0}
#: Prior uncertainty Delta x used to scale sensitivities (Brun et al. 2001: Delta theta) and
#: as the yardstick "the recording informs it" is measured against. Where the paper gives a
#: range, it sets Delta: d_w differs 5-fold between its two infants (0.48 vs 2.4 cmH2O,
#: Table 3). Laryngeal braking (expiratory R_u,m 20 -> 200) is a clinical state, not an
#: uncertainty: choose the braking preset as the prior (``fit --prior``) when it applies.
#: Lung volumes scale with body weight (known): 20%. Everything else: 50% (ln 1.5).
PRIOR_DX_LOG_DEFAULT = math.log(1.5)
PRIOR_DX: dict[str, float] = {
    "chest_wall.d_w_cmh2o": math.log(5.0),
    "lung.c_f_cmh2o": math.log(2.0),
    "lung.beta": math.log(2.0),
    "volumes.tlc_ml": math.log(1.2),
    "volumes.rv_ml": math.log(1.2),
    "chest_wall.nu": math.log(1.25),
    "chest_wall.c_w_cmh2o": 0.5,  # cmH2O (linear)
    OFFSET: 0.05,  # s (linear)
}

#: Units shown in reports, by the name's suffix.
_UNITS = (("_cmh2o_s2_l2", "cmH2O s^2/L^2"), ("_cmh2o_s2_l", "cmH2O s^2/L"),
          ("_cmh2o_s_l", "cmH2O s/L"), ("_l_cmh2o", "L/cmH2O"), ("_per_cmh2o", "1/cmH2O"),
          ("_cmh2o", "cmH2O"), ("_br_min", "br/min"), ("_ml", "ml"), ("_s", "s"))


def declared_range(name: str) -> tuple[float, float]:
    """(low, high) the model accepts for ``name`` (``model.ranges.all_ranges()``)."""

    rng = all_ranges()[name]
    return float(rng.low), float(rng.high)


def unit_of(name: str) -> str:
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


@dataclass(frozen=True)
class FitParameter:
    """One fitted coordinate."""

    name: str
    prior: float
    transform: str  # log / neglog / linear
    lower: float  # bounds in natural units
    upper: float

    def to_x(self, value: float) -> float:
        if self.transform == "log":
            return math.log(value)
        if self.transform == "neglog":
            return math.log(-value)
        return value

    def from_x(self, x: float) -> float:
        if self.transform == "log":
            return math.exp(x)
        if self.transform == "neglog":
            return -math.exp(x)
        return x

    @property
    def x_bounds(self) -> tuple[float, float]:
        a, b = self.to_x(self.lower), self.to_x(self.upper)
        return (min(a, b), max(a, b))

    @property
    def prior_dx(self) -> float:
        """Prior uncertainty in x (sensitivity scaling)."""
        return PRIOR_DX.get(self.name, PRIOR_DX_LOG_DEFAULT)

    @property
    def unit(self) -> str:
        return unit_of(self.name)


def fit_parameter(name: str, prior: PatientParams | dict[str, Any]) -> FitParameter:
    """The fitted coordinate of ``name`` around its prior value."""
    flat = prior if isinstance(prior, dict) else to_flat_dict(prior)
    value = float(flat[name])
    lo, hi = declared_range(name)
    eps = 1e-6 * max(abs(value), 1e-3)
    if name in LINEAR_BOX:
        box = LINEAR_BOX[name]
        return FitParameter(name, value, "linear", max(lo, value - box), min(hi, value + box))
    if value > 0.0:
        lower, upper = max(lo + eps, value / BOX_FACTOR), min(hi - eps, value * BOX_FACTOR)
        if name == "breathing.rate_br_min":
            lower, upper = max(lo, value / 3.0), min(hi, value * 3.0)
        return FitParameter(name, value, "log", lower, upper)
    if value < 0.0:
        lower, upper = max(lo, value * BOX_FACTOR), min(hi - eps, value / BOX_FACTOR)
        return FitParameter(name, value, "neglog", lower, upper)
    raise ValueError(f"parameter {name} has prior 0 and no linear box")


def offset_parameter(guess_s: float, period_s: float) -> FitParameter:
    """The time offset: model time = recording time + offset, within half a breath."""
    return FitParameter(OFFSET, guess_s, "linear", guess_s - 0.5 * period_s,
                        guess_s + 0.5 * period_s)
