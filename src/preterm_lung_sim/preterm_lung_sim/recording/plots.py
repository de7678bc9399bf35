"""Figures of a recorded run (matplotlib, Agg backend, PNG).

``make_plots(result, bag, out_dir)`` writes, as far as the data allow:

* ``fig2_pv_curves.png``   tidal V_A-P_el loops of the last breaths (+ static curves
  if the bag metadata record ``static_curves`` holds JSON arrays
  ``p_cmh2o``, ``v_a_ml``, ``v_cw_ml``);
* ``fig3_waveforms.png``   V_A, flow, P_A, P_l,dyn, P_pl of the first and last 5 breaths;
* ``fig4_volumes.png``     EELV (left axis) and V_T (right axis) vs time;
* ``fig5_compliance.png``  dynamic C_L and V_T vs time with CPAP event lines.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .analysis import AnalysisResult

DPI = 120
_WAVE_ROWS = (
    ("v_a_ml", "V_A [ml]"),
    ("flow_ml_s", "Flow [ml/s]"),
    ("p_a_cmh2o", "P_A [cmH2O]"),
    ("p_ldyn_cmh2o", "P_l,dyn [cmH2O]"),
    ("p_pl_cmh2o", "P_pl [cmH2O]"),
)


def _static_curves(metadata: dict[str, dict[str, str]]) -> dict[str, np.ndarray]:
    """Arrays of the ``static_curves`` metadata record (values JSON), if any."""
    record: Any = metadata.get("static_curves")
    if record is None:
        for rec in metadata.values():
            if "static_curves" in rec:
                record = rec["static_curves"]
                break
    if record is None:
        return {}
    try:
        if isinstance(record, str):
            record = json.loads(record)
        data = {k: json.loads(v) if isinstance(v, str) else v for k, v in record.items()}
        return {
            k: np.asarray(v, dtype=float)
            for k, v in data.items()
            if isinstance(v, list) or (isinstance(v, (int, float)) and not isinstance(v, bool))
        }
    except (ValueError, TypeError, AttributeError):
        return {}


def _title(result: AnalysisResult, text: str) -> str:
    scenario = result.metadata.get("run", {}).get("scenario") or result.metadata.get(
        "scenario", {}
    ).get("name")
    return f"{text} — {scenario}" if scenario else text


def _loops(ax: Any, wave: dict[str, np.ndarray], label: str, color: str) -> None:
    """Tidal V_A-P_el loops of the breaths in ``wave``."""
    for k, index in enumerate(np.unique(wave["breath_index"])):
        sel = wave["breath_index"] == index
        ax.plot(
            wave["p_el_cmh2o"][sel],
            wave["v_a_ml"][sel],
            color=color,
            lw=1.2,
            label=f"{label} (breaths {int(wave['breath_index'].min())}-"
            f"{int(wave['breath_index'].max())})"
            if k == 0
            else None,
        )


def plot_pv(result: AnalysisResult, path: Path) -> Path | None:
    """Figure 2: static PV curves (lung, chest wall) with the tidal loops.

    Left: the static curves of the recording's parameters (metadata record
    ``static_curves``) over the paper's -20..40 cmH2O grid; right: zoom on the
    tidal V_A-P_el loops of the first and the last breaths over the lung curve.
    """
    curves = _static_curves(result.metadata)
    first, last = result.waveforms_first, result.waveforms_last
    if not last and "p_cmh2o" not in curves:
        return None
    fig, (ax, zoom) = plt.subplots(1, 2, figsize=(12, 5.5))
    p = curves.get("p_cmh2o")
    p_lung = curves.get("p_el_cmh2o", p)
    v_a = curves.get("v_a_ml")
    v_cw = curves.get("v_cw_ml")
    has_lung = v_a is not None and p_lung is not None and len(v_a) == len(p_lung)
    if has_lung:
        for a in (ax, zoom):
            a.plot(p_lung, v_a, "k-", lw=1.5, label="static lung V_A(P_el)")
    if v_cw is not None and p is not None and len(v_cw) == len(p):
        ax.plot(p, v_cw, "k--", lw=1.2, label="static chest wall V(P_cw)")
    frc = curves.get("frc_ml")
    if frc is not None and np.ndim(frc) == 0:
        ax.axhline(float(frc), color="0.5", ls=":", lw=1.0, label=f"FRC {float(frc):.1f} ml")
    for wave, label, color in ((first, "first", "tab:blue"), (last, "last", "tab:red")):
        if wave:
            _loops(ax, wave, f"tidal loops, {label}", color)
            _loops(zoom, wave, label, color)
    if has_lung and v_a is not None:
        top = float(np.nanmax(v_a)) * 1.1
        ax.set_ylim(min(0.0, float(np.nanmin(v_a))), top)  # chest wall curve clipped at ~TLC
    loops = [w for w in (first, last) if w]
    if loops:
        pe = np.concatenate([w["p_el_cmh2o"] for w in loops])
        va = np.concatenate([w["v_a_ml"] for w in loops])
        dp, dv = max(np.ptp(pe), 0.5), max(np.ptp(va), 0.5)
        zoom.set_xlim(pe.min() - 0.3 * dp, pe.max() + 0.3 * dp)
        zoom.set_ylim(va.min() - 0.3 * dv, va.max() + 0.3 * dv)
    for a in (ax, zoom):
        a.set_xlabel("Pressure P_el (lung) / P_cw (chest wall) [cmH2O]")
        a.set_ylabel("Volume [ml]")
        a.grid(alpha=0.3)
        a.legend(fontsize=8, loc="best")
    zoom.set_xlabel("Elastic recoil pressure P_el [cmH2O]")
    zoom.set_ylabel("Alveolar volume V_A [ml]")
    ax.set_title("Static pressure-volume curves")
    zoom.set_title("Tidal loops (zoom)")
    fig.suptitle(_title(result, "Pressure-volume curves (Fig 2)"))
    return _save(fig, path)


def plot_waveforms(result: AnalysisResult, path: Path) -> Path | None:
    """Figure 3: five breaths after the start and before the end, side by side."""
    first, last = result.waveforms_first, result.waveforms_last
    if not first:
        return None
    fig, axes = plt.subplots(len(_WAVE_ROWS), 2, figsize=(11, 10), sharex="col")
    for col, (wave, label) in enumerate(((first, "first 5 breaths"), (last, "last 5 breaths"))):
        for row, (key, ylabel) in enumerate(_WAVE_ROWS):
            ax = axes[row, col]
            if wave:
                ax.plot(wave["t_s"] - wave["t_s"][0], wave[key], lw=1.0)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel(ylabel)
        start = wave["t_s"][0] / 3600.0 if wave else 0.0
        axes[0, col].set_title(f"{label} (from t = {start:.3f} h)")
        axes[-1, col].set_xlabel("Time within window [s]")
    fig.suptitle(_title(result, "Respiratory waveforms"))
    return _save(fig, path)


def plot_volumes(result: AnalysisResult, path: Path) -> Path | None:
    """Figure 4: EELV (left) and V_T (right) vs time in hours."""
    if result.breaths == 0:
        return None
    hours = result.hours()
    fig, ax = plt.subplots(figsize=(9, 5))
    ax.plot(*_broken(hours, result.series["eelv_ml"], result), color="tab:blue", lw=1.2,
            label="EELV")
    ax.set_xlabel("Time [h]")
    ax.set_ylabel("End-expiratory lung volume EELV [ml]", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(*_broken(hours, result.series["tidal_volume_ml"], result), color="tab:red",
             lw=1.0, label="V_T")
    ax2.set_ylabel("Tidal volume V_T [ml]", color="tab:red")
    _mark_ttf(ax, result)
    ax.set_title(_title(result, "Lung volumes"))
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_compliance(result: AnalysisResult, path: Path) -> Path | None:
    """Figure 5: dynamic lung compliance and V_T vs hours with CPAP events."""
    if result.breaths == 0:
        return None
    hours = result.hours()
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    ax1.plot(*_broken(hours, result.series["c_l_ml_cmh2o"], result), color="tab:green", lw=1.2)
    ax1.set_ylabel("Dynamic lung compliance C_L [ml/cmH2O]")
    ax2.plot(*_broken(hours, result.series["tidal_volume_ml"], result), color="tab:red", lw=1.0)
    ax2.set_ylabel("Tidal volume V_T [ml]")
    ax2.set_xlabel("Time [h]")
    for event in result.events:
        if event.kind != "cpap":
            continue
        for ax in (ax1, ax2):
            ax.axvline(event.time_s / 3600.0, color="0.4", ls="--", lw=0.8)
        ax1.annotate(
            f"CPAP {event.value:g}",
            (event.time_s / 3600.0, 1.0),
            xycoords=("data", "axes fraction"),
            fontsize=7,
            rotation=90,
            va="top",
            ha="right",
        )
    for ax in (ax1, ax2):
        ax.grid(alpha=0.3)
        _mark_ttf(ax, result)
    ax1.set_title(_title(result, "Dynamic compliance and tidal volume"))
    return _save(fig, path)


def _broken(
    hours: np.ndarray, values: np.ndarray, result: AnalysisResult
) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) with a NaN at every lost span, so lines do not bridge data that is not there."""
    x, y = np.asarray(hours, dtype=float), np.asarray(values, dtype=float)
    ends = [g.end_s / 3600.0 for g in result.gaps if g.end_s is not None]
    if not ends or len(x) == 0:
        return x, y
    at = np.unique(np.searchsorted(x, ends, side="right"))
    at = at[(at > 0) & (at < len(x))]
    return np.insert(x, at, np.nan), np.insert(y, at, np.nan)


