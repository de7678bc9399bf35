"""The bedside view of a recorded bag: scrub through it by simulated time.

Everything is read with the recording library (no decoding of its own):
:func:`~preterm_lung_sim.recording.analysis.analyze_bag` gives the breaths, the
time to failure and the per-breath series -- the very numbers ``preterm-lung
analyze BAG --json`` prints -- and the ``/state`` waveform is read chunk by
chunk with the analysis module's column reader into a bounded array (every
n-th sample beyond :data:`MAX_SAMPLES`, so a 24 h bag does not fill memory).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from preterm_lung_sim.interface.contract import BREATH_METRICS, DEVICE_BREATH, RESPIRATORY_STATE
from preterm_lung_sim.recording import analysis
from preterm_lung_sim.recording.bag_reader import open_bag
from preterm_lung_sim.sensors import DEVICE_FIELDS

from .view import (
    FREC_LEVELS,
    TREND_FIELDS,
    WAVE_FIELDS,
    WINDOW_S,
    Alarm,
    clean,
    columns,
    frec_alarm,
    layout,
    thin,
)

MAX_SAMPLES = 2_000_000   # waveform samples kept in memory (~56 MB); every n-th beyond
WINDOW_POINTS = 3000      # samples sent per scrub position
TREND_POINTS = 4000       # trend points sent for the whole bag
_STAMP = ("header.stamp.sec", "header.stamp.nanosec")
#: BreathMetrics fields shown beyond analyze's series (NaN when only /state was recorded).
_EXTRA = ("rate_br_min", "minute_ventilation_ml_min", "pip_cmh2o", "apnea", "c_l_ml_cmh2o")


def _topic_of_type(bag: Any, msgtype: str) -> str | None:
    """The bag's topic of ``msgtype``, the root namespace's first."""
    names = sorted((t for t, ty in bag.topics.items() if ty == msgtype),
                   key=lambda t: (t.count("/"), t))
    return names[0] if names else None


class BagView:
    """An opened bag: summary (= ``analyze --json``), trends, waveform windows by time."""

    def __init__(self, path: str | Path, max_samples: int = MAX_SAMPLES) -> None:
        self.path = str(path)
        self.bag = open_bag(path)
        self.result = analysis.analyze_bag(path, bag=self.bag)
        self.state_topic = _topic_of_type(self.bag, RESPIRATORY_STATE)
        self.stride = 1
        self.samples = self._read_state(max_samples)
        self.series = {k: np.asarray(v, dtype=float) for k, v in self.result.series.items()}
        self._extra = self._read_extra()
        self._device_t, self._device = self._read_device()

    # ------------------------------------------------------------------ reading
    def _read_state(self, max_samples: int) -> np.ndarray:
        """(t_s, *WAVE_FIELDS) of every n-th /state sample, n doubling whenever full."""
        width = 1 + len(WAVE_FIELDS)
        if self.state_topic is None:
            return np.zeros((0, width))
        reader = analysis.TopicColumns(self.bag, self.state_topic, (*_STAMP, *WAVE_FIELDS))
        parts: list[np.ndarray] = []
        kept = 0
        offset = 0  # index of the next sample in the whole stream (stride phase)
        for view in self.bag.iter_chunks([self.state_topic]):
            got = reader.read(view)
            if got is None:
                continue
            log_ns, cols = got
            t = analysis.stamps_s(cols, log_ns)
            block = np.column_stack([t, *(cols[f] for f in WAVE_FIELDS)])
            first = (-offset) % self.stride
            offset += len(block)
            block = block[first::self.stride]
            parts.append(block)
            kept += len(block)
            if kept > max_samples:
                merged = np.concatenate(parts)[::2]
                self.stride *= 2
                parts, kept = [merged], len(merged)
        return np.concatenate(parts) if parts else np.zeros((0, width))

    def _read_extra(self) -> dict[str, np.ndarray]:
        topic = _topic_of_type(self.bag, BREATH_METRICS)
        n = len(self.series.get("t_end_s", ()))
        if topic is None or self.result.source != "breath":
            return {k: np.full(n, np.nan) for k in _EXTRA}
        _log, cols = analysis.topic_columns(self.bag, topic, _EXTRA)
        return {k: (v if len(v) == n else np.full(n, np.nan)) for k, v in cols.items()}

    def _read_device(self) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """A recorded ``device_breath`` (stamps, DeviceBreath columns); empty without one."""
        topic = _topic_of_type(self.bag, DEVICE_BREATH)
        if topic is None:
            return np.zeros(0), {}
        log_ns, cols = analysis.topic_columns(self.bag, topic, (*_STAMP, *DEVICE_FIELDS))
        return analysis.stamps_s(cols, log_ns), {k: cols[k] for k in DEVICE_FIELDS}

    def device_at(self, t_s: float) -> dict[str, Any] | None:
        """What the device measured of the last breath that ended at or before ``t_s``."""
        i = int(np.searchsorted(self._device_t, t_s, side="right")) - 1
        if i < 0:
            return None
        return {**{k: clean(v[i]) for k, v in self._device.items()},
                "t_end_s": clean(self._device_t[i])}

    # ------------------------------------------------------------------- views
    @property
    def span_s(self) -> tuple[float, float]:
        """First and last simulated time with data (waveform, else breaths)."""
        if len(self.samples):
            return float(self.samples[0, 0]), float(self.samples[-1, 0])
        t = self.series.get("t_end_s", np.zeros(0))
        return (float(t[0]), float(t[-1])) if len(t) else (0.0, 0.0)

    def summary(self) -> dict[str, Any]:
        """What the page shows for the whole bag (the numbers of ``analyze --json``)."""
        r = self.result
        start, end = self.span_s
        t = self.series.get("t_end_s", np.zeros(0))
        rows = np.column_stack([t, *(self.series.get(k, np.full(len(t), np.nan))
                                     for k in TREND_FIELDS)]) if len(t) else np.zeros((0, 5))
        trend = [[clean(v) for v in row] for row in thin(rows, TREND_POINTS).tolist()]
        return {"bag": self.path, "breaths": r.breaths, "ttf_hours": r.ttf_hours,
                "ttf_uncertain": r.ttf_uncertain, "simulated_hours": r.simulated_hours,
                "truncated": r.truncated, "source": r.source, "start_s": start, "end_s": end,
                "state_topic": self.state_topic, "waveform_stride": self.stride,
                "events": [e.to_dict() for e in r.events], "warnings": list(r.warnings),
                "trend": trend}

    def breath_at(self, t_s: float) -> dict[str, Any] | None:
        """The last breath that ended at or before ``t_s`` (its numerics)."""
        t = self.series.get("t_end_s", np.zeros(0))
        i = int(np.searchsorted(t, t_s, side="right")) - 1
        if i < 0:
            return None
        out = {k: clean(v[i]) for k, v in self.series.items() if len(v) > i}
        out.update({k: clean(v[i]) for k, v in self._extra.items() if len(v) > i})
        for flag in ("failed", "apnea"):
            if out.get(flag) is not None:
                out[flag] = bool(out[flag])
        out["breaths_so_far"] = i + 1
        return out

    def window(self, t_s: float, window_s: float = WINDOW_S) -> dict[str, Any]:
        """The waveform of ``[t_s - window_s, t_s]``, the breath at ``t_s`` and its alarms."""
        t = self.samples[:, 0] if len(self.samples) else np.zeros(0)
        lo = int(np.searchsorted(t, t_s - window_s, side="left"))
        hi = int(np.searchsorted(t, t_s, side="right"))
        rows = thin(self.samples[lo:hi], WINDOW_POINTS)
        breath = self.breath_at(t_s)
        alarms: list[Alarm] = []
        if breath is not None:
            if breath.get("failed"):
                alarms.append(Alarm("failure", "high", "failure: volume loss >= 0.9"))
            if breath.get("apnea"):
                alarms.append(Alarm("apnea", "high", "apnea"))
            hit = frec_alarm(breath.get("f_rec_ei"))
            if hit is not None:
                alarms.append(hit)
        sim = t_s if math.isfinite(t_s) else None
        return {"t_s": clean(t_s), "samples": columns(rows), "breath": breath,
                "device": self.device_at(t_s),
                "status": {"sim_time_s": clean(sim), "alarms": [a.to_dict() for a in alarms],
                           "frec_levels": list(FREC_LEVELS)}}


class BagSource:
    """A :class:`~.server.Source` over one bag: no frames, a window per ``seek``."""

    mode = "bag"

    def __init__(self, view: BagView) -> None:
        self.view = view
        self._summary = view.summary()

    def hello(self) -> dict[str, Any]:

        return {"mode": "bag", "beds": [], "layout": layout(), "bag": self._summary}

    def snapshot(self, max_points: int) -> dict[str, Any]:
        start, end = self.view.span_s
        return {"window": self.view.window(min(end, start + WINDOW_S))}

    def frame(self, max_points: int) -> dict[str, Any] | None:
        return None

    def seek(self, t_s: float) -> dict[str, Any]:
        return self.view.window(t_s)

    def control(self, bed: str, action: str, value: float | None) -> tuple[bool, str]:
        return False, "a recording cannot be controlled"
