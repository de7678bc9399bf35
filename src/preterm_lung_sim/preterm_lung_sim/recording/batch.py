"""Record a simulation to a bag without ROS (``preterm-lung simulate --record``).

:func:`record_run` drives :meth:`Patient.advance` in chunks and writes exactly
the messages the patient node publishes in the root namespace, with the same
field mapping (``nodes/patient_node.py``: ``_publish_samples`` /
``_publish_breaths``), topic names, offered QoS and log time = simulated time:

* per sample, in this order: ``/alveolar_pressure``, ``/pleural_pressure``,
  ``/flow``, ``/volume`` (Float64), ``/state`` (RespiratoryState), ``/clock``;
* per completed breath: ``/breath`` (BreathMetrics) stamped at its end,
  placed after the last sample not later than that;
* ``/diagnostics``: at the start, after every chunk, at failure and at the end
  (the node publishes them once per wall second, so their number differs).

The fixed-layout messages are serialised a chunk at a time with numpy
(:mod:`.cdr`), byte-compatible with ``rclpy.serialization.serialize_message``
up to padding bytes (checked in ``tests/test_recording_batch.py``).

Metadata records: ``run`` (recorder, software version, rates, caller's string
entries), ``parameters`` (flat parameter set, values as strings, as the node
writes), ``software``, ``static_curves`` (Fig 2 curves + FRC), the caller's
dict entries (e.g. ``scenario``), and at the end ``command_history`` (CPAP and
larynx changes seen in the breaths, e.g. the model's CPAP trigger) and ``result``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import platform
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .bag_writer import BagWriter, RecordingError
from .cdr import fill_prefix, fill_stamp, layout, row_dtype_cached
from .definitions import (
    BREATH_METRICS,
    CLOCK,
    FLOAT64,
    RESPIRATORY_STATE,
    TOPIC_TYPES,
)

if TYPE_CHECKING:
    from preterm_lung_sim.model.patient import Patient

NS = 1_000_000_000
DEFAULT_CHUNK_S = 60.0

#: Float64 stream topics and the sample column they carry (as the node's STREAM_COLUMNS).
STREAM_TOPICS = (
    ("/alveolar_pressure", "p_a_cmh2o"),
    ("/pleural_pressure", "p_pl_cmh2o"),
    ("/flow", "flow_ml_s"),
    ("/volume", "volume_ml"),
)
#: Records of one sample row: (key, topic, type) in publish order.
SAMPLE_RECORDS = (
    *((topic.lstrip("/"), topic, FLOAT64) for topic, _ in STREAM_TOPICS),
    ("state", "/state", RESPIRATORY_STATE),
    ("clock", "/clock", CLOCK),
)
#: Topics a batch recording registers, in the node's order (commands stay empty: a batch
#: run receives none; the model's own CPAP trigger shows in the state and breath messages).
RECORDED_TOPICS = tuple(TOPIC_TYPES)
BOOL_METRICS = frozenset({"apnea", "failed"})


def _sample_dtype(records: tuple[tuple[str, str, str], ...]) -> tuple[np.dtype, dict[str, int]]:
    return row_dtype_cached(tuple((key, msgtype) for key, _, msgtype in records))


def _breath_dtype() -> tuple[np.dtype, dict[str, int]]:
    return row_dtype_cached((("breath", BREATH_METRICS),))


def to_ns(t_s: np.ndarray) -> np.ndarray:
    """Simulated seconds -> int64 ns, rounded as the node's ``stamp()`` (``round``)."""
    return np.rint(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)


