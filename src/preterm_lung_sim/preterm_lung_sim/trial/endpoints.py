"""Endpoints of a population trial (pandas rows in, JSON-safe dicts out).

Primary: time to failure (TTF), censored at the horizon.

* Kaplan-Meier per arm (the project's one, :mod:`preterm_lung_sim.cohort.survival`,
  on statsmodels), 95% pointwise bands on the log(-log) scale from its
  Greenwood standard error; median TTF (first time S <= 1/2) with its
  interval (statsmodels ``quantile_ci``).
* Restricted mean survival time (RMST) at the horizon: the area under the KM
  curve up to it, with the Greenwood-type variance
  ``sum_i A_i^2 d_i / (n_i (n_i - d_i))`` (A_i = the area from event time t_i
  to the horizon) and a normal 95% interval
  (:meth:`~preterm_lung_sim.cohort.survival.KaplanMeier.restricted_mean`).
* Against the reference arm: the log-rank test (``survdiff``) and a Cox
  hazard ratio of the arm vs the reference (``PHReg``, Efron ties) with 95% CI.
* Paired, per infant (same sample index in both arms): who lasts longer
  (:func:`preterm_lung_sim.cohort.summary.paired_comparison`), the TTF ratio
  over the infants that failed in both arms (geometric mean with a t-interval
  on the log ratios), and the RMST-style difference min(TTF, horizon).

Secondary (means per arm over ok rows): pressure-time product, time above
8 cmH2O, time to first CPAP, command changes, imposed work of breathing
(device arms).  Rows whose status is not ``ok`` are counted, never scored.

Why statsmodels and not lifelines: see :mod:`preterm_lung_sim.cohort.survival`.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import pandas as pd
from scipy import stats

from preterm_lung_sim.cohort.summary import paired_comparison
from preterm_lung_sim.cohort.survival import Z95, kaplan_meier

SECONDARY = ("pressure_time_product_cmh2o_h", "time_above_8_cmh2o_s", "cpap_start_s",
             "cpap_mean_cmh2o", "cpap_max_cmh2o", "command_changes", "imposed_wob_mj_per_min",
             "leak_l_min_mean")


def _f(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def km_endpoint(time_h: np.ndarray, failed: np.ndarray) -> dict[str, Any]:
    """The KM endpoint of one arm (hours): steps with 95% bands, median with its interval."""
    km = kaplan_meier(time_h, failed)
    return {"t_h": km.t.tolist(), "surviving": km.surviving.tolist(),
            "lower": km.lower.tolist(), "upper": km.upper.tolist(),
            "median_h": km.quantile(0.5), "median_ci_h": list(km.median_ci)}


def rmst(time_h: np.ndarray, failed: np.ndarray, tau_h: float) -> dict[str, float | None]:
    """Restricted mean survival time up to ``tau_h`` with its 95% interval (hours)."""
    if len(time_h) == 0:
        return {"rmst_h": None, "se_h": None, "lower_h": None, "upper_h": None}
    r = kaplan_meier(time_h, failed).restricted_mean(tau_h)
    return {"rmst_h": r.value, "se_h": r.se, "lower_h": r.lower, "upper_h": r.upper}


def compare(ref: pd.DataFrame, arm: pd.DataFrame) -> dict[str, Any]:
    """Log-rank and Cox hazard ratio of ``arm`` against ``ref`` (ok rows, hours)."""

    from statsmodels.duration.hazard_regression import PHReg
    from statsmodels.duration.survfunc import survdiff

    t = np.concatenate([ref["observed_s"].to_numpy(float), arm["observed_s"].to_numpy(float)])
    e = np.concatenate([ref["failed"].to_numpy(bool), arm["failed"].to_numpy(bool)])
    g = np.concatenate([np.zeros(len(ref)), np.ones(len(arm))])
    out: dict[str, Any] = {"logrank_chi2": None, "logrank_p": None, "hazard_ratio": None,
                           "hazard_ratio_ci": [None, None], "cox_p": None}
    if len(ref) == 0 or len(arm) == 0 or not e.any():
        return out
    try:
        chi2, p = survdiff(t / 3600.0, e.astype(float), g)
        out["logrank_chi2"], out["logrank_p"] = _f(chi2), _f(p)
    except Exception:  # noqa: BLE001 - degenerate data
        pass
    if not ref["failed"].any() and not arm["failed"].any():
        return out
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit = PHReg(t / 3600.0, g[:, None], status=e.astype(float),
                        ties="efron").fit(disp=False)
        beta, se = float(fit.params[0]), float(fit.bse[0])
        both_have_events = bool(ref["failed"].any() and arm["failed"].any())
        if both_have_events and math.isfinite(beta) and math.isfinite(se):
            out["hazard_ratio"] = math.exp(beta)
            out["hazard_ratio_ci"] = [math.exp(beta - Z95 * se), math.exp(beta + Z95 * se)]
            out["cox_p"] = _f(fit.pvalues[0])
    except Exception:  # noqa: BLE001 - no convergence (e.g. no events in one arm)
        pass
    return out


def paired(ref: pd.DataFrame, arm: pd.DataFrame, horizon_s: float) -> dict[str, Any]:
    """Per-infant comparison (same sample index): order counts, TTF ratio, difference."""

    out: dict[str, Any] = dict(paired_comparison(ref, arm))
    a = ref.set_index("sample_index")
    b = arm.set_index("sample_index")
    common = a.index.intersection(b.index)
    a, b = a.loc[common], b.loc[common]
    both = a["failed"].to_numpy(bool) & b["failed"].to_numpy(bool)
    ratio = b["observed_s"].to_numpy(float)[both] / a["observed_s"].to_numpy(float)[both]
    out["ttf_ratio_geomean"] = out["ttf_ratio_ci"] = None
    if len(ratio) >= 2:
        logs = np.log(ratio)
        m, s = float(np.mean(logs)), float(np.std(logs, ddof=1))
        q = float(stats.t.ppf(0.975, len(logs) - 1)) * s / math.sqrt(len(logs))
        out["ttf_ratio_geomean"] = math.exp(m)
        out["ttf_ratio_ci"] = [math.exp(m - q), math.exp(m + q)]
    diff = (np.minimum(b["observed_s"].to_numpy(float), horizon_s)
            - np.minimum(a["observed_s"].to_numpy(float), horizon_s)) / 3600.0
    out["restricted_difference_mean_h"] = _f(np.mean(diff)) if len(diff) else None
    out["per_infant"] = {"sample_index": [int(i) for i in common],
                         "difference_h": [float(x) for x in diff]}
    return out


def arm_endpoints(rows: pd.DataFrame, horizon_s: float) -> dict[str, Any]:
    """Counts, KM, RMST and secondary endpoints of one arm."""
    ok = rows[rows["status"] == "ok"]
    t_h = ok["observed_s"].to_numpy(float) / 3600.0
    e = ok["failed"].to_numpy(bool)
    out: dict[str, Any] = {
        "rows": int(len(rows)), "ok": int(len(ok)), "failed": int(e.sum()),
        "censored": int((~e).sum()),
        "not_ok": {str(k): int(v) for k, v in
                   rows.loc[rows["status"] != "ok", "status"].value_counts().items()},
        "observation": sorted(set(rows["observation"].astype(str))) if len(rows) else [],
        "kaplan_meier": km_endpoint(t_h, e),
        "rmst": rmst(t_h, e, horizon_s / 3600.0),
    }
    sec: dict[str, Any] = {}
    for key in SECONDARY:
        if key in ok:
            v = ok[key].to_numpy(float)
            v = v[np.isfinite(v)]
            sec[key] = {"mean": _f(np.mean(v)) if len(v) else None,
                        "median": _f(np.median(v)) if len(v) else None, "n": int(len(v))}
    sec["safety_rows_above_8_cmh2o"] = int(np.sum(ok["time_above_8_cmh2o_s"].to_numpy(float)
                                                  > 0)) if len(ok) else 0
    out["secondary"] = sec
    return out


def summarise(rows: pd.DataFrame, arms: list[str], reference: str, horizon_s: float,
              ) -> dict[str, Any]:
    """Every arm's endpoints and each arm against ``reference``."""
    by = {a: rows[rows["arm"] == a] for a in arms}
    ok = {a: r[r["status"] == "ok"] for a, r in by.items()}
    out: dict[str, Any] = {"reference": reference, "horizon_h": horizon_s / 3600.0,
                           "arms": {a: arm_endpoints(by[a], horizon_s) for a in arms},
                           "versus_reference": {}}
    for a in arms:
        if a == reference:
            continue
        entry = compare(ok[reference], ok[a])
        entry["paired"] = paired(ok[reference], ok[a], horizon_s)
        ra = out["arms"][a]["rmst"]["rmst_h"]
        rr = out["arms"][reference]["rmst"]["rmst_h"]
        entry["rmst_difference_h"] = None if ra is None or rr is None else ra - rr
        out["versus_reference"][a] = entry
    return out
