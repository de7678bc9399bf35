"""Population trial report: summary.json, report.md and a self-contained report.html.

Plots (matplotlib, Agg; embedded as base64 PNG in the HTML):

* survival: Kaplan-Meier per arm with its 95% band, horizon marked;
* paired: per infant, the arm's min(TTF, horizon) against the reference's
  (above the diagonal = the infant lasted longer under the arm);
* cost vs gain: one point per infant and arm, pressure-time product against
  the time gained over the reference (a control-variability grid in the
  spirit of CVGA: upper left = more time for little pressure).
"""

from __future__ import annotations

import base64
import html
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from preterm_lung_sim.cohort.report import pyplot

from . import endpoints


def _survival(summary: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    horizon = summary["horizon_h"]
    for name, arm in summary["arms"].items():
        km = arm["kaplan_meier"]
        t = np.asarray([*km["t_h"], horizon])
        line = ax.step(t, [*km["surviving"], km["surviving"][-1]], where="post",
                       label=f"{name} (n = {arm['ok']}, {arm['censored']} censored)")
        ax.fill_between(t, [*km["lower"], km["lower"][-1]], [*km["upper"], km["upper"][-1]],
                        step="post", alpha=0.15, color=line[0].get_color())
    ax.axvline(horizon, color="0.6", lw=0.8, ls="--")
    ax.set_xlabel("time (h)")
    ax.set_ylabel("fraction not yet failed")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Kaplan-Meier with 95% bands (failure = 90% volume loss)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pairs(rows: pd.DataFrame, arms: list[str], ref: str
           ) -> list[tuple[str, pd.DataFrame, pd.DataFrame]]:
    """(arm, reference rows, arm rows) of every other arm, on the infants both ran (ok)."""
    ok = rows[rows["status"] == "ok"]
    r = ok[ok["arm"] == ref].set_index("sample_index")
    out = []
    for a in arms:
        if a != ref:
            b = ok[ok["arm"] == a].set_index("sample_index")
            common = r.index.intersection(b.index)
            out.append((a, r.loc[common], b.loc[common]))
    return out


def _paired(rows: pd.DataFrame, arms: list[str], ref: str, horizon_s: float, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 5))
    for a, r, b in _pairs(rows, arms, ref):
        x = np.minimum(r["observed_s"].to_numpy(float), horizon_s) / 3600.0
        y = np.minimum(b["observed_s"].to_numpy(float), horizon_s) / 3600.0
        ax.scatter(x, y, s=10, alpha=0.7, label=a)
    h = horizon_s / 3600.0
    ax.plot([0, h], [0, h], color="0.5", lw=0.8)
    ax.set_xlabel(f"{ref}: min(TTF, horizon) (h)")
    ax.set_ylabel("arm: min(TTF, horizon) (h)")
    ax.set_title("paired: each point one infant")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _cost_gain(rows: pd.DataFrame, arms: list[str], ref: str, horizon_s: float,
               path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    for a, r, b in _pairs(rows, arms, ref):
        gain = (np.minimum(b["observed_s"].to_numpy(float), horizon_s)
                - np.minimum(r["observed_s"].to_numpy(float), horizon_s)) / 3600.0
        ax.scatter(b["pressure_time_product_cmh2o_h"], gain, s=10, alpha=0.7, label=a)
    ax.axhline(0.0, color="0.5", lw=0.8)
    ax.set_xlabel("pressure-time product (cmH2O h)")
    ax.set_ylabel(f"time gained over {ref} (h, censored at the horizon)")
    ax.set_title("cost vs gain, one point per infant")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


def endpoint_table(summary: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """The endpoint table (header, rows) shared by report.md and report.html."""
    header = ["arm", "obs", "n ok", "failed", "KM median h [95% CI]", "RMST h [95% CI]",
              "HR vs ref [95% CI]", "log-rank p", "paired longer/shorter/undecided",
              "TTF ratio (both failed) [95% CI]", "PTP cmH2O h", "time > 8 s", "WOB mJ/min"]
    out = []
    for name, arm in summary["arms"].items():
        km, rm = arm["kaplan_meier"], arm["rmst"]
        vs = summary["versus_reference"].get(name, {})
        pr = vs.get("paired", {})
        sec = arm["secondary"]
        ci = km["median_ci_h"]
        out.append([
            name, "/".join(arm["observation"]), str(arm["ok"]), str(arm["failed"]),
            f"{_fmt(km['median_h'])} [{_fmt(ci[0])}, {_fmt(ci[1])}]",
            f"{_fmt(rm['rmst_h'])} [{_fmt(rm['lower_h'])}, {_fmt(rm['upper_h'])}]",
            "ref" if not vs else f"{_fmt(vs['hazard_ratio'])} [{_fmt(vs['hazard_ratio_ci'][0])}, "
            f"{_fmt(vs['hazard_ratio_ci'][1])}]",
            "" if not vs else _fmt(vs["logrank_p"]),
            "" if not pr else f"{pr['longer']}/{pr['shorter']}/{pr['undecided']}",
            "" if not pr else f"{_fmt(pr['ttf_ratio_geomean'])} "
            f"[{_fmt((pr['ttf_ratio_ci'] or [None, None])[0])}, "
            f"{_fmt((pr['ttf_ratio_ci'] or [None, None])[1])}]",
            _fmt(sec.get("pressure_time_product_cmh2o_h", {}).get("mean")),
            _fmt(sec.get("time_above_8_cmh2o_s", {}).get("mean")),
            _fmt(sec.get("imposed_wob_mj_per_min", {}).get("mean")),
        ])
    return header, out


def write_population_report(out: Path, spec: Any, rows: pd.DataFrame) -> dict[str, Any]:
    """summary.json, report.md, report.html and the PNGs; returns the summary."""
    arms = [a.label for a in spec.arms]
    ref = next((a.label for a in spec.arms if a.reference and a.label == "threshold"),
               next((a.label for a in spec.arms if a.reference), arms[0]))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        summary = endpoints.summarise(rows, arms, ref, spec.horizon_s)
    summary.update({
        "trial": spec.as_dict(), "fingerprint": spec.fingerprint(),
        "rows_expected": spec.n_rows, "rows_found": int(len(rows)),
        "complete": int(len(rows)) == spec.n_rows,
        "seeds": {"cohort_seed": spec.cohort.seed,
                  "infant_seed": "sha256('<cohort seed>:<sample index>')[:4] & 0x7fffffff"},
        "model": {"base": spec.cohort.arms[0].describe(),
                  "cpap_trigger": "off (the arm's controller decides)"},
    })
    plots = {"survival": out / "survival.png", "paired": out / "paired.png",
             "cost_gain": out / "cost_gain.png"}
    _survival(summary, plots["survival"])
    _paired(rows, arms, ref, spec.horizon_s, plots["paired"])
    _cost_gain(rows, arms, ref, spec.horizon_s, plots["cost_gain"])
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False,
                                                 default=str) + "\n")
    header, table = endpoint_table(summary)
    md = [f"# Population trial: {spec.cohort.name}", "",
          f"{spec.patients} infants x {len(arms)} arms, horizon {spec.horizon_s / 3600:g} h, "
          f"reference `{ref}`; base {summary['model']['base']} (CPAP trigger off); "
          f"rows {len(rows)} of {spec.n_rows}.", "",
          "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(r) + " |" for r in table]
    md += ["", "Arms:"] + [f"* `{a.label}`: {a.policy or ' '.join(a.command)} "
                           f"{dict(a.params) or ''} (observation {a.observation})"
                           for a in spec.arms]
    md += ["", f"Seeds: cohort seed {spec.cohort.seed}; each infant's seed = "
               f"{summary['seeds']['infant_seed']} (the same in every arm; column `seed`).",
           "", "![survival](survival.png)", "", "![paired](paired.png)", "",
           "![cost vs gain](cost_gain.png)", ""]
    (out / "report.md").write_text("\n".join(md))
    body = [f"<h1>Population trial: {html.escape(spec.cohort.name)}</h1>",
            f"<p>{html.escape(md[2])}</p>", "<table border=1 cellspacing=0 cellpadding=3>",
            "<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>"]
    body += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in table]
    body += ["</table><ul>"] + [f"<li>{html.escape(line[2:])}</li>" for line in md
                                if line.startswith("* ")] + ["</ul>"]
    body.append(f"<p>{html.escape(md[-8])}</p>")
    for name, path in plots.items():
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        body.append(f'<p><img alt="{name}" src="data:image/png;base64,{data}"></p>')
    (out / "report.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>population trial</title>"
        "</head><body style='font-family:sans-serif'>" + "\n".join(body) + "</body></html>\n")
    return summary
