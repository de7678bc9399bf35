"""Offline analysis of a recorded patient bag.

``analyze_bag(path)`` makes one streaming pass over the bag and returns an
:class:`AnalysisResult` with per-breath series (from ``/breath`` messages,
or recomputed from the ``/state`` waveform when no breath messages were
recorded), the time to failure (TTF), CPAP / larynx events and a few state
waveform excerpts used by :mod:`.plots`.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .bag_reader import Bag, open_bag

FAILURE_LOSS = 0.9
N_WAVE_BREATHS = 5

#: Per-breath series (name -> BreathMetrics field, or None if computed).
BREATH_FIELDS = (
    "breath_index",
    "t_end_s",
    "tidal_volume_ml",
    "eelv_ml",
    "eilv_ml",
    "f_rec_ei",
    "c_l_ml_cmh2o",
    "c_rs_ml_cmh2o",
    "volume_loss_fraction",
    "p_ao_cmh2o",
    "larynx_resistance_cmh2o_s_l",
    "failed",
)

#: State fields kept for waveform plots.
WAVE_FIELDS = ("v_a_ml", "flow_ml_s", "p_a_cmh2o", "p_ldyn_cmh2o", "p_pl_cmh2o", "p_el_cmh2o")

EVENT_TOPICS = {"/cpap_pressure": "cpap", "/larynx_resistance": "larynx"}
_SERIES_EVENT_FIELDS = {"p_ao_cmh2o": "cpap", "larynx_resistance_cmh2o_s_l": "larynx"}


def stamp_s(msg: Any, fallback_ns: int) -> float:
    """``header.stamp`` in seconds, or the log time when the stamp is zero/missing."""
    try:
        stamp = msg.header.stamp
        value = stamp.sec + stamp.nanosec * 1e-9
    except AttributeError:
        value = 0.0
    return value if value > 0.0 else fallback_ns * 1e-9


@dataclass
class Event:
    """A CPAP or larynx-resistance change."""

    time_s: float
    kind: str
    value: float
    old: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"time_s": self.time_s, "kind": self.kind, "value": self.value, "old": self.old}


@dataclass
class AnalysisResult:
    """Outcome of :func:`analyze_bag`."""

    bag: str
    truncated: bool
    source: str  # "breath", "state" or "none"
    series: dict[str, np.ndarray]
    events: list[Event]
    ttf_hours: float | None
    simulated_hours: float
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    waveforms_first: dict[str, np.ndarray] = field(default_factory=dict)
    waveforms_last: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def breaths(self) -> int:
        """Number of breaths in the series."""
        return len(self.series.get("breath_index", ()))

    def hours(self) -> np.ndarray:
        """Breath end times in hours."""
        return np.asarray(self.series.get("t_end_s", np.empty(0))) / 3600.0

    def summary(self) -> dict[str, Any]:
        """First/last V_T and EELV."""
        out: dict[str, Any] = {}
        for key in ("tidal_volume_ml", "eelv_ml"):
            values = self.series.get(key)
            has = values is not None and len(values) > 0
            out[f"first_{key}"] = float(values[0]) if has else None
            out[f"last_{key}"] = float(values[-1]) if has else None
        return out

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (the CLI prints this)."""
        return {
            "bag": self.bag,
            "truncated": self.truncated,
            "source": self.source,
            "breaths": self.breaths,
            "simulated_hours": self.simulated_hours,
            "ttf_hours": self.ttf_hours,
            "events": [e.to_dict() for e in self.events],
            "series_summary": self.summary(),
            "metadata": _json_metadata(self.metadata),
        }


def _json_metadata(metadata: dict[str, dict[str, str]]) -> dict[str, Any]:
    """Metadata records with JSON-looking values decoded; bulky curves omitted."""
    out: dict[str, Any] = {}
    for name, record in metadata.items():
        if name == "static_curves":
            continue
        out[name] = {k: _maybe_json(v) for k, v in record.items()}
    return out


def _maybe_json(value: str) -> Any:
    if value[:1] in "[{":
        try:
            return json.loads(value)
        except ValueError:
            return value
    return value


