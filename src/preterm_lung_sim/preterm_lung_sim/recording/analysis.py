"""Offline analysis of a recorded patient bag.

``analyze_bag(path)`` makes one streaming pass over the bag and returns an
:class:`AnalysisResult` with per-breath series (from ``/breath`` messages,
or recomputed from the ``/state`` waveform when no breath messages were
recorded), the time to failure (TTF), CPAP / larynx events and a few state
waveform excerpts used by :mod:`.plots`.

Only topics that are the patient's are analysed: the recorded schema name
and its field layout must match this version's message definitions
(:mod:`.definitions`); anything else is skipped with a warning naming it, and
a bag with nothing analysable raises :class:`~.bag_reader.BagError`.
Corrupt chunks skipped by the reader are reported as lost spans; when one
lies before the first failed breath (or the failure is not seen at all) the
TTF is flagged uncertain, with the interval the true TTF may lie in.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .bag_reader import Bag, BagError, ChunkView, Gap, open_bag
from .cdr import Layout, decode_records, layout, layout_from_schema
from .definitions import (
    BREATH_METRICS,
    FLOAT64,
    RESPIRATORY_STATE,
    TOPIC_TYPES,
    DefinitionError,
    normalize_type,
)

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
class RecordedChange:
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
    events: list[RecordedChange]
    ttf_hours: float | None
    simulated_hours: float
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    waveforms_first: dict[str, np.ndarray] = field(default_factory=dict)
    waveforms_last: dict[str, np.ndarray] = field(default_factory=dict)
    problem: str | None = None
    #: corrupt chunks the reader skipped (lost simulated spans)
    gaps: list[Gap] = field(default_factory=list)
    #: True when a lost span lies before the first failed breath (or no failure was seen)
    ttf_uncertain: bool = False
    #: (earliest, latest) hours the true TTF may be at, when uncertain (latest None: unknown)
    ttf_bounds_hours: tuple[float | None, float | None] | None = None
    #: what was skipped and why (foreign topics, definitions that differ)
    warnings: list[str] = field(default_factory=list)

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
            out[f"first_{key}"] = float(values[0]) if values is not None and has else None
            out[f"last_{key}"] = float(values[-1]) if values is not None and has else None
        return out

    def to_json_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (the CLI prints this)."""
        return {
            "bag": self.bag,
            "truncated": self.truncated,
            "problem": self.problem,
            "source": self.source,
            "breaths": self.breaths,
            "simulated_hours": self.simulated_hours,
            "ttf_hours": self.ttf_hours,
            "ttf_uncertain": self.ttf_uncertain,
            "ttf_bounds_hours": list(self.ttf_bounds_hours) if self.ttf_bounds_hours else None,
            "lost_spans": [g.to_dict() for g in self.gaps],
            "warnings": list(self.warnings),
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
    """JSON-encoded record values (structures, numbers, true/false/null) decoded."""
    try:
        decoded = json.loads(value)
    except ValueError:
        return value
    if isinstance(decoded, float) and not np.isfinite(decoded):
        return value  # NaN / Infinity are not JSON: keep the text
    return decoded


class TopicColumns:
    """Decode chosen fields of one topic from chunk views into numpy columns.

    Fixed-layout messages (per the bag's own schema) are decoded in bulk with
    numpy (:func:`.cdr.decode_records`); anything else falls back to the
    ``mcap_ros2`` dynamic decoder, message by message.  Missing fields are NaN.
    """

    def __init__(self, bag: Bag, topic: str, fields: tuple[str, ...]) -> None:
        self.bag, self.topic, self.fields = bag, topic, fields
        self.channel_ids = bag.channel_ids(topic)
        schema = bag.schema_of(topic)
        self.layout = None
        if schema is not None:
            text = schema.data.decode("utf-8", errors="replace")
            self.layout = layout_from_schema(schema.name, text)
        self._names = set(self.layout.names()) if self.layout else set()
        self._decoder: Any = None

    def read(self, view: ChunkView) -> tuple[np.ndarray, dict[str, np.ndarray]] | None:
        """(log times, {field: values}) of this topic's messages in ``view`` (None if none)."""
        parts = [view.index[c] for c in self.channel_ids if c in view.index]
        if not parts:
            return None
        rows = parts[0] if len(parts) == 1 else np.concatenate(parts)
        if len(rows) == 0:
            return None
        times = rows[:, 0]
        decoded = decode_records(view.data, rows[:, 1], self.layout) if self.layout else None
        if decoded is not None:
            nan = np.full(len(rows), np.nan)
            cols = {f: decoded[f].astype(float) if f in self._names else nan for f in self.fields}
            return times, cols
        return times, self._slow(view, rows[:, 1])

    def _slow(self, view: ChunkView, offsets: np.ndarray) -> dict[str, np.ndarray]:
        if self._decoder is None:
            self._decoder = self.bag._decoder(self.topic)
        values = {f: np.empty(len(offsets)) for f in self.fields}
        for i, off in enumerate(offsets.tolist()):
            msg = self._decoder(view.payload(off))
            for f in self.fields:
                values[f][i] = _field(msg, f)
        return values


def _field(msg: Any, dotted: str) -> float:
    value: Any = msg
    for part in dotted.split("."):
        value = getattr(value, part, None)
        if value is None:
            return np.nan
    try:
        return float(value)
    except (TypeError, ValueError):
        return np.nan


def stamps_s(cols: dict[str, np.ndarray], log_ns: np.ndarray) -> np.ndarray:
    """``header.stamp`` in seconds, or the log time where the stamp is zero/missing."""
    sec = cols.get("header.stamp.sec")
    if sec is None:
        return log_ns * 1e-9
    value = sec + cols["header.stamp.nanosec"] * 1e-9
    bad = ~(value > 0.0)
    if np.any(bad):
        value = np.where(bad, log_ns * 1e-9, value)
    return value


STATE_COLUMNS = (
    "header.stamp.sec",
    "header.stamp.nanosec",
    "breath_index",
    "p_ao_cmh2o",
    "volume_ml",
    "v_a_ml",
    "p_el_cmh2o",
    "f_rec",
    *WAVE_FIELDS,
)
BREATH_COLUMNS = (
    "header.stamp.sec",
    "header.stamp.nanosec",
    "start_time_s",
    "duration_s",
    *(f for f in BREATH_FIELDS if f != "t_end_s"),
)


class _StateBreaths:
    """Streaming per-breath metrics recomputed from ``/state`` samples (column batches)."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []
        self.events: list[RecordedChange] = []
        self._cur: dict[str, float] | None = None
        self._p_ao: float | None = None
        self._after_gap = False
        self._skip_breath: int | None = None

    def gap(self) -> None:
        """Samples were lost here: the breaths on either side are incomplete, drop them."""
        self._cur = None
        self._after_gap = True

    def add(self, t: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        index = cols["breath_index"]
        p_ao = cols["p_ao_cmh2o"]
        prev = np.concatenate(([self._p_ao if self._p_ao is not None else p_ao[0]], p_ao[:-1]))
        for i in np.flatnonzero(np.abs(p_ao - prev) > 1e-6).tolist():
            self.events.append(RecordedChange(float(t[i]), "cpap", float(p_ao[i]), float(prev[i])))
        self._p_ao = float(p_ao[-1])
        cuts = np.flatnonzero(np.diff(index) != 0) + 1
        bounds = [0, *cuts.tolist(), len(index)]
        vol = cols["volume_ml"]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            self._segment(t, cols, vol, a, b, int(index[a]))

    def _segment(
        self,
        t: np.ndarray,
        cols: dict[str, np.ndarray],
        vol: np.ndarray,
        a: int,
        b: int,
        index: int,
    ) -> None:
        if self._after_gap:  # the breath in progress when the lost span ended
            self._after_gap, self._skip_breath = False, index
        if index == self._skip_breath:
            return
        cur = self._cur
        if cur is None or index != cur["breath_index"]:
            self._finish()
            cur = self._cur = {"breath_index": index, "vmax": -np.inf, "vmin": np.inf}
        seg = vol[a:b]
        hi, lo = a + int(np.argmax(seg)), a + int(np.argmin(seg))
        cur["t_end_s"] = float(t[b - 1])
        cur["p_ao_cmh2o"] = float(cols["p_ao_cmh2o"][b - 1])
        # R_u in the state is the flow-dependent total; the commanded R_u,m is unknown here.
        cur["larynx_resistance_cmh2o_s_l"] = np.nan
        if vol[hi] > cur["vmax"]:
            cur.update(
                vmax=float(vol[hi]),
                va_ei=float(cols["v_a_ml"][hi]),
                pel_ei=float(cols["p_el_cmh2o"][hi]),
                f_rec_ei=float(cols["f_rec"][hi]),
            )
        if vol[lo] < cur["vmin"]:
            cur.update(
                vmin=float(vol[lo]),
                va_ee=float(cols["v_a_ml"][lo]),
                pel_ee=float(cols["p_el_cmh2o"][lo]),
            )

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
                "tidal_volume_ml": cur["va_ei"] - cur["va_ee"],  # alveolar, as the model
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

    @property
    def started(self) -> bool:
        return bool(self.rows) or self._cur is not None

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
        self.first: list[np.ndarray] = []
        self.first_breaths: list[int] = []
        self.last: deque[list[np.ndarray]] = deque(maxlen=n + 1)
        self._last_index: int | None = None

    def add(self, t: np.ndarray, cols: dict[str, np.ndarray]) -> None:
        index = cols["breath_index"]
        table = np.column_stack([t, index, *(cols[f] for f in WAVE_FIELDS)])
        cuts = np.flatnonzero(np.diff(index) != 0) + 1
        bounds = [0, *cuts.tolist(), len(index)]
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            breath = int(index[a])
            if breath not in self.first_breaths and len(self.first_breaths) < self.n:
                self.first_breaths.append(breath)
            if breath in self.first_breaths:
                self.first.append(table[a:b])
            if breath != self._last_index:
                self.last.append([])
                self._last_index = breath
            self.last[-1].append(table[a:b])

    @staticmethod
    def _arrays(parts: list[np.ndarray]) -> dict[str, np.ndarray]:
        if not parts:
            return {}
        data = np.concatenate(parts)
        out = {"t_s": data[:, 0], "breath_index": data[:, 1]}
        for i, name in enumerate(WAVE_FIELDS):
            out[name] = data[:, 2 + i]
        return out

    def result(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """(first N complete breaths, last N complete breaths before the end)."""
        groups = list(self.last)
        if len(groups) > self.n:
            groups = groups[:-1]  # the breath in progress at the end is incomplete
        last_parts = [part for group in groups[-self.n :] for part in group]
        return self._arrays(self.first), self._arrays(last_parts)


def _breath_rows(log_ns: np.ndarray, cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Series columns from a batch of BreathMetrics messages."""
    t_end = cols["start_time_s"] + cols["duration_s"]
    bad = ~(t_end > 0.0)
    if np.any(bad):
        t_end = np.where(bad, stamps_s(cols, log_ns), t_end)
    out = {name: cols[name] for name in BREATH_FIELDS if name not in ("t_end_s", "failed")}
    out["t_end_s"] = t_end
    out["failed"] = (cols["failed"] != 0).astype(float)
    return out


def _command_events(samples: list[tuple[float, str, float]]) -> list[RecordedChange]:
    """Events from command messages; repeated identical values are not events."""
    events: list[RecordedChange] = []
    last: dict[str, float] = {}
    for t, kind, value in sorted(samples, key=lambda s: s[0]):
        if kind in last and last[kind] == value:
            continue
        events.append(RecordedChange(t, kind, value, last.get(kind)))
        last[kind] = value
    return events


def _series_events(series: dict[str, np.ndarray]) -> list[RecordedChange]:
    """Events from changes of p_ao / larynx resistance across breaths."""
    events: list[RecordedChange] = []
    times = series.get("t_end_s", np.empty(0))
    for name, kind in _SERIES_EVENT_FIELDS.items():
        values = series.get(name)
        if values is None or len(values) < 2:
            continue
        changed = np.nonzero(np.abs(np.diff(values)) > 1e-9)[0] + 1
        events += [
            RecordedChange(float(times[i]), kind, float(values[i]), float(values[i - 1]))
            for i in changed
        ]
    return sorted(events, key=lambda e: e.time_s)


def topic_columns(
    bag: Bag, topic: str, fields: tuple[str, ...]
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """All messages of ``topic`` as (log times ns, {dotted field: float array}).

    Fixed-layout types are decoded in bulk; memory is that of the result.
    """
    reader = TopicColumns(bag, topic, fields)
    times: list[np.ndarray] = []
    cols: dict[str, list[np.ndarray]] = {f: [] for f in fields}
    for view in bag.iter_chunks([topic]):
        got = reader.read(view)
        if got is None:
            continue
        times.append(got[0])
        for f in fields:
            cols[f].append(got[1][f])
    if not times:
        return np.zeros(0, dtype=np.int64), {f: np.zeros(0) for f in fields}
    return np.concatenate(times), {f: np.concatenate(v) for f, v in cols.items()}


def _ends_at_failure(bag: Bag, state: _StateBreaths) -> bool:
    """True if the recording stopped at the end of the failing breath (batch ``result``).

    The open breath at the end of a ``/state`` stream is normally incomplete and
    dropped; a run stopped at failure ends exactly with the failing breath.
    """
    cur = state._cur
    try:
        fail_s = float(bag.metadata.get("result", {}).get("failure_time_s", "null"))
    except ValueError:
        return False
    return cur is not None and not bag.truncated and abs(cur["t_end_s"] - fail_s) < 1e-6


def _to_series(rows: list[dict[str, float]]) -> dict[str, np.ndarray]:
    return {name: np.array([r[name] for r in rows], dtype=float) for name in BREATH_FIELDS}


def _concat_series(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {name: np.concatenate([p[name] for p in parts]).astype(float) for name in BREATH_FIELDS}


def _ttf_hours(series: dict[str, np.ndarray]) -> float | None:
    failed = series.get("failed", np.empty(0))
    hits = np.nonzero(failed > 0.5)[0]
    return float(series["t_end_s"][hits[0]] / 3600.0) if len(hits) else None


def analyze_bag(path: str | Path, bag: Bag | None = None) -> AnalysisResult:
    """Analyse a bag directory / .mcap file (see module docstring)."""
    bag = bag or open_bag(path)
    warnings: list[str] = []
    state_topic = _usable(bag, "/state", STATE_COLUMNS, warnings)
    breath_topic = _usable(bag, "/breath", BREATH_COLUMNS, warnings)
    command_topics: dict[str, str] = {}
    for name, kind in EVENT_TOPICS.items():
        found = _usable(bag, name, ("data",), warnings)
        if found:
            command_topics[found] = kind
    foreign = _foreign_topics(bag)
    if foreign:
        warnings.append(f"ignored topics that are not the patient's: {_list(foreign)}")
    if state_topic is None and breath_topic is None:
        reasons = "; ".join(warnings) if warnings else "no /state or /breath topic"
        raise BagError(f"nothing to analyse in {path}: {reasons}")
    readers: dict[str, TopicColumns] = {}
    if breath_topic:
        readers[breath_topic] = TopicColumns(bag, breath_topic, BREATH_COLUMNS)
    if state_topic:
        readers[state_topic] = TopicColumns(bag, state_topic, STATE_COLUMNS)
    for topic in command_topics:
        readers[topic] = TopicColumns(bag, topic, ("data",))
    breath_parts: list[dict[str, np.ndarray]] = []
    state = _StateBreaths()
    waves = _Waveforms()
    commands: list[tuple[float, str, float]] = []
    t_min, t_max = None, None
    gaps_seen = 0
    for view in bag.iter_chunks(list(readers)):
        if len(bag.gaps) != gaps_seen:  # the reader skipped a corrupt chunk before this one
            gaps_seen = len(bag.gaps)
            state.gap()
        for topic, reader in readers.items():
            got = reader.read(view)
            if got is None:
                continue
            log_ns, cols = got
            lo, hi = int(log_ns.min()), int(log_ns.max())
            t_min = lo if t_min is None else min(t_min, lo)
            t_max = hi if t_max is None else max(t_max, hi)
            if topic == breath_topic:
                breath_parts.append(_breath_rows(log_ns, cols))
            elif topic == state_topic:
                t = stamps_s(cols, log_ns)
                waves.add(t, cols)
                if not breath_parts:
                    state.add(t, cols)
            else:
                kind = command_topics[topic]
                commands += [
                    (ns * 1e-9, kind, float(v))
                    for ns, v in zip(log_ns.tolist(), cols["data"].tolist(), strict=True)
                ]
    if breath_parts:
        source = "breath"
        series = _concat_series(breath_parts)
    else:
        source = "state" if state.started else "none"
        series = _to_series(state.finish(drop_last=not _ends_at_failure(bag, state)))
    if commands:
        events = _command_events(commands)
    elif source == "state":
        events = state.events
    else:
        events = _series_events(series)
    first, last = waves.result()
    span = (t_max - t_min) * 1e-9 / 3600.0 if t_min is not None and t_max is not None else 0.0
    ttf = _ttf_hours(series)
    uncertain, bounds = _ttf_uncertainty(series, bag.gaps, sticky=source == "breath")
    return AnalysisResult(
        bag=str(path),
        truncated=bag.truncated,
        source=source,
        series=series,
        events=events,
        ttf_hours=ttf,
        simulated_hours=float(span),
        metadata=bag.metadata,
        waveforms_first=first,
        waveforms_last=last,
        problem=bag.problem,
        gaps=list(bag.gaps),
        ttf_uncertain=uncertain,
        ttf_bounds_hours=bounds,
        warnings=warnings,
    )


def _ttf_uncertainty(
    series: dict[str, np.ndarray], gaps: list[Gap], sticky: bool
) -> tuple[bool, tuple[float | None, float | None] | None]:
    """Is the TTF uncertain because of lost spans, and between which hours can it be?

    The TTF is the end of the first failed breath.  A recorded ``failed`` flag
    is sticky (``BreathMetrics.failed`` stays true once the criterion is met),
    so a lost span only hides the failure when the first breath read after it
    is already failed, or when nothing readable follows it and no failure was
    seen before it.  Without that guarantee (``sticky`` False: breaths
    recomputed from ``/state``), any lost span before the first failed breath,
    or any lost span at all when none failed, makes the TTF uncertain.
    Returns (uncertain, (earliest, latest) hours; latest None = not bounded).
    """
    if not gaps:
        return False, None
    t_end = np.asarray(series.get("t_end_s", np.empty(0)), dtype=float)
    failed = np.asarray(series.get("failed", np.empty(0)), dtype=float) > 0.5
    hits = np.flatnonzero(failed)
    ttf_s = float(t_end[hits[0]]) if len(hits) else None
    lower: float | None = None
    for gap in gaps:
        g_start = 0.0 if gap.start_ns is None else gap.start_ns * 1e-9
        g_end = np.inf if gap.end_ns is None else gap.end_ns * 1e-9
        if ttf_s is not None and g_start >= ttf_s:
            continue  # after the failure: it cannot hide an earlier one
        after = np.flatnonzero(t_end > g_end)
        if sticky and ttf_s is not None and len(after) and not failed[after[0]]:
            continue  # a breath after the gap is not failed yet: the failure is later
        if sticky and ttf_s is None and len(after):
            continue  # the breaths after it are not failed: no failure was hidden
        before = t_end[t_end <= g_start]
        bound = float(before[-1]) if len(before) else g_start
        lower = bound if lower is None else min(lower, bound)
    if lower is None:
        return False, None
    return True, (lower / 3600.0, None if ttf_s is None else ttf_s / 3600.0)


#: Recorded type of each topic the analysis reads (by the name's last component).
ANALYSED_TYPES = {
    "/state": RESPIRATORY_STATE,
    "/breath": BREATH_METRICS,
    "/cpap_pressure": FLOAT64,
    "/larynx_resistance": FLOAT64,
}


def _list(items: list[str], limit: int = 8) -> str:
    more = f", ... ({len(items) - limit} more)" if len(items) > limit else ""
    return ", ".join(items[:limit]) + more


def _definition_problem(
    bag: Bag, topic: str, expected: str, needed: tuple[str, ...]
) -> tuple[str | None, str | None]:
    """(reason to skip ``topic``, warning) from its recorded schema vs our definition."""
    schema = bag.schema_of(topic)
    if schema is None:
        return f"{topic} has no schema", None
    try:
        name = normalize_type(schema.name)
    except DefinitionError:
        name = schema.name
    if name != expected:
        return f"{topic} has type {schema.name or '(none)'}, expected {expected}", None
    text = schema.data.decode("utf-8", errors="replace")
    theirs = layout_from_schema(schema.name, text)
    if theirs is None:
        return f"{topic}: its {expected} definition is not the patient's (unparsable)", None
    try:
        ours: Layout | None = layout(expected)
    except DefinitionError:
        ours = None
    have = {n: f for n, f, _ in theirs.fields}
    want = {n: f for n, f, _ in ours.fields} if ours else {}
    missing = [n for n in needed if n not in have]
    retyped = [n for n in needed if n in have and n in want and have[n] != want[n]]
    if missing or retyped:
        parts = []
        if missing:
            parts.append(f"missing {_list(missing, 5)}")
        if retyped:
            parts.append(f"other types for {_list(retyped, 5)}")
        return f"{topic}: its {expected} definition differs from ours ({'; '.join(parts)})", None
    if ours is not None and [(n, f) for n, f, _ in theirs.fields] != [
        (n, f) for n, f, _ in ours.fields
    ]:
        return None, (
            f"{topic}: its {expected} definition differs from this version's; "
            "read by field name"
        )
    return None, None


def _usable(bag: Bag, name: str, needed: tuple[str, ...], warnings: list[str]) -> str | None:
    """The recorded topic ``name`` (or ``.../name``) whose schema is ours; warn about others."""
    expected = ANALYSED_TYPES[name]
    candidates = [t for t in sorted(bag.topics) if t == name or t.endswith(name)]
    candidates.sort(key=lambda t: t != name)
    reasons: list[str] = []
    for topic in candidates:
        reason, warning = _definition_problem(bag, topic, expected, needed)
        if reason is None:
            if warning:
                warnings.append(warning)
            return topic
        reasons.append(reason)
    if reasons:
        warnings.append(f"skipped {'; '.join(reasons)}")
    return None


def _foreign_topics(bag: Bag) -> list[str]:
    """Topics that are not one of the patient's (by name and type), as ``topic (type)``."""
    out = []
    for topic, msgtype in sorted(bag.topics.items()):
        base = "/" + topic.rsplit("/", 1)[-1]
        try:
            full = normalize_type(msgtype)
        except DefinitionError:
            full = msgtype
        known = TOPIC_TYPES.get(base) == full or full.startswith("preterm_lung_msgs/")
        if not known and base not in ANALYSED_TYPES:
            out.append(f"{topic} ({msgtype})")
    return out
