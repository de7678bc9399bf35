"""Cohort report: ``summary.json``, ``report.md`` and PNG figures (matplotlib, Agg)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .spec import CohortSpec
from .summary import summarise

MAX_SCATTER_POINTS = 4000


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend (files, no display), loaded when a report
    draws (the reports of cohorts and trials)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_survival(summary: dict[str, Any], path: Path) -> Path:
    """Kaplan-Meier curves of every arm, horizon marked."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, arm in summary["arms"].items():
        t = np.asarray(arm["survival"]["t_hours"] + [arm["horizon_hours"]])
        s = np.asarray(arm["survival"]["surviving"] + [arm["survival"]["surviving"][-1]])
        ax.step(t, s, where="post", label=f"{name} (n = {arm['ok']}, "
                f"{arm['censored']} censored)")
        ax.axvline(arm["horizon_hours"], color="0.7", lw=0.8, ls="--")
    ax.set_xlabel("time (h)")
    ax.set_ylabel("fraction not yet failed")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(f"{summary['cohort']}: survival (failure = 90% volume loss)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_ttf_histogram(rows: pd.DataFrame, spec: CohortSpec, path: Path) -> Path:
    """Histogram of TTF (failed patients) per arm."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    failed = rows[(rows["status"] == "ok") & rows["failed"]]
    if len(failed):
        bins = np.linspace(0.0, float(failed["ttf_s"].max()) / 3600.0 * 1.02, 40)
        for arm in spec.arms:
            ttf = failed.loc[failed["arm"] == arm.name, "ttf_s"].to_numpy() / 3600.0
            if len(ttf):
                ax.hist(ttf, bins=bins, alpha=0.55, label=f"{arm.name} ({len(ttf)} failed)")
        ax.legend(fontsize=8)
    ax.set_xlabel("time to failure (h)")
    ax.set_ylabel("patients")
    ax.set_title(f"{spec.name}: time to failure")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_scatter(rows: pd.DataFrame, spec: CohortSpec, path: Path) -> Path:
    """TTF against each sampled parameter (censored patients at the horizon, hollow)."""
    plt = pyplot()
    names = spec.parameter_names
    cols = min(3, len(names))
    nrows = math.ceil(len(names) / cols)
    fig, axes = plt.subplots(nrows, cols, figsize=(4.2 * cols, 3.2 * nrows), squeeze=False)
    ok = rows[rows["status"] == "ok"]
    if len(ok) > MAX_SCATTER_POINTS:
        ok = ok.sample(MAX_SCATTER_POINTS, random_state=0)
    for k, name in enumerate(names):
        ax = axes[k // cols][k % cols]
        for i, arm in enumerate(spec.arms):
            part = ok[ok["arm"] == arm.name]
            y = part["observed_s"].to_numpy() / 3600.0
            cens = ~part["failed"].to_numpy(dtype=bool)
            color = f"C{i}"
            ax.scatter(part[name][~cens], y[~cens], s=6, color=color, label=arm.name)
            if cens.any():
                ax.scatter(part[name][cens], y[cens], s=10, facecolors="none",
                           edgecolors=color)
        ax.set_xlabel(name)
        ax.set_ylabel("TTF (h)")
        ax.grid(alpha=0.3)
    for k in range(len(names), nrows * cols):
        axes[k // cols][k % cols].axis("off")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{spec.name}: TTF against the sampled parameters (hollow: censored)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_sobol(summary: dict[str, Any], path: Path) -> Path | None:
    """Tornado-style bars of first- and total-order Sobol indices per arm."""
    arms = {k: v for k, v in summary.get("sobol", {}).items() if "parameters" in v}
    if not arms:
        return None
    plt = pyplot()
    fig, axes = plt.subplots(1, len(arms), figsize=(6.5 * len(arms), 0.6 * len(
        next(iter(arms.values()))["parameters"]) + 1.8), squeeze=False)
    for ax, (name, entry) in zip(axes[0], arms.items(), strict=True):
        params = sorted(entry["parameters"].items(), key=lambda kv: kv[1]["ST"])
        labels = [p for p, _ in params]
        y = np.arange(len(params))
        st = [v["ST"] for _, v in params]
        s1 = [v["S1"] for _, v in params]
        ax.barh(y + 0.2, st, height=0.4, xerr=[v["ST_conf"] for _, v in params],
                label="total order S_T", color="C1")
        ax.barh(y - 0.2, s1, height=0.4, xerr=[v["S1_conf"] for _, v in params],
                label="first order S_1", color="C0")
        ax.set_yticks(y, labels, fontsize=8)
        ax.axvline(0, color="k", lw=0.6)
        ax.set_xlabel("Sobol index of TTF")
        ax.set_title(f"{name} ({entry['fraction_censored']:.0%} censored)", fontsize=9)
        ax.legend(fontsize=8, loc="lower right")
        ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _h(value: float | None) -> str:
    return "-" if value is None else f"{value:.3g}"


def report_markdown(spec: CohortSpec, summary: dict[str, Any], rows: pd.DataFrame,
                    figures: dict[str, str], run_info: dict[str, Any] | None) -> str:
    lines = [
        f"# Virtual cohort `{spec.name}`",
        "",
        f"From `{spec.source}` (fingerprint `{summary['fingerprint']}`): {spec.patients} "
        f"sampled patients x {len(spec.arms)} arm(s) = {spec.n_rows} rows, sampler "
        f"`{spec.sampler}`, seed {spec.seed}. Rows found: {summary['rows_found']}"
        + ("" if summary["complete"] else " **(incomplete: rerun the same command to "
           "resume)**") + ".",
        "",
        "Time to failure (TTF) = end of the first breath with volume loss >= 0.9; no "
        "failure by the horizon = censored. Survival and quantiles are Kaplan-Meier "
        "estimates; a quantile the curve does not reach before the horizon reads "
        "`> horizon`.",
        "",
        "## Sampled parameters",
        "",
        "| parameter | distribution |",
        "|---|---|",
        *(f"| `{n}` | {d} |" for n, d in summary["parameters"].items()),
        "",
        "## Arms",
        "",
        "| arm | base | ok | failed | censored | not ok | q05 | q25 | median | q75 | q95 "
        "(TTF h) | CPAP started |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name, arm in summary["arms"].items():
        q = arm["ttf_quantiles"]

        def cell(key: str, arm: dict[str, Any] = arm, q: dict[str, Any] = q) -> str:
            return (f"> {arm['horizon_hours']:g}" if q[key]["censored"]
                    else _h(q[key]["ttf_hours"]))

        not_ok = ", ".join(f"{k} {v}" for k, v in arm["not_ok"].items()) or "0"
        lines.append(f"| {name} | {arm['description']} | {arm['ok']} | {arm['failed']} | "
                     f"{arm['censored']} | {not_ok} | {cell('q05')} | {cell('q25')} | "
                     f"{cell('q50')} | {cell('q75')} | {cell('q95')} | "
                     f"{arm['cpap_started']} |")
    lines += ["", f"![survival]({figures['survival']})", "",
              f"![TTF histogram]({figures['histogram']})", ""]
    if "scatter" in figures:
        lines += [f"![TTF against parameters]({figures['scatter']})", ""]
    if "paired" in summary:
        lines += ["## The same infants across arms", "",
                  "Each sampled infant runs in every arm; against the first arm, per infant "
                  "(with censoring, an order is known only when the earlier time is a "
                  "failure):", "",
                  "| comparison | pairs | lasts longer | shorter | undecided | TTF ratio "
                  "median [q05, q95] (both failed) |", "|---|---|---|---|---|---|"]
        for name, c in summary["paired"].items():
            ratio = ("-" if c["ttf_ratio_median"] is None else
                     f"{c['ttf_ratio_median']:.3g} [{c['ttf_ratio_q05']:.3g}, "
                     f"{c['ttf_ratio_q95']:.3g}] (n = {c['both_failed']})")
            lines.append(f"| {name} | {c['pairs']} | {c['longer']} | {c['shorter']} | "
                         f"{c['undecided']} | {ratio} |")
        lines.append("")
    if "sobol" in summary:
        lines += ["## Sobol indices of TTF", "",
                  "Saltelli design (SALib, first and total order, 95% bootstrap intervals); "
                  "censored patients enter at the horizon.", ""]
        for name, entry in summary["sobol"].items():
            if "parameters" not in entry:
                lines += [f"- **{name}**: not computed: {entry['error']}", ""]
                continue
            lines += [f"**{name}** (dominant: `{entry['dominant']}`, "
                      f"{entry['fraction_censored']:.0%} censored)", "",
                      "| parameter | S_1 | +- | S_T | +- |", "|---|---|---|---|---|"]
            for pname, v in sorted(entry["parameters"].items(), key=lambda kv: -kv[1]["ST"]):
                lines.append(f"| `{pname}` | {v['S1']:.3f} | {v['S1_conf']:.3f} | "
                             f"{v['ST']:.3f} | {v['ST_conf']:.3f} |")
            lines.append("")
        if "sobol_png" in figures:
            lines += [f"![Sobol indices]({figures['sobol_png']})", ""]
    bad = rows[rows["status"] != "ok"]
    if len(bad):
        lines += ["## Patients without a result", "",
                  f"{len(bad)} row(s); first {min(len(bad), 10)}:", "",
                  "| patient_id | arm | status | message |", "|---|---|---|---|"]
        for _, r in bad.head(10).iterrows():
            lines.append(f"| {r['patient_id']} | {r['arm']} | {r['status']} | "
                         f"{str(r['message']).replace('|', '/')} |")
        lines.append("")
    if run_info:
        lines += ["## Run", "", *(f"- {k}: {v}" for k, v in run_info.items()), ""]
    lines += ["Rows: `results.parquet` (and the per-batch parts in `results/`); numbers: "
              "`summary.json`.", ""]
    return "\n".join(lines)


def _json_safe(obj: Any) -> Any:
    """NaN/inf -> None (JSON has no NaN), recursively."""
    if isinstance(obj, dict):
        return {k: _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_report(spec: CohortSpec, rows: pd.DataFrame, out: Path,
                 run_info: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write summary.json, report.md and the PNGs into ``out``; return the summary."""
    summary = summarise(spec, rows)
    figures = {"survival": plot_survival(summary, out / "survival.png").name,
               "histogram": plot_ttf_histogram(rows, spec, out / "ttf_histogram.png").name}
    if spec.parameter_names and len(rows):
        figures["scatter"] = plot_scatter(rows, spec, out / "ttf_vs_parameters.png").name
    sobol_png = plot_sobol(summary, out / "sobol_indices.png")
    if sobol_png is not None:
        figures["sobol_png"] = sobol_png.name
    summary["figures"] = figures
    if run_info:
        summary["run"] = run_info
    summary = _json_safe(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False))
    (out / "report.md").write_text(report_markdown(spec, summary, rows, figures, run_info))
    return summary
