"""A pressure/flow recording to fit: read (CSV or rosbag2 MCAP), checked, cleaned.

Channels (units fixed, sign: flow > 0 is inspiration, into the infant):

* ``p_ao_cmh2o``: airway-opening pressure (cmH2O): the model's *input*
  (the CPAP command, piecewise constant);
* ``flow_ml_s``: airway flow at the prongs (ml/s): fitted;
* ``p_es_cmh2o`` (optional): esophageal pressure, read as the model's
  pleural pressure P_pl (cmH2O): fitted when given.

EDF/BDF files (``.edf``, ``.bdf``, EDF+C and BDF+C too) are read with pyedflib: a
channel is chosen by its signal label (options, or the first label among
:data:`_EDF_LABELS`), each at its own sample rate, converted from the unit in
its header (:data:`FLOW_UNITS`, :data:`PRESSURE_UNITS`); discontinuous EDF+D is refused.

Bags are read with the recording package (:func:`recording.analysis.topic_columns`,
no decoding of our own). A channel is named ``TOPIC[:FIELD]``; a Float64 topic
needs no field (``data``). Defaults: ``/state:p_ao_cmh2o`` and
``/state:flow_ml_s`` (``/flow`` when the bag has no ``/state``); P_es only when
asked for (this project's bags carry it as ``/state:p_pl_cmh2o`` or
``/pleural_pressure``).

Cleaning (:func:`prepare`) raises :class:`FitError` (one line) when nothing
can be fitted -- no flow, flat flow, fewer than one complete breath, mostly
missing or clipped samples, a fitted channel too slow for the breathing -- and
otherwise drops what it must and says so in :attr:`Prepared.notes`: NaN gaps,
clipped (saturated) samples, the first (partial) breath, channels resampled
onto the flow's time grid.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyedflib

from preterm_lung_sim.recording.analysis import stamps_s, topic_columns
from preterm_lung_sim.recording.bag_reader import BagError, open_bag

from .errors import FitError

#: Fewest samples per breath a fitted channel needs.
MIN_SAMPLES_PER_BREATH = 10
#: Largest fraction of flow samples that may be missing or clipped.
MAX_DROPPED_FRACTION = 0.5
#: A run of at least this many samples at the channel's extreme is clipping.
CLIP_RUN = 3
#: P_ao steps smaller than this (cmH2O) are one CPAP level.
P_AO_LEVEL_STEP_CMH2O = 0.5

DEFAULT_PRESSURE = "/state:p_ao_cmh2o"
DEFAULT_FLOW = "/state:flow_ml_s"
FALLBACK_FLOW = "/flow"

_CSV_NAMES = {
    "time": ("time", "t", "t_s", "time_s"),
    "p_ao": ("p_ao", "pao", "p_ao_cmh2o", "paw", "pressure"),
    "flow": ("flow", "flow_ml_s", "v_dot", "vdot"),
    "p_es": ("p_es", "pes", "p_es_cmh2o", "p_pl", "p_pl_cmh2o"),
}


@dataclass
class Channel:
    """One recorded signal: times (s) and values."""

    name: str
    t_s: np.ndarray
    values: np.ndarray

    @property
    def rate_hz(self) -> float:
        dt = np.diff(self.t_s)
        dt = dt[np.isfinite(dt) & (dt > 0)]
        return float(1.0 / np.median(dt)) if len(dt) else 0.0


@dataclass
class Recording:
    """What was read, before any checking."""

    source: str
    flow: Channel | None
    p_ao: Channel | None
    p_es: Channel | None = None
    notes: list[str] = field(default_factory=list)


@dataclass
class Prepared:
    """A checked recording on one uniform time grid (the flow's), ready to fit."""

    source: str
    t_s: np.ndarray  # times of the fitted samples, from 0 at the first kept sample
    flow_ml_s: np.ndarray
    flow_ok: np.ndarray  # bool: sample enters the fit
    p_es_cmh2o: np.ndarray | None
    p_es_ok: np.ndarray | None
    p_ao_levels: list[tuple[float, float]]  # (from t_s, level cmH2O), first at 0
    rate_hz: float
    onsets_s: np.ndarray  # inspiration onsets (same clock as t_s)
    t_origin_s: float  # recording time of t_s = 0
    notes: list[str] = field(default_factory=list)

    @property
    def period_s(self) -> float:
        """Mean breath period from the onsets (:func:`breath_period_s`)."""
        return breath_period_s(self.onsets_s)

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0])

    @property
    def channels(self) -> list[str]:
        return ["flow"] + (["p_es"] if self.p_es_cmh2o is not None else [])


