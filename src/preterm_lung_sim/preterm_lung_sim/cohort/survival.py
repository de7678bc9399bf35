"""The project's one Kaplan-Meier: cohorts, population trials and fit forecasts use it.

* :func:`kaplan_meier` -- the product-limit estimate S(t) of a sample of
  times with right censoring (``statsmodels.duration.survfunc.SurvfuncRight``):
  at each distinct failure time t_i, S <- S (1 - d_i / n_i) with d_i failures
  among the n_i still at risk; a time without failure (censored, e.g. no
  failure by the horizon) leaves the risk set without a failure. Pointwise
  95% bands on the log(-log) scale from the Greenwood standard error; the
  median's 95% interval by statsmodels ``quantile_ci`` (Brookmeyer-Crowley,
  cloglog).
* :meth:`KaplanMeier.quantile` -- the first time S(t) <= 1 - q (the
  convention of lifelines and of Kaplan-Meier tables; None: never reached,
  "> horizon").
* :meth:`KaplanMeier.restricted_mean` -- restricted mean survival time (RMST)
  up to tau: the area under S, with the Greenwood-type variance
  ``sum_i A_i^2 d_i / (n_i (n_i - d_i))`` (A_i = the area from t_i to tau)
  and a normal 95% interval.

Times are in any unit; the results are in the same unit.

Why statsmodels and not lifelines (the issue's first suggestion):
lifelines 0.30.3 pins pandas < 3 and would downgrade this environment's
pandas 3.1; statsmodels 0.15 has the Kaplan-Meier, the log-rank test and Cox
regression and works with it. It is imported when a curve is estimated (about
3 s of start-up, docs/architecture.md "Imports").
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from dataclasses import dataclass

import numpy as np

Z95 = 1.959963984540054


@dataclass(frozen=True)
class RestrictedMean:
    """RMST up to ``tau`` with its standard error and normal 95% interval."""

    value: float
    se: float
    lower: float
    upper: float


@dataclass(frozen=True)
class KaplanMeier:
    """KM steps from (0, 1): S(t) = ``surviving[i]`` on [``t[i]``, ``t[i + 1]``).

    ``t`` is 0 and then every distinct failure time; ``at_risk[i]`` and
    ``failures[i]`` are n_i and d_i at ``t[i]`` (index 0: the whole sample, no
    failure); ``lower``/``upper`` the pointwise 95% band.
    """

    t: np.ndarray
    surviving: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    at_risk: np.ndarray
    failures: np.ndarray
    median_ci: tuple[float | None, float | None] = (None, None)

    def quantile(self, q: float) -> float | None:
        """First time S(t) <= 1 - q; None if the curve never falls that far."""
        hit = np.nonzero(self.surviving <= 1.0 - q + 1e-12)[0]
        return float(self.t[hit[0]]) if len(hit) else None

    def restricted_mean(self, tau: float) -> RestrictedMean:
        """The area under S up to ``tau`` and its Greenwood-type 95% interval."""
        keep = (self.t[1:] <= tau)
        times = self.t[1:][keep]
        levels = np.concatenate([[1.0], self.surviving[1:][keep]])
        edges = np.concatenate([[0.0], times, [tau]])
        areas = np.diff(edges) * levels
        value = float(np.sum(areas))
        var = 0.0
        for i, (n, d) in enumerate(zip(self.at_risk[1:][keep], self.failures[1:][keep],
                                       strict=True)):
            if n > d:
                a_i = float(np.sum(areas[i + 1:]))  # area from t_i to tau
                var += a_i * a_i * float(d) / (float(n) * float(n - d))
        se = math.sqrt(var)
        return RestrictedMean(value, se, value - Z95 * se, value + Z95 * se)


def _finite(x: object) -> float | None:
    try:
        v = float(x)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def kaplan_meier(time: np.ndarray, failed: np.ndarray) -> KaplanMeier:
    """The Kaplan-Meier estimate of ``time`` (failure or censoring) and ``failed``."""
    from statsmodels.duration.survfunc import SurvfuncRight

    t = np.asarray(time, float)
    e = np.asarray(failed, bool)
    one = np.ones(1)
    if not e.any():  # no failure (or no row): S = 1 throughout
        return KaplanMeier(np.zeros(1), one, one, one, np.array([len(t)]), np.zeros(1, int))
    sf = SurvfuncRight(t, e.astype(float))
    s = np.asarray(sf.surv_prob, float)
    se = np.asarray(sf.surv_prob_se, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        loglog = np.log(-np.log(s))
        width = Z95 * se / (s * np.abs(np.log(s)))
        lo = np.exp(-np.exp(loglog + width))
        hi = np.exp(-np.exp(loglog - width))
    lo = np.where(np.isfinite(lo), lo, 0.0)
    hi = np.where(np.isfinite(hi), hi, 1.0)
    km = KaplanMeier(
        t=np.concatenate([[0.0], np.asarray(sf.surv_times, float)]),
        surviving=np.concatenate([one, s]), lower=np.concatenate([one, lo]),
        upper=np.concatenate([one, hi]),
        at_risk=np.concatenate([[len(t)], np.asarray(sf.n_risk, int)]),
        failures=np.concatenate([[0], np.asarray(sf.n_events, float).round().astype(int)]))
    if km.quantile(0.5) is None:
        return km
    try:
        with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
            warnings.simplefilter("ignore")
            lo_q, hi_q = sf.quantile_ci(0.5)
    except Exception:  # noqa: BLE001 - no interval when there are too few failures
        return km
    return dataclasses.replace(km, median_ci=(_finite(lo_q), _finite(hi_q)))
