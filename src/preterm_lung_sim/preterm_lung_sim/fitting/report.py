"""The fit report: one self-contained HTML file with the figures embedded (PNG, base64).

Sections: what was fitted and dropped; measured against fitted waveforms and
the residuals; the parameter table (estimate, 95% interval from the Jacobian,
the wider interval that adds the prior uncertainty of the parameters left at
their prior, the profile-likelihood interval, the prior) with the
identifiability of every candidate (rank, delta_msqr, selected or why not);
the correlation matrix; the forecast (Kaplan-Meier per policy) when run.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

import numpy as np

from .fit import FitResult
from .parameters import OFFSET

_STYLE = """
body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:0.9em}
td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#eee} td.l,th.l{text-align:left}
tr.sel{background:#eef7ee} .note{color:#555}
img{max-width:100%}
"""


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _figures(res: FitResult) -> dict[str, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = res.data
    chans = [("flow", d.flow_ml_s, d.flow_ok, "flow (ml/s)")]
    if d.p_es_cmh2o is not None and d.p_es_ok is not None:
        chans.append(("p_es", d.p_es_cmh2o, d.p_es_ok, "P_es (cmH2O)"))
    out: dict[str, str] = {}
    window = d.t_s <= min(d.t_s[-1], d.t_s[0] + 10.0 * d.period_s)
    fig, axes = plt.subplots(2 * len(chans), 1, figsize=(10, 3.2 * len(chans)), sharex=True,
                             squeeze=False)
    for k, (ch, meas, ok, label) in enumerate(chans):
        pred = res.predicted[ch]
        ax = axes[2 * k, 0]
        m = window & ok
        ax.plot(d.t_s[m], meas[m], ".", ms=2, color="0.5", label="measured")
        ax.plot(d.t_s[window], pred[window], "-", color="C0", lw=1.2, label="fitted model")
        ax.set_ylabel(label)
        ax.legend(loc="upper right", fontsize=8)
        ax2 = axes[2 * k + 1, 0]
        ax2.plot(d.t_s[m], (meas - pred)[m], ".", ms=2, color="C3")
        ax2.axhline(0.0, color="k", lw=0.5)
        ax2.set_ylabel(f"residual {label.split()[0]}")
    axes[-1, 0].set_xlabel("time from the first fitted sample (s)")
    fig.suptitle("measured vs fitted (first 10 breaths) and residuals")
    out["waveforms"] = _png(fig)

    fig, axes = plt.subplots(1, len(chans), figsize=(5 * len(chans), 3.2), squeeze=False)
    for k, (ch, meas, ok, label) in enumerate(chans):
        r = (meas - res.predicted[ch])[ok]
        ax = axes[0, k]
        ax.hist(r, bins=60, color="C3", alpha=0.8)
        ax.set_xlabel(f"residual {label}")
        ax.set_title(f"RMS {res.rms[ch]:.3g}, lag-1 autocorrelation {res.rho[ch]:.2f}",
                     fontsize=9)
    out["residuals"] = _png(fig)

    names = [n.split(".")[-1] for n in res.fitted_names]
    fig, ax = plt.subplots(figsize=(1.0 + 0.6 * len(names), 0.8 + 0.6 * len(names)))
    im = ax.imshow(res.correlation, vmin=-1, vmax=1, cmap="RdBu_r")
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    for i in range(len(names)):
        for j in range(len(names)):
            ax.text(j, i, f"{res.correlation[i, j]:.2f}", ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax, shrink=0.8)
    ax.set_title("correlation of the estimates")
    out["correlation"] = _png(fig)

    profiled = [e for e in res.estimates if e.profile_curve]
    if profiled:
        fig, axes = plt.subplots(1, len(profiled), figsize=(4 * len(profiled), 3),
                                 squeeze=False)
        for k, e in enumerate(profiled):
            ax = axes[0, k]
            assert e.profile_curve is not None
            xs, ds = zip(*e.profile_curve, strict=True)
            ax.plot(xs, ds, "o-")
            ax.axhline(3.84, color="k", ls="--", lw=0.8)
            ax.axvline(e.value, color="C0", lw=0.8)
            ax.set_xlabel(f"{e.name.split('.')[-1]} ({e.unit})")
            ax.set_ylabel("delta chi^2")
        fig.suptitle("profile likelihood (dashed: 95%)")
        out["profiles"] = _png(fig)
    return out


def _fmt(v: float | None) -> str:
    if v is None or not np.isfinite(v):
        return "-"
    return f"{v:.4g}"


def write_report(res: FitResult, path: str | Path, forecast: dict[str, Any] | None = None,
                 scenario_path: str | None = None) -> Path:
    """Write the HTML report; return its path."""
    figs = _figures(res)
    d = res.data
    esc = html.escape
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>fit: {esc(d.source)}"
             f"</title><style>{_STYLE}</style></head><body>",
             f"<h1>Fit of {esc(d.source)}</h1>",
             f"<p>{d.duration_s:.1f} s at {d.rate_hz:.4g} Hz, channels: "
             f"{', '.join(d.channels)}; P_ao levels: "
             + ", ".join(f"{lv:g} cmH2O from {t0:.1f} s" for t0, lv in d.p_ao_levels)
             + f"; {res.n_samples} samples fitted, {res.simulations} simulations, "
               f"{res.wall_s:.1f} s.</p>"]
    parts.append("<h2>What was dropped or changed</h2><ul>"
                 + "".join(f"<li>{esc(n)}</li>" for n in d.notes) + "</ul>")
    parts.append(f"<p>Residual RMS: {', '.join(f'{k} {v:.4g}' for k, v in res.rms.items())}; "
                 f"lag-1 autocorrelation: "
                 f"{', '.join(f'{k} {v:.2f}' for k, v in res.rho.items())} (variance "
                 f"inflation x{res.inflation:.2f}); cost at the start "
                 f"{res.cost_prior:.4g}, at the estimate {res.cost:.4g}; optimizer: "
                 f"{esc(str(res.optimizer.get('message')))}</p>")
    if scenario_path:
        parts.append(f"<p>Fitted infant written as scenario <code>{esc(scenario_path)}</code>"
                     "</p>")
    parts.append(f"<h2>Measured vs fitted</h2><img src='{figs['waveforms']}'>"
                 f"<img src='{figs['residuals']}'>")
    parts.append("<h2>Fitted parameters</h2><p class='note'>95% Jacobian interval: from the "
                 "measurement noise, given the parameters left at their prior. With prior: "
                 "adds their prior uncertainty (consider covariance). Profile: profile "
                 "likelihood of the leading parameters.</p><table><tr><th class='l'>parameter"
                 "</th><th>estimate</th><th>95% (Jacobian)</th><th>95% (with prior)</th>"
                 "<th>95% (profile)</th><th>prior</th><th class='l'>unit</th></tr>")
    for e in res.estimates:
        prof = f"{_fmt(e.profile[0])} - {_fmt(e.profile[1])}" if e.profile else "-"
        flag = " (at bound)" if e.at_bound else ""
        parts.append(f"<tr class='sel'><td class='l'>{esc(e.name)}{flag}</td>"
                     f"<td>{_fmt(e.value)}</td><td>{_fmt(e.lower)} - {_fmt(e.upper)}</td>"
                     f"<td>{_fmt(e.lower_total)} - {_fmt(e.upper_total)}</td><td>{prof}</td>"
                     f"<td>{_fmt(e.prior) if e.name != OFFSET else '-'}</td>"
                     f"<td class='l'>{esc(e.unit)}</td></tr>")
    parts.append("</table>")
    parts.append(f"<h2>Identifiability</h2><p class='note'>Brun, Reichert &amp; Kuensch "
                 f"(2001): scaled local sensitivities, ranking by delta_msqr, collinearity "
                 f"index gamma; forward selection with gamma &le; "
                 f"{res.identifiability.to_dict()['gamma_max']} and a standard error below "
                 f"half the prior uncertainty. Collinearity index of the fitted subset: "
                 f"{res.identifiability.gamma_selected:.1f}. Analysis at the estimate would "
                 f"select: {esc(', '.join(res.subset_at_estimate))}.</p><table><tr><th>rank"
                 "</th><th class='l'>parameter</th><th>delta_msqr</th><th>gamma when tried"
                 "</th><th>SE (x)</th><th class='l'>status</th></tr>")
    for r in res.identifiability.ranked:
        cls = " class='sel'" if r.selected else ""
        parts.append(f"<tr{cls}><td>{r.rank}</td><td class='l'>{esc(r.name)}</td>"
                     f"<td>{r.delta_msqr:.4g}</td><td>{_fmt(r.gamma_with)}</td>"
                     f"<td>{_fmt(r.se_x)}</td><td class='l'>"
                     f"{'fitted' if r.selected else 'at prior'}: {esc(r.reason)}</td></tr>")
    parts.append("</table>")
    parts.append(f"<h2>Correlation matrix</h2><img src='{figs['correlation']}'>")
    if "profiles" in figs:
        parts.append(f"<h2>Profile likelihood</h2><img src='{figs['profiles']}'>")
    if forecast is not None:
        parts.append(_forecast_html(forecast))
    parts.append("</body></html>")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("\n".join(parts), encoding="utf-8")
    return out


def _forecast_html(fc: dict[str, Any]) -> str:
    esc = html.escape
    rows = ["<h2>Forecast: time to failure</h2>",
            f"<p>{fc['infants']} infants sampled around the fit (seed {fc['seed']}), each run "
            f"to failure (90% volume loss) or {fc['max_hours']:g} h.</p>"]
    if fc.get("figure"):
        rows.append(f"<img src='{fc['figure']}'>")
    rows.append("<table><tr><th class='l'>policy</th><th>failed</th><th>censored</th>"
                "<th>not run</th><th>median TTF (h)</th><th>its 95% CI</th><th>25%</th>"
                "<th>75%</th></tr>")
    for name, p in fc["policies"].items():
        q = p["quantiles_hours"]
        lo, hi = p.get("median_ci_hours", (None, None))
        rows.append(f"<tr><td class='l'>{esc(name)}</td><td>{p['failed']}</td>"
                    f"<td>{p['censored']}</td><td>{len(p['not_run'])}</td>"
                    f"<td>{_fmt(q.get('0.5'))}</td><td>{_fmt(lo)} - {_fmt(hi)}</td>"
                    f"<td>{_fmt(q.get('0.25'))}</td><td>{_fmt(q.get('0.75'))}</td></tr>")
    rows.append("</table>")
    not_run = [(name, r) for name, p in fc["policies"].items() for r in p["not_run"]]
    if not_run:
        rows.append("<p>Not run (left out of the Kaplan-Meier):</p><ul>"
                    + "".join(f"<li>{esc(name)}, infant {r['infant']}: {esc(r['status'])}: "
                              f"{esc(r['message'])}</li>" for name, r in not_run) + "</ul>")
    return "\n".join(rows)