def _mark_ttf(ax: Any, result: AnalysisResult) -> None:
    for gap in result.gaps:  # lost spans (corrupt chunks) shaded
        start = 0.0 if gap.start_s is None else gap.start_s / 3600.0
        if gap.end_s is not None:
            end = gap.end_s / 3600.0
        else:  # nothing readable after it: to the end of the data
            end = float(result.hours()[-1]) if result.breaths else start
        ax.axvspan(start, end, color="0.85", zorder=0, lw=0)
    if result.ttf_hours is not None:
        uncertain = result.ttf_uncertain
        ax.axvline(result.ttf_hours, color="k", lw=1.2, ls="--" if uncertain else "-")
        ax.annotate(
            f"TTF {result.ttf_hours:.2f} h" + (" (uncertain: data lost)" if uncertain else ""),
            (result.ttf_hours, 0.02),
            xycoords=("data", "axes fraction"),
            fontsize=8,
            ha="left",
        )


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def make_plots(result: AnalysisResult, bag: Any, out_dir: str | Path) -> list[Path]:
    """Write all figures the data allow into ``out_dir``; return the PNG paths.

    ``bag`` is accepted for API symmetry (the result already carries the waveforms).
    """
    del bag
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    makers = (
        (plot_pv, "fig2_pv_curves.png"),
        (plot_waveforms, "fig3_waveforms.png"),
        (plot_volumes, "fig4_volumes.png"),
        (plot_compliance, "fig5_compliance.png"),
    )
    written = [maker(result, out / name) for maker, name in makers]
    return [p for p in written if p is not None]