# ----------------------------------------------------------------------- reading
def read_csv(path: str | Path) -> Recording:
    """``time,P_ao,flow[,P_es]`` (s, cmH2O, ml/s, cmH2O), with or without a header row."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FitError(f"cannot read '{path}': no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FitError(f"cannot read '{path}' as a CSV text file: {exc}") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and any(c.strip() for c in r)]
    if not rows:
        raise FitError(f"'{path}': the CSV file is empty")
    order = ["time", "p_ao", "flow", "p_es"]
    header = [c.strip().lower() for c in rows[0]]
    if not _numeric_row(rows[0]):
        cols: dict[str, int] = {}
        for key, names in _CSV_NAMES.items():
            for i, h in enumerate(header):
                if h in names or h.split("[")[0].strip() in names:
                    cols[key] = i
                    break
        missing = [k for k in ("time", "p_ao", "flow") if k not in cols]
        if missing:
            raise FitError(f"'{path}': no {', '.join(missing)} column in the header "
                           f"({', '.join(header)}); expected time,P_ao,flow[,P_es]")
        rows = rows[1:]
    else:
        cols = {k: i for i, k in enumerate(order[: len(rows[0])])}
        if len(rows[0]) < 3:
            raise FitError(f"'{path}': expected at least 3 columns time,P_ao,flow[,P_es]")
    width = max(cols.values()) + 1
    data = np.full((len(rows), width), np.nan)
    for n, row in enumerate(rows):
        for key, i in cols.items():
            cell = row[i].strip() if i < len(row) else ""
            try:
                data[n, i] = float(cell) if cell and cell.lower() != "nan" else np.nan
            except ValueError:
                raise FitError(f"'{path}' line {n + 2}: {key} = {cell!r} is not a number") \
                    from None
    t = data[:, cols["time"]]
    rec = Recording(str(path), Channel("flow", t, data[:, cols["flow"]]),
                    Channel("p_ao", t, data[:, cols["p_ao"]]))
    if "p_es" in cols:
        rec.p_es = Channel("p_es", t, data[:, cols["p_es"]])
    return rec


def _numeric_row(row: list[str]) -> bool:
    try:
        [float(c) for c in row]
    except ValueError:
        return False
    return True


def _split_topic(spec: str) -> tuple[str, str]:
    topic, _, fieldname = spec.partition(":")
    return topic, fieldname or "data"


def _bag_channel(bag: object, spec: str, name: str) -> Channel | None:

    topic, fieldname = _split_topic(spec)
    topics = bag.topics  # type: ignore[attr-defined]
    if topic not in topics:
        return None
    fields = ("header.stamp.sec", "header.stamp.nanosec", fieldname)
    try:
        log_ns, cols = topic_columns(bag, topic, fields)  # type: ignore[arg-type]
    except Exception as exc:  # noqa: BLE001 - a foreign or broken topic is one line
        raise FitError(f"cannot read {name} from '{spec}': {exc}") from None
    values = np.asarray(cols[fieldname], dtype=float)
    if len(values) and np.all(np.isnan(values)):
        raise FitError(f"topic {topic} has no numeric field '{fieldname}' (give "
                       f"--{name.replace('_', '-')}-topic TOPIC:FIELD)")
    return Channel(name, stamps_s(cols, log_ns), values)


def read_bag(path: str | Path, pressure: str | None = None, flow: str | None = None,
             pes: str | None = None) -> Recording:
    """Channels of a rosbag2 MCAP (directory or ``.mcap``)."""

    try:
        bag = open_bag(path)
    except BagError as exc:
        raise FitError(str(exc)) from None
    topics = bag.topics
    if flow is None:
        flow = DEFAULT_FLOW if _split_topic(DEFAULT_FLOW)[0] in topics else FALLBACK_FLOW
    if pressure is None:
        pressure = DEFAULT_PRESSURE
    flow_ch = _bag_channel(bag, flow, "flow")
    if flow_ch is None:
        raise FitError(f"'{path}' has no flow topic {_split_topic(flow)[0]} (topics: "
                       f"{', '.join(sorted(topics)) or 'none'}); give --flow-topic TOPIC[:FIELD]")
    p_ch = _bag_channel(bag, pressure, "p_ao")
    if p_ch is None:
        raise FitError(f"'{path}' has no pressure topic {_split_topic(pressure)[0]} (topics: "
                       f"{', '.join(sorted(topics))}); give --pressure-topic TOPIC[:FIELD]")
    rec = Recording(str(path), flow_ch, p_ch)
    if pes is not None:
        rec.p_es = _bag_channel(bag, pes, "p_es")
        if rec.p_es is None:
            raise FitError(f"'{path}' has no P_es topic {_split_topic(pes)[0]}")
    if bag.truncated:
        rec.notes.append("the bag is truncated: every readable message was used")
    return rec


#: Default EDF signal labels (compared lower-case, spaces and underscores removed).
_EDF_LABELS = {
    "p_ao": ("pao", "paocmh2o", "paw", "pressure", "airwaypressure", "pmask", "pprox", "cpap"),
    "flow": ("flow", "flowmls", "airflow", "vdot", "flowrate"),
    "p_es": ("pes", "pescmh2o", "esophagealpressure", "oesophagealpressure", "ppl"),
}
#: EDF physical dimensions of flow (lower-case, no spaces) -> factor to ml/s.
FLOW_UNITS = {"ml/s": 1.0, "l/s": 1000.0, "l/min": 1000.0 / 60.0, "lpm": 1000.0 / 60.0,
              "ml/min": 1.0 / 60.0}
#: EDF physical dimensions of pressure -> factor to cmH2O.
PRESSURE_UNITS = {"cmh2o": 1.0, "mbar": 1.0197162, "hpa": 1.0197162, "kpa": 10.197162,
                  "pa": 0.010197162}


def _edf_key(label: str) -> str:
    return label.strip().lower().replace(" ", "").replace("_", "").replace("-", "")


def _edf_channel(reader: pyedflib.EdfReader, path: Path, labels: list[str], name: str,
                 wanted: str | None, option: str) -> Channel | None:
    keys = [_edf_key(x) for x in labels]
    if wanted is not None:
        if _edf_key(wanted) not in keys:
            raise FitError(f"'{path}' has no signal labelled '{wanted}' (signals: "
                           f"{', '.join(labels)}); give {option} LABEL")
        i = keys.index(_edf_key(wanted))
    else:
        hits = [k for k, key in enumerate(keys) if key in _EDF_LABELS[name]]
        if not hits:
            return None
        i = hits[0]
    unit = reader.getPhysicalDimension(i).strip()
    table, kind = (FLOW_UNITS, "flow") if name == "flow" else (PRESSURE_UNITS, "pressure")
    factor = table.get(unit.lower().replace(" ", ""))
    if factor is None:
        raise FitError(f"'{path}' signal '{labels[i]}': unit '{unit}' is not a {kind} unit "
                       f"this reader knows ({', '.join(table)})")
    rate = float(reader.getSampleFrequency(i))
    values = np.asarray(reader.readSignal(i), dtype=float) * factor
    return Channel(name, np.arange(len(values)) / rate, values)


def read_edf(path: str | Path, pressure: str | None = None, flow: str | None = None,
             pes: str | None = None) -> Recording:
    """Channels of an EDF/BDF file by signal label (see the module docstring)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(256)
    except OSError as exc:
        raise FitError(f"cannot read '{path}': {exc.strerror or exc}") from None
    if head[192:197] in (b"EDF+D", b"BDF+D"):
        raise FitError(f"'{path}' is a discontinuous EDF+D file: export the continuous part "
                       "(EDF+C) or a CSV")
    try:
        reader = pyedflib.EdfReader(str(p))
    except OSError as exc:
        raise FitError(f"cannot read '{path}' as EDF/BDF: {str(exc).strip()}") from None
    try:
        labels = [str(x) for x in reader.getSignalLabels()]
        flow_ch = _edf_channel(reader, p, labels, "flow", flow, "--flow-label")
        if flow_ch is None:
            raise FitError(f"'{path}' has no flow signal (signals: {', '.join(labels)}); give "
                           "--flow-label LABEL")
        p_ch = _edf_channel(reader, p, labels, "p_ao", pressure, "--pressure-label")
        if p_ch is None:
            raise FitError(f"'{path}' has no airway-pressure signal (signals: "
                           f"{', '.join(labels)}); give --pressure-label LABEL")
        rec = Recording(str(path), flow_ch, p_ch)
        if pes is not None:
            rec.p_es = _edf_channel(reader, p, labels, "p_es", pes, "--pes-label")
    finally:
        reader.close()
    return rec


