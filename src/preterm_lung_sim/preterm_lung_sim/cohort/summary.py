"""Cohort summary: survival with censoring, TTF quantiles, Sobol indices.

* **Survival** S(t), the fraction of an arm's patients not yet failed at t,
  is the Kaplan-Meier estimate (:func:`.survival.kaplan_meier`, the
  project's one): a patient without failure by its horizon is censored there
  (leaves the risk set without a failure). With one common horizon this is
  the plain fraction not failed before the horizon, and it is undefined
  after it.
* **Quantile** q of TTF: the first time S(t) <= 1 - q; if the survival curve
  never falls that far before the horizon the quantile is only known to be
  "> horizon" (reported as null with ``censored: true``).
* **Sobol indices** (Saltelli designs only; SALib ``sobol.analyze``, first
  and total order, bootstrap 95% intervals) of TTF in hours. A censored
  patient enters with TTF = its horizon (a lower bound), so with censored
  rows the indices describe min(TTF, horizon); the fraction censored is
  reported beside them. Rows that are not ``ok`` have no TTF: the indices are
  then not computed (the design needs every point).

* **Paired comparison** (cohorts with several arms): every sampled infant
  runs in every arm, so each arm is compared infant by infant with the first
  (:func:`paired_comparison`).

Rows with status other than ``ok`` (inadmissible parameters, solver errors)
are counted and excluded from survival and quantiles.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pandas as pd

from .sampling import salib_problem
from .spec import CohortSpec
from .survival import kaplan_meier

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def _finite(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def arm_summary(rows: pd.DataFrame, horizon_s: float) -> dict[str, Any]:
    """Counts, TTF quantiles and the survival curve of one arm."""
    ok = rows[rows["status"] == "ok"]
    t_obs = ok["observed_s"].to_numpy(dtype=float)
    failed = ok["failed"].to_numpy(dtype=bool)
    km = kaplan_meier(t_obs, failed)
    quantiles = {}
    for q in QUANTILES:
        value = km.quantile(q)
        quantiles[f"q{round(q * 100):02d}"] = {
            "ttf_hours": None if value is None else value / 3600.0,
            "censored": value is None,
        }
    ttf_h = ok.loc[ok["failed"], "ttf_s"].to_numpy(dtype=float) / 3600.0
    cpap = ok["cpap_start_s"].to_numpy(dtype=float)
    return {
        "rows": len(rows),
        "ok": len(ok),
        "failed": int(failed.sum()),
        "censored": int((~failed).sum()),
        "not_ok": {str(k): int(v) for k, v in rows.loc[rows["status"] != "ok", "status"]
                   .value_counts().items()},
        "horizon_hours": horizon_s / 3600.0,
        "ttf_quantiles": quantiles,
        "ttf_failed_mean_hours": _finite(float(ttf_h.mean())) if len(ttf_h) else None,
        "fraction_failed_by_horizon": (float(failed.mean()) if len(ok) else None),
        "cpap_started": int(np.isfinite(cpap).sum()),
        "survival": {"t_hours": (km.t / 3600.0).tolist(), "surviving": km.surviving.tolist()},
        "wall_s_per_patient_mean": _finite(float(rows["wall_s"].mean())) if len(rows) else None,
    }


def sobol_indices(spec: CohortSpec, rows: pd.DataFrame) -> dict[str, Any]:
    """First/total-order Sobol indices of TTF (h) per arm of a Saltelli cohort."""
    from SALib.analyze import sobol

    problem = salib_problem(spec)
    out: dict[str, Any] = {}
    for arm in spec.arms:
        part = rows[rows["arm"] == arm.name].sort_values("sample_index")
        entry: dict[str, Any] = {"output": "ttf_hours (censored at the horizon)"}
        if len(part) != spec.patients or (part["status"] != "ok").any():
            missing = spec.patients - int((part["status"] == "ok").sum())
            entry["error"] = (f"{missing} of {spec.patients} design points have no TTF "
                              "(missing or not ok); Sobol indices need every point")
            out[arm.name] = entry
            continue
        y = np.where(part["failed"], part["ttf_s"], part["horizon_s"]).astype(float) / 3600.0
        entry["fraction_censored"] = float((~part["failed"].to_numpy(dtype=bool)).mean())
        if float(np.var(y)) == 0.0:
            entry["error"] = "TTF is the same for every design point (no variance)"
            out[arm.name] = entry
            continue
        res = sobol.analyze(problem, y, calc_second_order=False, num_resamples=200,
                            conf_level=0.95, seed=spec.seed)
        entry["parameters"] = {
            name: {"S1": float(res["S1"][i]), "S1_conf": float(res["S1_conf"][i]),
                   "ST": float(res["ST"][i]), "ST_conf": float(res["ST_conf"][i])}
            for i, name in enumerate(problem["names"])
        }
        entry["dominant"] = max(entry["parameters"],
                                key=lambda n: entry["parameters"][n]["ST"])
        out[arm.name] = entry
    return out


def paired_comparison(ref: pd.DataFrame, other: pd.DataFrame) -> dict[str, Any]:
    """The same infants (sample index) in two arms: who lasts longer, and by how much.

    With censoring an order is known only when the earlier time is a failure:
    ``longer`` counts infants whose ``other`` time is known to exceed ``ref``'s,
    ``shorter`` the converse, ``undecided`` the rest (both censored, or censored
    before the other arm's failure). ``ttf_ratio`` is other/ref over the
    infants that failed in both arms.
    """
    a = ref[ref["status"] == "ok"].set_index("sample_index")
    b = other[other["status"] == "ok"].set_index("sample_index")
    common = a.index.intersection(b.index)
    a, b = a.loc[common], b.loc[common]
    ta, tb = a["observed_s"].to_numpy(float), b["observed_s"].to_numpy(float)
    fa, fb = a["failed"].to_numpy(bool), b["failed"].to_numpy(bool)
    longer = (fa & (tb > ta)) | (fa & ~fb & (tb >= ta))
    shorter = (fb & (ta > tb)) | (fb & ~fa & (ta >= tb))
    both = fa & fb
    ratio = tb[both] / ta[both]
    return {
        "pairs": len(common),
        "longer": int(longer.sum()),
        "shorter": int(shorter.sum()),
        "undecided": int(len(common) - longer.sum() - shorter.sum()),
        "both_failed": int(both.sum()),
        "ttf_ratio_median": float(np.median(ratio)) if len(ratio) else None,
        "ttf_ratio_q05": float(np.quantile(ratio, 0.05)) if len(ratio) else None,
        "ttf_ratio_q95": float(np.quantile(ratio, 0.95)) if len(ratio) else None,
    }


def summarise(spec: CohortSpec, rows: pd.DataFrame) -> dict[str, Any]:
    """The ``summary.json`` object of a cohort."""
    arms = {}
    for arm in spec.arms:
        arms[arm.name] = {"description": arm.describe(),
                          **arm_summary(rows[rows["arm"] == arm.name], arm.max_hours * 3600.0)}
    summary: dict[str, Any] = {
        "cohort": spec.name,
        "source": spec.source,
        "fingerprint": spec.fingerprint(),
        "sampler": spec.sampler,
        "seed": spec.seed,
        "patients_per_arm": spec.patients,
        "rows_expected": spec.n_rows,
        "rows_found": len(rows),
        "complete": len(rows) == spec.n_rows,
        "parameters": {n: d.describe() for n, d in spec.distributions.items()},
        "arms": arms,
    }
    if len(spec.arms) > 1:
        ref = spec.arms[0].name
        summary["paired"] = {
            f"{arm.name} vs {ref}": paired_comparison(rows[rows["arm"] == ref],
                                                      rows[rows["arm"] == arm.name])
            for arm in spec.arms[1:]}
    if spec.sampler == "saltelli":
        summary["sobol"] = sobol_indices(spec, rows)
    return summary