class SampleEncoder:
    """Serialise sample rows (model.patient.SAMPLE_COLUMNS) and breath rows to MCAP records."""

    def __init__(
        self,
        writer: BagWriter,
        sample_columns: tuple[str, ...],
        metric_names: tuple[str, ...],
        topics: Iterable[str] | None = None,
    ) -> None:
        self.writer = writer
        wanted = None if topics is None else set(topics)
        #: the per-sample records written (all six unless ``topics`` selects fewer)
        self.records = tuple(r for r in SAMPLE_RECORDS if wanted is None or r[1] in wanted)
        self.breaths = wanted is None or "/breath" in wanted
        self.columns = {name: i for i, name in enumerate(sample_columns)}
        self.metrics = {name: i for i, name in enumerate(metric_names)}
        state_fields = [
            n
            for n in layout(RESPIRATORY_STATE).names()
            if not n.startswith("header.") and n != "breath_index"
        ]
        missing = [n for n in state_fields if n not in self.columns]
        breath_fields = [n for n in layout(BREATH_METRICS).names() if not n.startswith("header.")]
        missing += [n for n in breath_fields if n not in self.metrics]
        if missing:
            raise ValueError(f"model outputs lack message fields: {missing}")
        self.state_fields = state_fields
        self.breath_fields = breath_fields
        self.sample_dtype, self.sample_starts = _sample_dtype(self.records)
        self.breath_dtype, _ = _breath_dtype()
        for _, topic, _ in self.records:
            writer.channel(topic)  # registers in the writer's topic order if needed

    def sample_rows(
        self, samples: np.ndarray, offset_s: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Structured rows of the per-sample records; returns (rows, log ns)."""
        n = len(samples)
        rows = np.zeros(n, dtype=self.sample_dtype)
        ns = to_ns(offset_s + samples[:, self.columns["t_s"]])
        keys = {key for key, _, _ in self.records}
        for key, topic, msgtype in self.records:
            channel_id, seq = self.writer.channel(topic)
            fill_prefix(rows, key, msgtype, channel_id, seq, ns)
        for topic, column in STREAM_TOPICS:
            if topic.lstrip("/") in keys:
                rows[f"{topic.lstrip('/')}:data"] = samples[:, self.columns[column]]
        if "state" in keys:
            fill_stamp(rows, "state", "header.stamp", ns)
            rows["state:breath_index"] = samples[:, self.columns["breath_index"]].astype(np.uint32)
            for name in self.state_fields:
                rows[f"state:{name}"] = samples[:, self.columns[name]]
        if "clock" in keys:
            fill_stamp(rows, "clock", "clock", ns)
        return rows, ns

    def breath_rows(
        self, breaths: np.ndarray, offset_s: float = 0.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Structured BreathMetrics records; returns (rows, log ns = end of breath)."""
        m = self.metrics
        rows = np.zeros(len(breaths), dtype=self.breath_dtype)
        t_end = offset_s + breaths[:, m["start_time_s"]] + breaths[:, m["duration_s"]]
        ns = to_ns(t_end)
        channel_id, seq = self.writer.channel("/breath")
        fill_prefix(rows, "breath", BREATH_METRICS, channel_id, seq, ns)
        fill_stamp(rows, "breath", "header.stamp", ns)
        for name in self.breath_fields:
            col = breaths[:, m[name]]
            if name == "breath_index":
                rows["breath:breath_index"] = col.astype(np.uint32)
            elif name in BOOL_METRICS:
                rows[f"breath:{name}"] = col != 0.0  # bool(value), as the node (NaN -> True)
            else:
                rows[f"breath:{name}"] = col
        return rows, ns

    def write(self, samples: np.ndarray, breaths: np.ndarray, offset_s: float = 0.0) -> None:
        """Write one chunk: sample rows with the breath records interleaved by log time."""
        srows, sns = self.sample_rows(samples, offset_s)
        if self.breaths:
            brows, bns = self.breath_rows(breaths, offset_s)
        else:
            brows, bns = np.zeros(0, dtype=self.breath_dtype), np.zeros(0, dtype=np.int64)
        row_size, b_size = self.sample_dtype.itemsize, self.breath_dtype.itemsize
        # breath i goes after the last sample with log time <= its own
        insert = np.searchsorted(sns, bns, side="right")
        j = np.arange(len(srows))
        row_off = j * row_size + b_size * np.searchsorted(insert, j, side="right")
        b_off = insert * row_size + np.arange(len(brows)) * b_size
        parts: list[bytes] = []
        prev = 0
        sbytes = srows.tobytes()
        bbytes = brows.tobytes()
        for i, k in enumerate(insert.tolist()):
            parts.append(sbytes[prev * row_size : k * row_size])
            parts.append(bbytes[i * b_size : (i + 1) * b_size])
            prev = k
        parts.append(sbytes[prev * row_size :])
        entries = {
            topic: (sns, row_off + self.sample_starts[key]) for key, topic, _ in self.records
        }
        if self.breaths:
            entries["/breath"] = (bns, b_off)
        self.writer.write_block(b"".join(parts), entries)


@dataclass
class RecordResult:
    """Outcome of :func:`record_run`."""

    path: Path
    simulated_s: float
    samples: int
    breaths: int
    messages: int
    failed: bool
    failure_time_s: float | None
    wall_s: float
    bytes: int
    commands: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ttf_hours(self) -> float | None:
        return None if self.failure_time_s is None else self.failure_time_s / 3600.0


def software_versions() -> dict[str, str]:
    """Versions of the software that produced a recording."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    try:
        from preterm_lung_sim import __version__
    except ImportError:  # pragma: no cover
        __version__ = "unknown"
    out["preterm_lung_sim"] = __version__
    from importlib.metadata import PackageNotFoundError, version

    for dist in ("numpy", "scipy", "numba", "mcap", "mcap-ros2-support", "zstandard"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            continue
    return out


def parameters_record(params: Any) -> dict[str, str]:
    """Flat parameter set with string values (the patient node's ``parameters`` record)."""
    from preterm_lung_sim.model.params import to_flat_dict

    return {k: str(v) for k, v in to_flat_dict(params).items()}


def params_from_record(record: dict[str, str]) -> Any:
    """Rebuild ``PatientParams`` from a ``parameters`` record (string values).

    Each value is parsed with the type of the parameter's default, so floats
    (``str(float)`` round-trips exactly), ints, booleans and strings come back
    unchanged.  Unknown names raise ``ParameterError``.
    """
    from preterm_lung_sim.model.params import ParameterError, PatientParams, params_from_mapping
    from preterm_lung_sim.model.params import to_flat_dict as flat

    defaults = flat(PatientParams())
    values: dict[str, Any] = {}
    for name, text in record.items():
        if name not in defaults:
            raise ParameterError(f"recorded parameter '{name}' is unknown to this version")
        kind = type(defaults[name])
        if kind is bool:
            values[name] = text == "True"
        elif kind is int:
            values[name] = int(text)
        elif kind is float:
            values[name] = float(text)
        else:
            values[name] = text
    return params_from_mapping(values)


def params_from_bag(path: str | Path) -> Any:
    """The parameter set a bag was recorded with (its ``parameters`` metadata record)."""
    from .bag_reader import BagError, open_bag

    record = open_bag(path).metadata.get("parameters")
    if not record:
        raise BagError(f"{path} has no 'parameters' metadata record")
    return params_from_record(record)


def static_curves_record(params: Any) -> dict[str, Any]:
    """Fig 2 static curves (JSON arrays) and the resting point, for :mod:`.plots`."""
    from preterm_lung_sim.model.static_curves import resting_point, static_curves

    record: dict[str, Any] = dict(static_curves(params))
    try:
        rest = resting_point(params)
        record["frc_ml"] = rest.frc_ml
        record["p_el_frc_cmh2o"] = rest.p_el_cmh2o
    except Exception:  # noqa: BLE001  (no resting point for odd parameters: curves only)
        pass
    return record


def run_metadata(params: Any, recorder: str, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Metadata for a BagWriter: ``run`` strings + parameters, software, static curves.

    ``extra``: str values go to the ``run`` record, dict values become records.
    Usable by the patient node as well (``BagWriter(path, metadata=run_metadata(...))``).
    """
    meta: dict[str, Any] = {"recorder": recorder}
    try:
        from preterm_lung_sim import __version__

        meta["software_version"] = __version__
    except ImportError:  # pragma: no cover
        pass
    meta["parameters"] = parameters_record(params)
    meta["software"] = software_versions()
    meta["static_curves"] = static_curves_record(params)
    for key, value in (extra or {}).items():
        meta[str(key)] = value if isinstance(value, (str, dict)) else json.dumps(value)
    return meta


def breath_commands(
    breaths: np.ndarray, metric_names: tuple[str, ...], last: dict[str, float]
) -> list[dict[str, Any]]:
    """CPAP / larynx changes between consecutive breaths (updates ``last``)."""
    idx = {n: i for i, n in enumerate(metric_names)}
    out = []
    for row in breaths:
        t_end = float(row[idx["start_time_s"]] + row[idx["duration_s"]])
        for name, topic in (
            ("p_ao_cmh2o", "/cpap_pressure"),
            ("larynx_resistance_cmh2o_s_l", "/larynx_resistance"),
        ):
            value = float(row[idx[name]])
            old = last.get(topic)
            if old is None or value != old:
                if old is not None:
                    out.append(
                        {
                            "time_s": t_end,
                            "topic": topic,
                            "value": value,
                            "old": old,
                            "source": "model",
                        }
                    )
                last[topic] = value
    return out


def _diagnostics(
    patient: Patient, level: int, message: str, wall_rtf: float, samples: int
) -> dict[str, Any]:
    """A DiagnosticArray dict with the node's keys."""
    ttf = patient.failure_time_s
    sim = patient.t_s
    values = {
        "sim_time_s": f"{sim:.3f}",
        "patient_time_s": f"{sim:.3f}",
        "breath_index": str(patient.breath_index),
        "failed": str(patient.failed),
        "ttf_s": "" if ttf is None else f"{ttf:.3f}",
        "paused": "False",
        "cpap_pressure_cmh2o": f"{patient.p_ao_cmh2o:g}",
        "larynx_resistance_cmh2o_s_l": f"{patient.larynx_resistance_cmh2o_s_l:g}",
        "real_time_factor_setting": "0",
        "achieved_real_time_factor": f"{wall_rtf:.1f}",
        "samples_published": str(samples),
    }
    ns = int(to_ns(np.array([sim]))[0])
    return {
        "header": {"stamp": {"sec": ns // NS, "nanosec": ns % NS}, "frame_id": ""},
        "status": [
            {
                "level": level,
                "name": "patient: simulation",
                "message": message,
                "hardware_id": "virtual_preterm_patient",
                "values": [{"key": k, "value": v} for k, v in values.items()],
            }
        ],
    }


def _status(patient: Patient) -> tuple[int, str]:
    if patient.failed:
        ttf = patient.failure_time_s or 0.0
        return 2, f"failure reached: TTF = {ttf:.1f} s ({ttf / 3600.0:.3f} h)"
    return 0, "running"


#: Measured size of a batch recording at 100 Hz with every topic, per simulated hour
#: (``bench/recording_size.py``: 80-86 MB/h, 2.06 GB for 24 h; the upper figure is used).
BYTES_PER_SIMULATED_HOUR = 86e6
#: Sample rate the figure above was measured at.
MEASURED_RATE_HZ = 100.0
#: Header, schemas, metadata records (static curves, parameters) and the summary.
FIXED_BYTES = 2e6
#: ``record_run`` refuses to start when less than this much simulated time fits.
MIN_RECORDED_S = 60.0

log = logging.getLogger(__name__)


def estimated_bytes(
    simulated_s: float, publish_rate_hz: float = 100.0, topics: Iterable[str] | None = None
) -> float:
    """Expected bag size for ``simulated_s`` of recording (scaled from the measured rate).

    Per-sample records dominate; the size scales with the sample rate and with the
    share of the six per-sample records that are recorded.
    """
    selected = set(RECORDED_TOPICS if topics is None else topics)
    share = sum(1 for _, topic, _ in SAMPLE_RECORDS if topic in selected) / len(SAMPLE_RECORDS)
    per_s = BYTES_PER_SIMULATED_HOUR / 3600.0 * (publish_rate_hz / MEASURED_RATE_HZ)
    return FIXED_BYTES + per_s * max(share, 0.02) * simulated_s


def _check_free_space(
    path: Path, max_hours: float, publish_rate_hz: float, topics: Iterable[str] | None
) -> None:
    """Refuse clearly when the target cannot hold even a minute; warn when the run may not fit.

    The need is estimated from the run length (``max_hours``; a run that stops at
    failure needs less) and the measured bytes per simulated hour.  A read-only
    file system is reported as such, never as a lack of space.
    """
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    try:
        stat = os.statvfs(probe)
    except OSError:
        return  # BagWriter reports unusable paths
    if stat.f_flag & os.ST_RDONLY:
        raise RecordingError(f"cannot record to {path}: read-only file system ({probe})")
    if stat.f_blocks == 0:  # a pseudo file system: no meaningful free-space figure
        return
    free = stat.f_bavail * stat.f_frsize
    need = estimated_bytes(max_hours * 3600.0, publish_rate_hz, topics)
    floor = min(need, estimated_bytes(MIN_RECORDED_S, publish_rate_hz, topics))
    per_hour = (need - FIXED_BYTES) / max_hours / 1e6
    if free < floor:
        raise RecordingError(
            f"cannot record to {path}: only {free / 1e6:.1f} MB free on its file system, "
            f"less than one simulated minute needs (~{floor / 1e6:.1f} MB; "
            f"about {per_hour:.0f} MB per simulated hour)"
        )
    if free < need:
        fits_h = max(0.0, free - FIXED_BYTES) / max(per_hour * 1e6, 1.0)
        log.warning(
            "warning: recording %s may need up to %.0f MB (%g simulated h at about %.0f MB/h) "
            "but only %.0f MB are free: if the run lasts longer than about %.2f h it stops "
            "with 'No space left on device' (the bag keeps what was written)",
            path, need / 1e6, max_hours, per_hour, free / 1e6, fits_h,
        )


def _terminate_as_exit() -> Callable[[], None]:
    """While recording, SIGTERM raises SystemExit(143) so the bag is finalised.

    Only in the main thread (signal handlers cannot be set elsewhere); returns
    the function restoring the previous handler.
    """
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum: int, _frame: Any) -> None:
        raise SystemExit(128 + signum)

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except (ValueError, OSError):
        return lambda: None

    def restore() -> None:
        signal.signal(signal.SIGTERM, previous)

    return restore


def _finalise(
    writer: BagWriter, commands: list[dict[str, Any]], summary: dict[str, Any], failing: bool
) -> None:
    """Closing metadata + summary; while another error propagates, do not mask it."""
    if writer.closed:
        return
    try:
        writer.add_metadata("command_history", {"commands": commands})
        writer.add_metadata("result", summary)
    except RecordingError:
        if not failing:
            raise
    finally:
        try:
            writer.close()
        except RecordingError:
            if not failing:
                raise


def record_run(
    patient: Patient,
    path: str | Path,
    *,
    max_hours: float,
    publish_rate_hz: float = 100.0,
    metadata: dict[str, Any] | None = None,
    progress: Callable[[float], None] | None = None,
    chunk_s: float = DEFAULT_CHUNK_S,
    stop_on_failure: bool = True,
    diagnostics: bool = True,
    compression: str = "zstd",
    topics: Iterable[str] | None = None,
) -> RecordResult:
    """Run ``patient`` until failure or ``max_hours`` and record it to the bag ``path``.

    :param patient: a :class:`~preterm_lung_sim.model.patient.Patient` (recording
        starts at its current time, which is also the log time origin).
    :param path: bag directory to create (must not exist or be empty).
    :param max_hours: simulated hours at most (from t = 0 of the patient).
    :param publish_rate_hz: sample rate of the streams (the node's ``publish_rate_hz``).
    :param metadata: extra metadata: ``str`` values go to the ``run`` record,
        ``dict`` values become records of their own (e.g. ``{"scenario": {...}}``),
        anything else is stored as JSON in ``run``.
    :param progress: called with the simulated time (s) after every chunk.
    :param chunk_s: simulated seconds per :meth:`Patient.advance` call.
    :param topics: record only these of :data:`RECORDED_TOPICS` (default all, as the node).
    :raises RecordingError: the bag cannot be created or written (raised before
        any simulation when the path is unusable).
    :raises SolverError: from the model; the bag is finalised first.
    """
    from preterm_lung_sim.model import breath_loop as bl
    from preterm_lung_sim.model.patient import SAMPLE_COLUMNS

    if not (publish_rate_hz > 0 and math.isfinite(publish_rate_hz)):
        raise ValueError(f"publish_rate_hz must be > 0, got {publish_rate_hz!r}")
    if not max_hours > 0:
        raise ValueError(f"max_hours must be > 0, got {max_hours!r}")
    selected = RECORDED_TOPICS if topics is None else tuple(topics)
    unknown = sorted(set(selected) - set(RECORDED_TOPICS))
    if unknown:
        raise ValueError(f"unknown topics {unknown}; choose from {list(RECORDED_TOPICS)}")
    extra = dict(metadata or {})
    extra.setdefault("publish_rate_hz", f"{publish_rate_hz:g}")
    extra.setdefault("max_hours", f"{max_hours:g}")
    extra.setdefault("stop_on_failure", str(bool(stop_on_failure)))
    meta = run_metadata(patient.params, str(extra.pop("recorder", "preterm-lung simulate")), extra)
    _check_free_space(Path(path), max_hours, publish_rate_hz, selected)
    writer = BagWriter(path, metadata=meta, compression=compression)
    t_wall = time.monotonic()
    period = 1.0 / publish_rate_hz
    max_t = max_hours * 3600.0
    samples = breaths = 0
    commands: list[dict[str, Any]] = []
    last_cmd: dict[str, float] = {}
    error: str | None = None
    restore = _terminate_as_exit()
    try:
        for topic in RECORDED_TOPICS:
            if topic in selected:
                writer.add_topic(topic, TOPIC_TYPES[topic])
        diagnostics = diagnostics and "/diagnostics" in selected
        encoder = SampleEncoder(writer, SAMPLE_COLUMNS, bl.METRIC_NAMES, selected)

        def diag() -> None:
            if diagnostics:
                level, message = _status(patient)
                rtf = patient.t_s / max(time.monotonic() - t_wall, 1e-9)
                writer.write_dict(
                    "/diagnostics",
                    int(to_ns(np.array([patient.t_s]))[0]),
                    _diagnostics(patient, level, message, rtf, samples),
                )

        diag()
        while patient.t_s < max_t - 1e-9 and not (stop_on_failure and patient.failed):
            was_failed = patient.failed
            chunk = patient.advance(
                min(chunk_s, max_t - patient.t_s), period, stop_on_failure=stop_on_failure
            )
            if len(chunk.samples) == 0 and len(chunk.breaths) == 0 and patient.failed == was_failed:
                break  # no progress (cannot happen with a working model)
            encoder.write(chunk.samples, chunk.breaths)
            samples += len(chunk.samples)
            breaths += len(chunk.breaths)
            commands += breath_commands(chunk.breaths, bl.METRIC_NAMES, last_cmd)
            diag()
            if progress is not None:
                progress(patient.t_s)
    except BaseException as exc:
        error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        restore()
        result = RecordResult(
            path=Path(path),
            simulated_s=patient.t_s,
            samples=samples,
            breaths=breaths,
            messages=writer.message_count,
            failed=patient.failed,
            failure_time_s=patient.failure_time_s,
            wall_s=time.monotonic() - t_wall,
            bytes=0,
            commands=commands,
        )
        summary = {
            "simulated_s": result.simulated_s,
            "samples": samples,
            "breaths": breaths,
            "failed": result.failed,
            "failure_time_s": result.failure_time_s,
            "ttf_hours": result.ttf_hours,
            "wall_s": round(result.wall_s, 3),
            "error": error or "",
        }
        _finalise(writer, commands, summary, failing=error is not None)
    result.bytes = writer.mcap_path.stat().st_size
    result.messages = writer.message_count
    return result
