"""Scorecard of one bed, computed from its MCAP recording (no ROS).

Everything here is simulated time and recorded values, so a lockstep trial
run twice gives identical scores.  Only breaths ending at or before the
scenario horizon count (the bed may run a little past it before it is stopped).

Definitions (field names carry their units):

* ``ttf_s`` -- end of the first breath with the failure flag (volume loss
  1 - F_rec,EI >= 0.9); ``None`` = no failure within the horizon (censored).
* CPAP trace -- piecewise constant: the patient's initial P_ao, then every
  ``/cpap_pressure`` value the patient applied, from the simulated time it was
  applied (the bag's log time).  ``cpap_mean_cmh2o`` (time-weighted over the
  scored span), ``cpap_max_cmh2o``, ``pressure_time_product_cmh2o_h`` (the
  integral of P_ao, cmH2O h) and ``time_above_8_cmh2o_s`` come from it.
* ``cpap_onset_s`` -- first time P_ao > 0; ``f_rec_ei_at_onset`` -- F_rec,EI of
  the last breath that ended at or before it.
* minute ventilation -- ``minute_ventilation_ml_min`` of each breath without
  apnea; baseline = median of the first 60 such breaths;
  ``time_below_two_thirds_baseline_s`` sums the durations of breaths below 2/3
  of it (CPAP lowers V_T in this model).
* ``command_changes`` -- applied commands (CPAP or larynx) that changed the
  value; ``rejected_commands`` -- the patient's ``commands_rejected`` counter
  (recorded diagnostics), ``first_rejection_s`` when it first rose.
* ``reaction_time_s`` -- first CPAP command at or after the end of the first
  breath with F_rec,EI < ``trigger_frec``, minus that end time (lockstep: 0 to
  one chunk, 0.01 s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from preterm_lung_sim.recording.bag_reader import open_bag

COMMAND_TOPICS = ("/cpap_pressure", "/larynx_resistance")
BASELINE_BREATHS = 60
HIGH_CPAP_CMH2O = 8.0
EPS_S = 1e-6


@dataclass
class BedData:
    """What the scorecard needs from one recording."""

    t_end_s: np.ndarray  # breath end times
    duration_s: np.ndarray
    f_rec_ei: np.ndarray
    eelv_ml: np.ndarray
    minute_ventilation_ml_min: np.ndarray
    apnea: np.ndarray
    failed: np.ndarray
    commands: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    rejections: list[tuple[float, int]] = field(default_factory=list)  # (time, counter)
    truncated: bool = False

    @staticmethod
    def empty() -> BedData:
        z = np.zeros(0)
        return BedData(z, z, z, z, z, z.astype(bool), z.astype(bool))


def read_bag(path: Path, prefix: str = "") -> BedData:
    """Breaths, applied commands and rejection counts of a bed's bag.

    ``prefix``: the patient's topics were remapped under it (device realism:
    ``/_device``); the patient's own, noise-free values are scored.
    """

    bag = open_bag(path)
    canonical = {f"{prefix}{t}": t for t in ("/breath", *COMMAND_TOPICS)}
    rows: list[tuple[float, ...]] = []
    commands: dict[str, list[tuple[float, float]]] = {t: [] for t in COMMAND_TOPICS}
    rejections: list[tuple[float, int]] = []
    last_rejected = 0
    topics = [t for t in (*canonical, "/diagnostics") if t in bag.topics]
    for raw_topic, log_ns, msg in bag.messages(topics):
        topic = canonical.get(raw_topic, raw_topic)
        if topic == "/breath":
            rows.append((msg.start_time_s + msg.duration_s, msg.duration_s, msg.f_rec_ei,
                         msg.eelv_ml, msg.minute_ventilation_ml_min, float(msg.apnea),
                         float(msg.failed)))
        elif topic in commands:
            commands[topic].append((log_ns * 1e-9, float(msg.data)))
        else:
            for status in msg.status:
                values = {kv.key: kv.value for kv in status.values}
                try:
                    count = int(values.get("commands_rejected", "0"))
                except ValueError:
                    continue
                if count > last_rejected:
                    last_rejected = count
                    rejections.append((float(values.get("sim_time_s", log_ns * 1e-9)), count))
    arr = np.array(rows, dtype=float).reshape(-1, 7)
    order = np.argsort(arr[:, 0], kind="stable")
    arr = arr[order]
    for topic in commands:
        commands[topic].sort(key=lambda c: c[0])
    return BedData(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4], arr[:, 5] > 0.5,
                   arr[:, 6] > 0.5, commands, rejections, bool(getattr(bag, "truncated", False)))


def cpap_trace(commands: list[tuple[float, float]], initial_cmh2o: float,
               end_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Step trace (times, values): value[i] holds on [times[i], times[i+1]); ends at end_s."""
    times = [0.0]
    values = [initial_cmh2o]
    for t, v in commands:
        if t > end_s + EPS_S:
            break
        if t <= times[-1] + EPS_S:
            values[-1] = v
        else:
            times.append(t)
            values.append(v)
    times.append(max(end_s, times[-1]))
    values.append(values[-1])
    return np.array(times), np.array(values)


