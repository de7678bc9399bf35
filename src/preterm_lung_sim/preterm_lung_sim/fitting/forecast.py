"""The fitted infant as a scenario file, and how long it (and infants like it) will last.

:func:`write_scenario` writes the fit as a scenario YAML that
:func:`preterm_lung_sim.interface.scenario.load_scenario` reads (``name``,
``description``, ``horizon_h``, ``parameters``: every value that differs from
the model's defaults), so ``preterm-lung simulate FIT.yaml`` runs the twin.

:func:`forecast` samples a cohort around the fit and runs every infant under
every policy to failure (90% volume loss) or the horizon as a row of the cohort's
(:func:`preterm_lung_sim.cohort.worker.run_batch`, the function the cohort's Dask
workers run: the one loop, status ``ok`` or ``invalid`` / ``solver_error`` / ``error``
with its reason), in this process with a progress bar, and summarises the time to
failure per policy by Kaplan-Meier (:func:`preterm_lung_sim.cohort.survival.kaplan_meier`,
censoring at the horizon); rows that did not run are counted and their reasons kept.

Sampling (``uncertainty``): ``with-prior`` (default) draws the parameters left
at their prior from their prior uncertainty and the fitted ones from the
linearised posterior given those, x_s = x_hat + G (x_c - x_c0) + e with
e ~ N(0, C_noise) and G the response of the estimates to the fixed ones (the
same linearisation as the report's "with prior" intervals); ``jacobian``
draws only the fitted ones, from N(x_hat, C_noise). Draws are clipped to the
fit bounds. The policies: ``none`` (no CPAP), ``cpap_trigger_F`` (CPAP
5 cmH2O from the first breath with F_rec at EI below F, the model's
``interventions.cpap_trigger_f_rec``), ``cpap_fixed_P`` (CPAP P cmH2O from t = 0,
a scenario event).
"""

from __future__ import annotations

import base64
import io
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from tqdm import tqdm

from preterm_lung_sim.cohort.survival import kaplan_meier
from preterm_lung_sim.cohort.worker import Batch, run_batch
from preterm_lung_sim.interface.scenario import Event
from preterm_lung_sim.model.params import PatientParams, to_flat_dict

from .errors import FitError
from .fit import FitResult
from .parameters import OFFSET

QUANTILES = (0.25, 0.5, 0.75)


@dataclass(frozen=True)
class Policy:
    name: str
    overrides: dict[str, Any]
    events: tuple[Event, ...] = ()


def policies(cpap_trigger: list[float] | None, cpap_fixed: list[float] | None) -> list[Policy]:
    """No CPAP, then each trigger and each fixed CPAP pressure asked for."""
    out = [Policy("none", {})]
    for f in cpap_trigger or []:
        if not 0.0 < f < 1.0:
            raise FitError(f"--cpap-trigger {f:g}: F_rec at EI must lie in (0, 1)")
        out.append(Policy(f"cpap_trigger_{f:g}", {"interventions.cpap_trigger_f_rec": f}))
    for p in cpap_fixed or []:
        if not 0.0 < p <= 30.0:
            raise FitError(f"--cpap-fixed {p:g}: CPAP must lie in (0, 30] cmH2O")
        out.append(Policy(f"cpap_fixed_{p:g}", {},
                          (Event(0.0, "cpap_pressure_cmh2o", float(p)),)))
    return out


def scenario_mapping(res: FitResult, horizon_h: float = 60.0) -> dict[str, Any]:
    """The scenario document of the fitted infant."""
    default = to_flat_dict(PatientParams())
    fitted = to_flat_dict(res.params)
    changed = {k: v for k, v in fitted.items() if v != default[k]}
    names = ", ".join(e.name for e in res.model_estimates)
    return {
        "name": "fitted_infant",
        "description": f"fitted to {res.data.source} ({res.data.duration_s:.0f} s; fitted: "
                       f"{names}; the rest at the prior)",
        "horizon_h": horizon_h,
        "parameters": changed,
    }


def write_scenario(res: FitResult, path: str | Path, horizon_h: float = 60.0) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    text = "# The fitted infant (preterm-lung fit); run it with preterm-lung simulate FILE\n"
    text += yaml.safe_dump(scenario_mapping(res, horizon_h), sort_keys=False)
    out.write_text(text, encoding="utf-8")
    return out


def sample_infants(res: FitResult, n: int, seed: int, uncertainty: str = "with-prior"
                   ) -> list[dict[str, float]]:
    """``n`` parameter sets (flat overrides of the fitted infant) drawn around the fit."""
    assert res.x_hat is not None and res.cov_noise_x is not None
    rng = np.random.default_rng(seed)
    fit_p = res.fitted_params
    keep = [j for j, p in enumerate(fit_p) if p.name != OFFSET]
    x_hat = res.x_hat[keep]
    cov = res.cov_noise_x[np.ix_(keep, keep)]
    cov = 0.5 * (cov + cov.T)
    eig_min = float(np.linalg.eigvalsh(cov).min()) if len(keep) else 0.0
    if eig_min < 0:
        cov = cov + (-eig_min + 1e-15) * np.eye(len(keep))
    out = []
    for _ in range(n):
        x = x_hat + rng.multivariate_normal(np.zeros(len(keep)), cov)
        sample: dict[str, float] = {}
        if uncertainty == "with-prior" and res.fixed_names:
            assert res.fixed_x is not None and res.fixed_dx is not None
            assert res.fixed_gain is not None
            dxc = rng.normal(0.0, res.fixed_dx)
            x = x + res.fixed_gain[keep, :] @ dxc
            for q, prm in enumerate(res.fixed_params):
                if prm.name == OFFSET:
                    continue
                lo, hi = prm.x_bounds
                sample[prm.name] = prm.from_x(float(np.clip(res.fixed_x[q] + dxc[q], lo, hi)))
        for j, k in enumerate(keep):
            prm = fit_p[k]
            lo, hi = prm.x_bounds
            sample[prm.name] = prm.from_x(float(np.clip(x[j], lo, hi)))
        out.append(sample)
    return out