def read_recording(path: str | Path, pressure: str | None = None, flow: str | None = None,
                   pes: str | None = None, *, pressure_label: str | None = None,
                   flow_label: str | None = None, pes_label: str | None = None) -> Recording:
    """A CSV file, an EDF/BDF file or a bag, by its name.

    ``pressure``/``flow``/``pes`` are bag topics (``TOPIC[:FIELD]``); the ``*_label``
    arguments are EDF signal labels.
    """
    p = Path(path)
    if not p.exists():
        raise FitError(f"cannot read '{path}': no such file or directory")
    topics = any(x is not None for x in (pressure, flow, pes))
    labels = any(x is not None for x in (pressure_label, flow_label, pes_label))
    is_edf = p.suffix.lower() in (".edf", ".bdf")
    if labels and not is_edf:
        raise FitError("--pressure-label/--flow-label/--pes-label apply to EDF files; bags "
                       "take --pressure-topic/--flow-topic/--pes-topic, CSV files columns "
                       "time,P_ao,flow[,P_es]")
    if topics and (is_edf or p.suffix.lower() in (".csv", ".txt")):
        raise FitError("--pressure-topic/--flow-topic/--pes-topic apply to bags; CSV files "
                       "take columns time,P_ao,flow[,P_es], EDF files --pressure-label/"
                       "--flow-label/--pes-label")
    if p.suffix.lower() in (".csv", ".txt"):
        return read_csv(p)
    if is_edf:
        return read_edf(p, pressure_label, flow_label, pes_label)
    return read_bag(p, pressure, flow, pes)