def cpap_summary(cmds: list[tuple[float, float]], initial: float, span_s: float,
                 ) -> tuple[float | None, float, float, float]:
    """The CPAP trace over [0, span_s]: (onset s or None, integral cmH2O s, highest level,
    time above :data:`HIGH_CPAP_CMH2O`, s) -- the scorecard's and the population trial's."""
    times, values = cpap_trace(cmds, initial, span_s)
    widths, levels = np.diff(times), values[:-1]
    on = np.flatnonzero(levels > 0.0)
    return (float(times[on[0]]) if on.size else None, float(np.sum(widths * levels)),
            float(np.max(levels)) if levels.size else float(initial),
            float(np.sum(widths[levels > HIGH_CPAP_CMH2O + 1e-12])))


def _round(x: float | None, digits: int = 6) -> float | None:
    if x is None or not math.isfinite(x):
        return None
    return round(float(x), digits)


def score_bed(data: BedData, horizon_s: float, trigger_frec: float,
              initial_cpap_pressure_cmh2o: float = 0.0, initial_larynx: float = 20.0,
              reached_horizon: bool = False) -> dict[str, Any]:
    """The per-scenario scorecard entry of one bed (deterministic fields only).

    ``reached_horizon``: the patient ran to the horizon, so a run without failure
    is scored up to the horizon itself (else up to the end of its last breath).
    """
    keep = data.t_end_s <= horizon_s + EPS_S
    t_end, dur = data.t_end_s[keep], data.duration_s[keep]
    f_rec, ve = data.f_rec_ei[keep], data.minute_ventilation_ml_min[keep]
    apnea, failed = data.apnea[keep], data.failed[keep]
    fail_idx = np.flatnonzero(failed)
    ttf = float(t_end[fail_idx[0]]) if fail_idx.size else None
    span = ttf if ttf is not None else (float(t_end[-1]) if t_end.size else 0.0)
    if ttf is None and reached_horizon:
        span = horizon_s
    cpap_cmds = data.commands.get("/cpap_pressure", [])
    onset, integral, highest, above = cpap_summary(cpap_cmds, initial_cpap_pressure_cmh2o, span)
    frec_onset = None
    if onset is not None:
        before = np.flatnonzero(t_end <= onset + EPS_S)
        frec_onset = float(f_rec[before[-1]]) if before.size else None
    breathing = ~apnea
    ve_b = ve[breathing]
    baseline = float(np.median(ve_b[:BASELINE_BREATHS])) if ve_b.size else None
    below = None
    if baseline is not None:
        below = float(np.sum(dur[breathing][ve_b < baseline * 2.0 / 3.0]))
    changes = 0
    applied = 0
    for topic, initial in (("/cpap_pressure", initial_cpap_pressure_cmh2o),
                           ("/larynx_resistance", initial_larynx)):
        current = initial
        for t, v in data.commands.get(topic, []):
            if t > span + EPS_S:
                break
            applied += 1
            if v != current:
                changes += 1
                current = v
    rejected = [(t, n) for t, n in data.rejections if t <= span + EPS_S]
    trig = np.flatnonzero((f_rec < trigger_frec) & breathing)
    t_trig = float(t_end[trig[0]]) if trig.size else None
    reaction = None
    commanded_before = bool(cpap_cmds and cpap_cmds[0][0] < (t_trig if t_trig is not None
                                                             else math.inf) - EPS_S)
    if t_trig is not None:
        after = [t for t, _ in cpap_cmds if t_trig - EPS_S <= t <= span + EPS_S]
        if after:
            reaction = after[0] - t_trig
    return {
        "status": "failed" if ttf is not None else "censored",
        "ttf_s": _round(ttf, 3),
        "ttf_h": _round(None if ttf is None else ttf / 3600.0, 4),
        "horizon_s": _round(horizon_s, 3),
        "scored_span_s": _round(span, 3),
        "breaths": int(t_end.size),
        "cpap_onset_s": _round(onset, 3),
        "f_rec_ei_at_onset": _round(frec_onset, 5),
        "cpap_mean_cmh2o": _round(integral / span if span > 0 else 0.0, 4),
        "cpap_max_cmh2o": _round(highest, 4),
        "pressure_time_product_cmh2o_h": _round(integral / 3600.0, 4),
        "time_above_8_cmh2o_s": _round(above, 3),
        "baseline_minute_ventilation_ml_min": _round(baseline, 2),
        "min_minute_ventilation_ml_min": _round(float(np.min(ve_b)) if ve_b.size else None, 2),
        "time_below_two_thirds_baseline_s": _round(below, 3),
        "command_changes": changes,
        "commands_applied": applied,
        "rejected_commands": int(rejected[-1][1]) if rejected else 0,
        "first_rejection_s": _round(rejected[0][0], 3) if rejected else None,
        "trigger_frec": trigger_frec,
        "trigger_time_s": _round(t_trig, 3),
        "reaction_time_s": _round(reaction, 4),
        "commanded_before_trigger": commanded_before,
    }


