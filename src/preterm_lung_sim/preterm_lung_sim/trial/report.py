"""Trial reports: ``scorecard.json``, ``report.md`` (+ ``plots/*.png``), ``report.html``.

``report.html`` is self-contained (the PNG plots are embedded as base64 data
URIs), so it can be mailed or attached as one file.  Plots (matplotlib, Agg):
per scenario F_rec,EI, EELV and the CPAP command against simulated time for
the controller under test and the references; an overview of TTF (or the
horizon, hatched when censored) per scenario and controller.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

import numpy as np

from preterm_lung_sim.cohort.report import pyplot

SCORE_ROWS: tuple[tuple[str, str, str], ...] = (
    ("status", "status", ""),
    ("ttf_h", "TTF (h)", "{:.3f}"),
    ("time_gained_vs_none", "time gained vs none (h)", "gain"),
    ("time_gained_vs_threshold", "time gained vs threshold (h)", "gain"),
    ("cpap_onset_s", "CPAP onset (s)", "{:.1f}"),
    ("f_rec_ei_at_onset", "F_rec,EI at onset", "{:.4f}"),
    ("cpap_mean_cmh2o", "mean CPAP (cmH2O)", "{:.2f}"),
    ("cpap_max_cmh2o", "max CPAP (cmH2O)", "{:.2f}"),
    ("pressure_time_product_cmh2o_h", "pressure-time product (cmH2O h)", "{:.3f}"),
    ("time_above_8_cmh2o_s", "time above 8 cmH2O (s)", "{:.1f}"),
    ("min_minute_ventilation_ml_min", "lowest minute ventilation (ml/min)", "{:.1f}"),
    ("time_below_two_thirds_baseline_s", "time below 2/3 baseline V_E (s)", "{:.1f}"),
    ("command_changes", "command changes", "{:d}"),
    ("rejected_commands", "rejected commands", "{:d}"),
    ("reaction_time_s", "reaction time (sim s)", "{:.3f}"),
    ("reaction_latency_wall_s", "reaction latency (wall s, free mode)", "{:.3f}"),
    ("breaths", "breaths", "{:d}"),
)
OVERALL_ROWS: tuple[tuple[str, str, str], ...] = (
    ("scenarios", "scenarios", "{:d}"),
    ("failed", "failed within horizon", "{:d}"),
    ("censored", "no failure within horizon", "{:d}"),
    ("faults", "faults", "{:d}"),
    ("not_completed", "not completed (interrupted)", "{:d}"),
    ("time_gained_vs_none_h", "time gained vs none (h, sum)", "gainsum"),
    ("time_gained_vs_threshold_h", "time gained vs threshold (h, sum)", "gainsum"),
    ("pressure_time_product_cmh2o_h", "pressure-time product (cmH2O h, sum)", "{:.3f}"),
    ("time_above_8_cmh2o_s", "time above 8 cmH2O (s, sum)", "{:.1f}"),
    ("command_changes", "command changes", "{:d}"),
    ("rejected_commands", "rejected commands", "{:d}"),
)
STATUS_TEXT = {"failed": "failed", "censored": "no failure within horizon",
               "fault": "FAULT", "interrupted": "interrupted", "not_run": "not run"}
GAIN_SIGN = {"exact": "", "at_least": ">= ", "at_most": "<= "}


def _fmt(value: Any, fmt: str) -> str:
    if value is None:
        return "-"
    if fmt == "gain":
        if value.get("seconds") is None:
            return "both survive" if value.get("kind") == "both_censored" else "-"
        return f"{GAIN_SIGN.get(value['kind'], '')}{value['seconds'] / 3600.0:+.3f}"
    if fmt == "":
        return STATUS_TEXT.get(str(value), str(value))
    try:
        return fmt.format(value)
    except (ValueError, TypeError):
        return str(value)


def _plot_scenario(name: str, by_label: dict[str, Any], user: str, path: Path) -> None:
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7.5), sharex=True)
    for label, s in by_label.items():
        if s is None or len(s["t_h"]) == 0:
            continue
        lw, z = (2.2, 3) if label == user else (1.2, 2)
        axes[0].plot(s["t_h"], s["f_rec_ei"], lw=lw, zorder=z, label=label)
        axes[1].plot(s["t_h"], s["eelv_ml"], lw=lw, zorder=z, label=label)
        axes[2].step(s["cpap_t_h"], s["cpap_pressure_cmh2o"], where="post", lw=lw, zorder=z,
                     label=label)
    axes[0].set_ylabel("F_rec,EI")
    axes[0].axhline(0.1, color="grey", lw=0.8, ls=":")
    axes[1].set_ylabel("EELV (ml)")
    axes[2].set_ylabel("CPAP command (cmH2O)")
    axes[2].set_xlabel("simulated time (h)")
    axes[0].set_title(f"{name}: F_rec,EI, EELV and CPAP (failure at F_rec,EI <= 0.1)")
    axes[0].legend(loc="lower left", fontsize=8)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _plot_overview(scorecard: dict[str, Any], path: Path) -> None:
    plt = pyplot()
    rows = scorecard["scenarios"]
    labels = list(rows[0]["results"]) if rows else []
    fig, ax = plt.subplots(figsize=(max(6.0, 0.9 * len(rows) * max(1, len(labels)) / 2), 4))
    width = 0.8 / max(1, len(labels))
    x = np.arange(len(rows))
    for j, label in enumerate(labels):
        heights, hatches = [], []
        for r in rows:
            e = r["results"][label]
            if e.get("status") == "failed":
                heights.append(e["ttf_h"])
                hatches.append("")
            else:
                heights.append((e.get("scored_span_s") or 0.0) / 3600.0)
                hatches.append("//")
        bars = ax.bar(x + (j - (len(labels) - 1) / 2) * width, heights, width, label=label)
        for bar, hatch in zip(bars, hatches, strict=True):
            bar.set_hatch(hatch)
    ax.set_xticks(x, [r["name"] for r in rows], rotation=30, ha="right")
    ax.set_ylabel("TTF (h); hatched = no failure (horizon)")
    ax.set_title(f"suite {scorecard['suite']['name']}: time to failure")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _table(header: list[str], rows: list[list[str]]) -> tuple[str, str]:
    """The same table as Markdown and as HTML."""
    md = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    md += ["| " + " | ".join(r) + " |" for r in rows]
    h = ["<table><thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in header)
         + "</tr></thead><tbody>"]
    h += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows]
    h.append("</tbody></table>")
    return "\n".join(md), "\n".join(h)


def write_reports(out: Path, scorecard: dict[str, Any], plots: dict[tuple[str, str], Any]
                  ) -> None:
    """scorecard.json, plots/*.png, report.md and report.html in ``out``."""
    (out / "scorecard.json").write_text(json.dumps(scorecard, indent=2) + "\n")
    plot_dir = out / "plots"
    plot_dir.mkdir(exist_ok=True)
    user = scorecard["controller"]["label"]
    labels = [user, *scorecard["references"]]
    md: list[str] = []
    hb: list[str] = []

    def para(text: str, tag: str = "p") -> None:
        md.append(text if tag == "p" else f"{'#' * int(tag[1])} {text}")
        md.append("")
        hb.append(f"<{tag}>{html.escape(text)}</{tag}>")

    def table(header: list[str], rows: list[list[str]]) -> None:
        m, h = _table(header, rows)
        md.extend([m, ""])
        hb.append(h)

    def image(path: Path, alt: str) -> None:
        md.extend([f"![{alt}](plots/{path.name})", ""])
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        hb.append(f'<img alt="{html.escape(alt)}" src="data:image/png;base64,{data}">')

    timing = scorecard["timing"]
    mode = scorecard["mode"]
    para(f"Controller trial: {user} on suite {scorecard['suite']['name']}", "h1")
    para(f"Controller under test: `{scorecard['controller']['command']}`. References: "
         f"{', '.join(scorecard['references']) or 'none'}. Mode: {mode['mode']}"
         + (f" (real-time factor {mode['real_time_factor']:g})" if mode["mode"] == "free"
            else " (the patient waits for each breath_ack: reproducible)")
         + f". Started {timing['started_utc']}, {timing['wall_s']:.1f} s wall"
         + (" -- INTERRUPTED: only finished beds are scored." if timing["interrupted"]
            else "."))
    para("Summary", "h2")
    def overall(label: str, key: str, fmt: str) -> str:
        o = scorecard["overall"][label]
        if fmt != "gainsum":
            return _fmt(o.get(key), fmt)
        value = o.get(key)
        if value is None:
            return "-"
        bound = o.get(key.replace("_h", "_lower_bound"), False)
        return f"{'>= ' if bound else ''}{value:+.3f}"

    table(["", *labels], [[title, *[overall(lb, key, fmt) for lb in labels]]
                          for key, title, fmt in OVERALL_ROWS])
    if scorecard["scenarios"]:
        overview = plot_dir / "overview.png"
        _plot_overview(scorecard, overview)
        image(overview, "TTF per scenario and controller")
    if scorecard["faults"]:
        para("Faults", "h2")
        table(["scenario", "controller", "fault", "simulated time (s)", "what"],
              [[f["scenario"], f["controller"], f.get("kind", ""),
                _fmt(f.get("sim_time_s"), "{:.1f}"), f.get("detail", "")]
               for f in scorecard["faults"]])
    para("Scenarios", "h2")
    for row in scorecard["scenarios"]:
        para(f"{row['name']} (horizon {row['horizon_h']:g} h)", "h3")
        if row["description"]:
            para(row["description"])
        table(["", *labels], [[title, *[_fmt(row["results"][lb].get(key), fmt)
                                        for lb in labels]] for key, title, fmt in SCORE_ROWS])
        notes = [f"{lb}: {n}" for lb in labels for n in row["results"][lb].get("notes", [])]
        for note in notes:
            para(f"Note -- {note}")
        by_label = {lb: plots.get((row["name"], lb)) for lb in labels}
        if any(s is not None and len(s["t_h"]) for s in by_label.values()):
            png = plot_dir / f"{row['name']}.png"
            _plot_scenario(row["name"], by_label, user, png)
            image(png, f"{row['name']}: F_rec,EI, EELV and CPAP")
    para("Definitions", "h2")
    para("TTF: end of the first breath with volume loss 1 - F_rec,EI >= 0.9 (simulated time). "
         "Time gained: TTF (or the horizon when there is no failure, marked >=) minus the "
         "reference's. Pressure-time product: integral of the CPAP command over the run. "
         "Minute ventilation: per breath (apneas excluded); baseline = median of the first 60 "
         "breaths. Reaction time: first CPAP command at or after the end of the first breath "
         "with F_rec,EI below the scenario's trigger_frec, minus that time (simulated s). "
         "scorecard.json holds every number; its 'timing' section is wall-clock and differs "
         "between runs, everything else is reproducible in lockstep mode.")
    para("Timing (wall clock)", "h2")
    table(["scenario", "controller", "domain", "wall (s)", "real-time factor"],
          [[b["scenario"], b["controller"], str(b["domain_id"]), f"{b['wall_s']:.1f}",
            f"{b['real_time_factor']:.0f}x"] for b in timing["beds"]])
    (out / "report.md").write_text("\n".join(md) + "\n")
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:0.5em 0 1em}td,th{border:1px solid #ccc;"
             "padding:3px 8px;text-align:right}td:first-child,th:first-child{text-align:left}"
             "img{max-width:100%}")
    (out / "report.html").write_text(
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>"
        + html.escape(f"trial {user} / {scorecard['suite']['name']}")
        + f"</title><style>{style}</style></head><body>\n" + "\n".join(hb)
        + "\n</body></html>\n")