class _StateBreaths:
    """Streaming per-breath metrics recomputed from ``/state`` samples."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []
        self.events: list[Event] = []
        self._cur: dict[str, float] | None = None
        self._p_ao: float | None = None

    def add(self, t: float, msg: Any) -> None:
        index = int(msg.breath_index)
        cur = self._cur
        if cur is None or index != cur["breath_index"]:
            self._finish()
            cur = self._cur = {"breath_index": index, "vmax": -np.inf, "vmin": np.inf}
        cur["t_end_s"] = t
        cur["p_ao_cmh2o"] = msg.p_ao_cmh2o
        if self._p_ao is not None and abs(msg.p_ao_cmh2o - self._p_ao) > 1e-6:
            self.events.append(Event(t, "cpap", float(msg.p_ao_cmh2o), self._p_ao))
        self._p_ao = float(msg.p_ao_cmh2o)
        # R_u in the state is the flow-dependent total; the commanded R_u,m is unknown here.
        cur["larynx_resistance_cmh2o_s_l"] = np.nan
        v = msg.volume_ml
        if v > cur["vmax"]:
            cur.update(vmax=v, va_ei=msg.v_a_ml, pel_ei=msg.p_el_cmh2o, f_rec_ei=msg.f_rec)
        if v < cur["vmin"]:
            cur.update(vmin=v, va_ee=msg.v_a_ml, pel_ee=msg.p_el_cmh2o)

    def _finish(self) -> None:
        cur = self._cur
        if cur is None:
            return
        dp = cur["pel_ei"] - cur["pel_ee"]
        loss = 1.0 - cur["f_rec_ei"]
        self.rows.append(
            {
                "breath_index": cur["breath_index"],
                "t_end_s": cur["t_end_s"],
                "tidal_volume_ml": cur["vmax"] - cur["vmin"],
                "eelv_ml": cur["vmin"],
                "eilv_ml": cur["vmax"],
                "f_rec_ei": cur["f_rec_ei"],
                "c_l_ml_cmh2o": (cur["va_ei"] - cur["va_ee"]) / dp if abs(dp) > 1e-9 else np.nan,
                "c_rs_ml_cmh2o": np.nan,
                "volume_loss_fraction": loss,
                "p_ao_cmh2o": cur["p_ao_cmh2o"],
                "larynx_resistance_cmh2o_s_l": cur["larynx_resistance_cmh2o_s_l"],
                "failed": float(loss >= FAILURE_LOSS),
            }
        )
        self._cur = None

    def finish(self, drop_last: bool) -> list[dict[str, float]]:
        """Close the open breath (dropped if incomplete, i.e. at the end of the bag)."""
        if drop_last:
            self._cur = None
        self._finish()
        return self.rows


class _Waveforms:
    """Keeps state samples of the first and the last N breaths."""

    def __init__(self, n: int = N_WAVE_BREATHS) -> None:
        self.n = n
        self.first: list[tuple] = []
        self.first_breaths: list[int] = []
        self.last: deque[list[tuple]] = deque(maxlen=n + 1)
        self._last_index: int | None = None

    def add(self, t: float, msg: Any) -> None:
        index = int(msg.breath_index)
        row = (t, index) + tuple(float(getattr(msg, f)) for f in WAVE_FIELDS)
        if index not in self.first_breaths and len(self.first_breaths) < self.n:
            self.first_breaths.append(index)
        if index in self.first_breaths:
            self.first.append(row)
        if index != self._last_index:
            self.last.append([])
            self._last_index = index
        self.last[-1].append(row)

    @staticmethod
    def _arrays(rows: list[tuple]) -> dict[str, np.ndarray]:
        if not rows:
            return {}
        data = np.asarray(rows, dtype=float)
        out = {"t_s": data[:, 0], "breath_index": data[:, 1]}
        for i, name in enumerate(WAVE_FIELDS):
            out[name] = data[:, 2 + i]
        return out

    def result(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(first N complete breaths, last N complete breaths before the end)."""
        groups = list(self.last)
        if len(groups) > self.n:
            groups = groups[:-1]  # the breath in progress at the end is incomplete
        last_rows = [row for group in groups[-self.n :] for row in group]
        return self._arrays(self.first), self._arrays(last_rows)