def series(data: BedData, horizon_s: float, initial_cpap_pressure_cmh2o: float = 0.0,
           max_points: int = 4000) -> dict[str, np.ndarray]:
    """Decimated series for the plots: t (h), F_rec,EI, EELV; the CPAP step trace."""
    keep = data.t_end_s <= horizon_s + EPS_S
    t = data.t_end_s[keep]
    step = max(1, int(math.ceil(t.size / max_points)))
    idx = np.arange(0, t.size, step)
    if t.size and idx[-1] != t.size - 1:
        idx = np.append(idx, t.size - 1)
    end = float(t[-1]) if t.size else 0.0
    times, values = cpap_trace(data.commands.get("/cpap_pressure", []), initial_cpap_pressure_cmh2o,
                               end)
    return {"t_h": t[idx] / 3600.0, "f_rec_ei": data.f_rec_ei[keep][idx],
            "eelv_ml": data.eelv_ml[keep][idx], "cpap_t_h": times / 3600.0,
            "cpap_pressure_cmh2o": values}


def time_gained(this: dict[str, Any], ref: dict[str, Any] | None) -> dict[str, Any] | None:
    """TTF difference to a reference, with how exact it is (censoring)."""
    if ref is None or this.get("status") not in ("failed", "censored") \
            or ref.get("status") not in ("failed", "censored"):
        return None
    a = this["ttf_s"] if this["status"] == "failed" else this["scored_span_s"]
    b = ref["ttf_s"] if ref["status"] == "failed" else ref["scored_span_s"]
    if this["status"] == "failed" and ref["status"] == "failed":
        kind = "exact"
    elif this["status"] == "censored" and ref["status"] == "failed":
        kind = "at_least"
    elif this["status"] == "failed":
        kind = "at_most"
    else:
        return {"seconds": None, "kind": "both_censored"}
    return {"seconds": _round(a - b, 3), "kind": kind}