def forecast(res: FitResult, pols: list[Policy], n: int = 50, seed: int = 1,
             max_hours: float = 12.0, uncertainty: str = "with-prior",
             progress: bool = True) -> dict[str, Any]:
    """Run the sampled infants under every policy; Kaplan-Meier TTF per policy.

    Every run is a row of the cohort's (:func:`preterm_lung_sim.cohort.worker.run_batch`,
    one :class:`~preterm_lung_sim.cohort.worker.Batch` per infant and policy: the
    function the cohort's Dask workers run): status ``ok``, or ``invalid`` /
    ``solver_error`` / ``error`` with the reason. Rows that are not ``ok`` have no TTF and
    are left out of the Kaplan-Meier; each policy's summary counts them by status and
    keeps their reasons (``not_run``).
    """

    if uncertainty not in ("with-prior", "jacobian"):
        raise FitError(f"--uncertainty {uncertainty!r}: must be with-prior or jacobian")
    if not (n >= 1 and max_hours > 0 and math.isfinite(max_hours)):
        raise FitError("--infants must be >= 1 and --max-hours a positive number")
    samples = sample_infants(res, n, seed, uncertainty)
    names = tuple(samples[0])
    bar = _bar(n * len(pols), progress)
    runs: dict[str, list[dict[str, Any]]] = {p.name: [] for p in pols}
    for i, sample in enumerate(samples):
        for a, pol in enumerate(pols):
            # the policy's settings join the sampled values, so a setting the sampled infant
            # cannot take is that row's ``invalid``, as in a cohort
            keys = names + tuple(k for k in pol.overrides if k not in sample)
            values = {**sample, **pol.overrides}
            batch = Batch(arm=pol.name, base=res.params, max_hours=max_hours,
                          parameter_names=keys, patient_ids=(a * n + i,), sample_indices=(i,),
                          values=(tuple(float(values[k]) for k in keys),), events=pol.events)
            cols = run_batch(batch)
            runs[pol.name].append({k: v[0] for k, v in cols.items()})
            bar(1)
    bar(0, close=True)
    summary: dict[str, Any] = {"infants": n, "seed": seed, "max_hours": max_hours,
                               "uncertainty": uncertainty, "policies": {}}
    curves: dict[str, Any] = {}
    for pol in pols:
        rows = [r for r in runs[pol.name] if r["status"] == "ok"]
        t = np.array([r["ttf_s"] if r["failed"] else r["observed_s"] for r in rows])
        f = np.array([bool(r["failed"]) for r in rows], dtype=bool)
        km = kaplan_meier(t, f)
        curves[pol.name] = km
        q = {f"{qq:g}": _hours(km.quantile(qq)) for qq in QUANTILES}
        not_ok = [r for r in runs[pol.name] if r["status"] != "ok"]
        by_status: dict[str, int] = {}
        for r in not_ok:
            by_status[r["status"]] = by_status.get(r["status"], 0) + 1
        summary["policies"][pol.name] = {
            "failed": int(f.sum()), "censored": int((~f).sum()),
            "invalid": len(not_ok), "not_run_by_status": by_status,
            "not_run": [{"infant": int(r["sample_index"]), "status": r["status"],
                         "message": r["message"]} for r in not_ok],
            "quantiles_hours": q,
            "median_ci_hours": [_hours(v) for v in km.median_ci],
            "survival": {"t_hours": (km.t / 3600.0).tolist(), "surviving": km.surviving.tolist(),
                         "lower": km.lower.tolist(), "upper": km.upper.tolist()},
            "ttf_hours": [None if r["status"] != "ok" or not r["failed"] else r["ttf_s"] / 3600.0
                          for r in runs[pol.name]],
        }
    summary["curves"] = curves
    return summary


def _hours(t_s: float | None) -> float | None:
    return None if t_s is None else t_s / 3600.0


def plot_survival(summary: dict[str, Any], path: str | Path | None = None) -> str:
    """Kaplan-Meier curves per policy; PNG written to ``path`` and returned as a data URI."""

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    horizon = summary["max_hours"]
    for k, (name, km) in enumerate(summary["curves"].items()):
        t = np.append(km.t / 3600.0, horizon)
        color = f"C{k % 10}"
        ax.step(t, np.append(km.surviving, km.surviving[-1]), where="post", label=name,
                color=color)
        ax.fill_between(t, np.append(km.lower, km.lower[-1]), np.append(km.upper, km.upper[-1]),
                        step="post", color=color, alpha=0.15, lw=0)
    ax.axvline(horizon, color="k", ls=":", lw=0.8)
    ax.set_xlabel("time (h)")
    ax.set_ylabel("fraction not failed")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"Kaplan-Meier (95% band), {summary['infants']} infants sampled around the "
                 "fit", fontsize=10)
    ax.legend(fontsize=8)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    if path is not None:
        Path(path).write_bytes(buf.getvalue())
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _bar(total: int, enabled: bool) -> Callable[..., None]:

    bar = tqdm(total=total, desc="forecast", unit="run", file=sys.stderr,
               disable=not (enabled and sys.stderr.isatty()), leave=False)

    def update(k: int, close: bool = False) -> None:
        if k:
            bar.update(k)
        if close:
            bar.close()

    return update


def summary_json(summary: dict[str, Any]) -> dict[str, Any]:
    """The summary without the numpy curves (for JSON)."""
    return {k: v for k, v in summary.items() if k != "curves"}