# ---------------------------------------------------------------------- cleaning
def _sorted_unique(ch: Channel) -> Channel:
    ok = np.isfinite(ch.t_s)
    t, v = ch.t_s[ok], ch.values[ok]
    order = np.argsort(t, kind="stable")
    t, v = t[order], v[order]
    keep = np.concatenate(([True], np.diff(t) > 0)) if len(t) else np.zeros(0, bool)
    return Channel(ch.name, t[keep], v[keep])


def clipped_mask(values: np.ndarray) -> np.ndarray:
    """Samples in runs of >= CLIP_RUN at the channel's maximum or minimum (saturation)."""
    out = np.zeros(len(values), dtype=bool)
    finite = values[np.isfinite(values)]
    if len(finite) == 0:
        return out
    span = float(finite.max() - finite.min())
    tol = 1e-9 * max(span, 1e-12)
    for extreme in (finite.max(), finite.min()):
        at = np.abs(values - extreme) <= tol
        # runs of consecutive True
        edges = np.diff(np.concatenate(([0], at.astype(np.int8), [0])))
        starts, stops = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
        for a, b in zip(starts, stops, strict=True):
            if b - a >= CLIP_RUN:
                out[a:b] = True
    return out


def _gaps(mask: np.ndarray) -> int:
    edges = np.diff(np.concatenate(([0], mask.astype(np.int8), [0])))
    return int(np.sum(edges == 1))