def _breath_row(t_log: int, msg: Any) -> dict[str, float]:
    """Series row from a BreathMetrics message."""
    t_end = float(msg.start_time_s + msg.duration_s)
    if t_end <= 0.0:
        t_end = stamp_s(msg, t_log)
    row = {name: float(getattr(msg, name, np.nan)) for name in BREATH_FIELDS if name != "t_end_s"}
    row["t_end_s"] = t_end
    row["failed"] = float(bool(msg.failed))
    return row


def _command_events(samples: list[tuple[float, str, float]]) -> list[Event]:
    """Events from command messages; repeated identical values are not events."""
    events: list[Event] = []
    last: dict[str, float] = {}
    for t, kind, value in sorted(samples, key=lambda s: s[0]):
        if kind in last and last[kind] == value:
            continue
        events.append(Event(t, kind, value, last.get(kind)))
        last[kind] = value
    return events


def _series_events(series: dict[str, np.ndarray]) -> list[Event]:
    """Events from changes of p_ao / larynx resistance across breaths."""
    events: list[Event] = []
    times = series.get("t_end_s", np.empty(0))
    for name, kind in _SERIES_EVENT_FIELDS.items():
        values = series.get(name)
        if values is None or len(values) < 2:
            continue
        changed = np.nonzero(np.abs(np.diff(values)) > 1e-9)[0] + 1
        events += [Event(float(times[i]), kind, float(values[i]), float(values[i - 1])) for i in changed]
    return sorted(events, key=lambda e: e.time_s)


def _to_series(rows: list[dict[str, float]]) -> dict[str, np.ndarray]:
    return {name: np.array([r[name] for r in rows], dtype=float) for name in BREATH_FIELDS}


def _ttf_hours(series: dict[str, np.ndarray]) -> float | None:
    failed = series.get("failed", np.empty(0))
    hits = np.nonzero(failed > 0.5)[0]
    return float(series["t_end_s"][hits[0]] / 3600.0) if len(hits) else None


def analyze_bag(path: str | Path, bag: Bag | None = None) -> AnalysisResult:
    """Analyse a bag directory / .mcap file (see module docstring)."""
    bag = bag or open_bag(path)
    topics = bag.topics
    state_topic = _find(topics, "/state")
    breath_topic = _find(topics, "/breath")
    command_topics = {_find(topics, t): k for t, k in EVENT_TOPICS.items() if _find(topics, t)}
    wanted = [t for t in (state_topic, breath_topic, *command_topics) if t]
    rows: list[dict[str, float]] = []
    state = _StateBreaths()
    waves = _Waveforms()
    commands: list[tuple[float, str, float]] = []
    t_min, t_max = None, None
    for topic, log_time, msg in bag.messages(wanted):
        t_min = log_time if t_min is None else min(t_min, log_time)
        t_max = log_time if t_max is None else max(t_max, log_time)
        if topic == breath_topic:
            rows.append(_breath_row(log_time, msg))
        elif topic == state_topic:
            t = stamp_s(msg, log_time)
            waves.add(t, msg)
            state.add(t, msg)
        else:
            commands.append((log_time * 1e-9, command_topics[topic], float(msg.data)))
    source = "breath" if rows else ("state" if state.rows or state._cur else "none")
    if not rows:
        rows = state.finish(drop_last=True)
    series = _to_series(rows)
    if commands:
        events = _command_events(commands)
    elif source == "state":
        events = state.events
    else:
        events = _series_events(series)
    first, last = waves.result()
    span = (t_max - t_min) * 1e-9 / 3600.0 if t_min is not None else 0.0
    return AnalysisResult(
        bag=str(path),
        truncated=bag.truncated,
        source=source,
        series=series,
        events=events,
        ttf_hours=_ttf_hours(series),
        simulated_hours=float(span),
        metadata=bag.metadata,
        waveforms_first=first,
        waveforms_last=last,
    )


def _find(topics: dict[str, str], name: str) -> str | None:
    """The recorded topic named ``name`` or ending in ``/name`` (namespaced patient)."""
    if name in topics:
        return name
    matches = sorted(t for t in topics if t.endswith(name))
    return matches[0] if matches else None