def inspiration_onsets(t: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Times where flow turns from expiration to inspiration (hysteresis 10% of the swing)."""
    ok = np.isfinite(flow)
    if ok.sum() < 3:
        return np.zeros(0)
    lo, hi = np.percentile(flow[ok], [5, 95])
    h = 0.1 * (hi - lo) / 2.0
    onsets: list[float] = []
    state = 0  # -1 expiring, +1 inspiring
    last_cross = math.nan
    prev_t, prev_f = math.nan, math.nan
    for ti, fi in zip(t, flow, strict=True):
        if not math.isfinite(fi):
            state, last_cross = 0, math.nan  # a gap: start over
            prev_t = math.nan
            continue
        if math.isfinite(prev_t) and prev_f <= 0.0 < fi:
            last_cross = prev_t + (ti - prev_t) * (-prev_f) / (fi - prev_f)
        if fi < -h:
            state = -1
        elif fi > h:
            if state == -1 and math.isfinite(last_cross):
                onsets.append(last_cross)
            state = 1
        prev_t, prev_f = ti, fi
    return np.asarray(onsets)


def breath_period_s(onsets: np.ndarray) -> float:
    """Mean breath period: the span of the onsets over the breaths in it.

    The breaths are counted in units of the median onset interval, not as onsets - 1:
    an onset lost in a NaN gap (the detector starts over after a gap) would otherwise
    lengthen the period by one breath in the span (22 breaths with one lost: 57 br/min
    for 60, and the fit started from there ended far off). Without lost onsets the count
    is onsets - 1, as before.
    """
    span = float(onsets[-1] - onsets[0])
    breaths = max(1, int(round(span / float(np.median(np.diff(onsets))))))
    return span / breaths


def _levels(t: np.ndarray, p_ao: np.ndarray) -> tuple[list[tuple[float, float]], list[str]]:
    """Piecewise-constant CPAP levels of P_ao (1 s running median, steps >= 0.5 cmH2O)."""
    notes: list[str] = []
    ok = np.isfinite(p_ao)
    if not ok.any():
        return [(0.0, 0.0)], ["P_ao has no valid sample: fitted at P_ao = 0 cmH2O"]
    if not ok.all():
        p_ao = np.interp(t, t[ok], p_ao[ok])
        notes.append(f"P_ao: {int((~ok).sum())} missing samples interpolated")
    rate = 1.0 / float(np.median(np.diff(t)))
    k = max(1, int(round(rate)))  # ~1 s window
    pad = np.pad(p_ao, (k // 2, k - 1 - k // 2), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, k)
    smooth = np.median(windows, axis=1)
    starts, current = [0], float(smooth[0])
    for i, v in enumerate(smooth):
        if abs(v - current) >= P_AO_LEVEL_STEP_CMH2O:
            starts.append(i)
            current = float(v)
    # a ramp crossed in several steps is one change: keep the last start of each run of
    # starts closer than the window
    starts = [a for a, nxt in zip(starts, starts[1:] + [len(t) + k], strict=True)
              if nxt - a >= k or a == 0]
    ends = starts[1:] + [len(t)]
    levels = []
    for a, b in zip(starts, ends, strict=True):
        inner = p_ao[min(a + k // 2, b - 1): max(b - k // 2, a + 1)]  # away from the ramps
        levels.append((float(t[a] - t[0]), float(np.round(np.median(inner), 2))))
    if any(lv < 0.0 or lv > 30.0 for _, lv in levels):
        raise FitError(f"P_ao level {levels[0][1]:g} cmH2O is outside the CPAP range [0, 30] "
                       "(is the pressure channel right?)")
    if len(levels) > 1:
        notes.append("P_ao steps: " + ", ".join(f"{lv:g} cmH2O from {t0:.1f} s"
                                                for t0, lv in levels))
    return levels, notes


def prepare(rec: Recording, max_duration_s: float | None = None) -> Prepared:
    """Check and clean a recording (see the module docstring)."""
    notes = list(rec.notes)
    if rec.flow is None:
        raise FitError(f"'{rec.source}': no flow channel")
    if rec.p_ao is None:
        raise FitError(f"'{rec.source}': no pressure (P_ao) channel")
    flow = _sorted_unique(rec.flow)
    if len(flow.t_s) < MIN_SAMPLES_PER_BREATH:
        raise FitError(f"'{rec.source}': {len(flow.t_s)} flow samples: too short to hold one "
                       "breath")
    dt = np.diff(flow.t_s)
    dt_med = float(np.median(dt))
    if np.any(np.abs(dt - dt_med) > 0.25 * dt_med):
        irregular = int(np.sum(np.abs(dt - dt_med) > 0.25 * dt_med))
        big = dt > 1.5 * dt_med
        if np.all(np.abs(dt[~big] - dt_med) <= 0.25 * dt_med):  # missing samples only
            grid = np.arange(flow.t_s[0], flow.t_s[-1] + 0.5 * dt_med, dt_med)
            idx = np.clip(np.searchsorted(flow.t_s, grid), 0, len(flow.t_s) - 1)
            near = np.abs(flow.t_s[idx] - grid) <= 0.25 * dt_med
            values = np.where(near, flow.values[idx], np.nan)
            notes.append(f"flow: {int((~near).sum())} missing samples (time gaps) dropped")
            flow = Channel("flow", grid, values)
        else:
            raise FitError(f"'{rec.source}': flow sample times are irregular ({irregular} of "
                           f"{len(dt)} intervals differ from {dt_med * 1e3:.2f} ms by > 25%)")
    t = flow.t_s
    values = flow.values.astype(float)
    if max_duration_s is not None and t[-1] - t[0] > max_duration_s:
        keep = t - t[0] <= max_duration_s
        notes.append(f"only the first {max_duration_s:g} s of {t[-1] - t[0]:.1f} s fitted")
        t, values = t[keep], values[keep]
    rate = 1.0 / dt_med
    finite = np.isfinite(values)
    if finite.sum() < MIN_SAMPLES_PER_BREATH:
        raise FitError(f"'{rec.source}': the flow channel has no valid samples")
    swing = float(np.percentile(values[finite], 99) - np.percentile(values[finite], 1))
    if swing < 1e-6 * max(1.0, float(np.max(np.abs(values[finite])))):
        raise FitError(f"'{rec.source}': the flow signal is flat (swing {swing:.3g} ml/s): "
                       "no breathing to fit")
    clipped = clipped_mask(values)
    ok = finite & ~clipped
    n_nan, n_clip = int((~finite).sum()), int(clipped.sum())
    if n_nan:
        notes.append(f"flow: {n_nan} NaN samples ({n_nan / rate:.2f} s in {_gaps(~finite)} "
                     "gaps) dropped")
    if n_clip:
        notes.append(f"flow: {n_clip} clipped samples (runs at the extreme "
                     f"{np.nanmax(values):.4g} / {np.nanmin(values):.4g} ml/s) dropped")
    if (~ok).mean() > MAX_DROPPED_FRACTION:
        raise FitError(f"'{rec.source}': {100 * (~ok).mean():.0f}% of flow samples are missing "
                       "or clipped (at most 50% may be)")
    onsets = inspiration_onsets(t, np.where(ok, values, np.nan))
    if len(onsets) < 2:
        raise FitError(f"'{rec.source}': {t[-1] - t[0]:.2f} s of flow with {len(onsets)} "
                       "inspiration onset(s): too short for one complete breath")
    period = breath_period_s(onsets)
    if period * rate < MIN_SAMPLES_PER_BREATH:
        raise FitError(f"'{rec.source}': flow at {rate:.3g} Hz has {period * rate:.1f} samples "
                       f"per breath (needs >= {MIN_SAMPLES_PER_BREATH})")
    # the first (partial) breath is not fitted: a recording may start mid-breath, and this
    # project's own recordings start with the model's initial transient
    start = onsets[0]
    keep = t >= start
    notes.append(f"the first {start - t[0]:.2f} s (up to the first inspiration onset) not "
                 "fitted")
    t0 = float(t[keep][0])
    tt, vv, okk = t[keep] - t0, values[keep], ok[keep]
    onsets = onsets - t0
    p_es = p_es_ok = None
    if rec.p_es is not None:
        p_es, p_es_ok, more = _on_grid(_sorted_unique(rec.p_es), tt + t0, "P_es", rate, period,
                                       fitted=True)
        notes += more
    p_ao_ch = _sorted_unique(rec.p_ao)
    if len(p_ao_ch.t_s) == 0:
        raise FitError(f"'{rec.source}': the pressure channel has no samples")
    p_ao, _, more = _on_grid(p_ao_ch, tt + t0, "P_ao", rate, period, fitted=False)
    notes += more
    levels, more = _levels(tt, p_ao)
    notes += more
    return Prepared(rec.source, tt, vv, okk, p_es, p_es_ok, levels, rate, onsets, t0, notes)


def _on_grid(ch: Channel, grid: np.ndarray, label: str, rate: float, period: float,
             fitted: bool) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``ch`` on the flow's time grid (resampled if its times differ); mask of usable samples."""
    notes: list[str] = []
    if len(ch.t_s) < 2:
        raise FitError(f"{label}: {len(ch.t_s)} samples: nothing to use")
    own_rate = ch.rate_hz
    same = len(ch.t_s) >= len(grid) and np.allclose(
        np.interp(grid, ch.t_s, ch.t_s), grid, atol=0.25 / rate)
    if fitted and own_rate * period < MIN_SAMPLES_PER_BREATH:
        raise FitError(f"{label} at {own_rate:.3g} Hz has {own_rate * period:.1f} samples per "
                       f"breath (needs >= {MIN_SAMPLES_PER_BREATH}); flow is at {rate:.3g} Hz")
    vals = ch.values.astype(float)
    finite = np.isfinite(vals)
    if fitted:
        clipped = clipped_mask(vals)
        if clipped.any():
            notes.append(f"{label}: {int(clipped.sum())} clipped samples dropped")
        vals = np.where(clipped, np.nan, vals)
        finite = np.isfinite(vals)
    if not finite.any():
        raise FitError(f"{label}: no valid samples")
    if same:
        idx = np.clip(np.searchsorted(ch.t_s, grid - 0.25 / rate), 0, len(ch.t_s) - 1)
        out = vals[idx]
    else:
        notes.append(f"{label} resampled from {own_rate:.4g} Hz onto the flow's {rate:.4g} Hz "
                     "grid (linear)")
        out = np.interp(grid, ch.t_s[finite], vals[finite], left=np.nan, right=np.nan)
        # samples inside a NaN gap of the original stay missing
        near = np.searchsorted(ch.t_s, grid)
        lo = np.clip(near - 1, 0, len(ch.t_s) - 1)
        hi = np.clip(near, 0, len(ch.t_s) - 1)
        out = np.where(finite[lo] & finite[hi], out, np.nan)
    ok = np.isfinite(out)
    if fitted:
        n_bad = int((~ok).sum())
        if n_bad:
            notes.append(f"{label}: {n_bad} missing samples dropped")
        if (~ok).mean() > MAX_DROPPED_FRACTION:
            raise FitError(f"{label}: {100 * (~ok).mean():.0f}% of samples missing or clipped")
        swing = float(np.nanpercentile(out, 99) - np.nanpercentile(out, 1))
        if swing < 1e-6:
            raise FitError(f"{label} is flat (swing {swing:.3g} cmH2O): nothing to fit")
    return out, ok, notes
