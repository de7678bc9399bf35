"""Record a run of the one loop to a bag without ROS (``preterm-lung simulate --record``).

:func:`record_run` runs a scenario on :class:`~preterm_lung_sim.runner.engine.Engine`
with a :class:`~.bag_sink.BagSink` (the messages the patient node publishes in
the root namespace, written by the vectorised encoder) and adds what a
recording needs to be analysed and reproduced alone.

Metadata records: ``run`` (recorder, software version, rates, caller's string
entries), ``parameters`` (flat parameter set, values as strings, as the node
writes), ``software``, ``static_curves`` (Fig 2 curves + FRC), the caller's
dict entries (e.g. ``scenario``), and at the end ``command_history`` (the
loop's history: scenario events, commands, the model's CPAP trigger) and
``result``.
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
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from preterm_lung_sim import __version__
from preterm_lung_sim.interface.scenario import DEFAULT_HORIZON_H, Scenario
from preterm_lung_sim.model.params import ParameterError, PatientParams, params_from_mapping
from preterm_lung_sim.model.params import to_flat_dict as flat_dict
from preterm_lung_sim.model.static_curves import resting_point, static_curves
from preterm_lung_sim.runner.engine import Engine, sampled

from .bag_reader import BagError, open_bag
from .bag_sink import RECORDED_TOPICS, SAMPLE_RECORDS, BagSink
from .bag_writer import BagWriter, RecordingError

DEFAULT_CHUNK_S = 60.0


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
    out["preterm_lung_sim"] = __version__
    for dist in ("numpy", "scipy", "numba", "mcap", "mcap-ros2-support", "zstandard"):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            continue
    return out


def parameters_record(params: Any) -> dict[str, str]:
    """Flat parameter set with string values (the patient node's ``parameters`` record)."""
    return {k: str(v) for k, v in flat_dict(params).items()}


def params_from_record(record: dict[str, str]) -> Any:
    """Rebuild ``PatientParams`` from a ``parameters`` record (string values).

    Each value is parsed with the type of the parameter's default, so floats
    (``str(float)`` round-trips exactly), ints, booleans and strings come back
    unchanged.  Unknown names raise ``ParameterError``.
    """
    defaults = flat_dict(PatientParams())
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
    record = open_bag(path).metadata.get("parameters")
    if not record:
        raise BagError(f"{path} has no 'parameters' metadata record")
    return params_from_record(record)


def static_curves_record(params: Any) -> dict[str, Any]:
    """Fig 2 static curves (JSON arrays) and the resting point, for :mod:`.plots`."""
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
    meta: dict[str, Any] = {"recorder": recorder, "software_version": __version__}
    meta["parameters"] = parameters_record(params)
    meta["software"] = software_versions()
    meta["static_curves"] = static_curves_record(params)
    for key, value in (extra or {}).items():
        meta[str(key)] = value if isinstance(value, (str, dict)) else json.dumps(value)
    return meta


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
    scenario: Scenario | PatientParams,
    path: str | Path,
    *,
    max_hours: float | None = None,
    publish_rate_hz: float = 100.0,
    metadata: dict[str, Any] | None = None,
    progress: Callable[[float], None] | None = None,
    chunk_s: float = DEFAULT_CHUNK_S,
    stop_on_failure: bool = True,
    diagnostics: bool = True,
    compression: str = "zstd",
    topics: Iterable[str] | None = None,
) -> RecordResult:
    """Run ``scenario`` on the one loop until failure or its horizon, recording to ``path``.

    :param scenario: a resolved scenario (its events apply at their times) or plain
        parameters.
    :param path: bag directory to create (must not exist or be empty).
    :param max_hours: simulated hours at most (default: the scenario's horizon, else 60 h).
    :param publish_rate_hz: sample rate of the streams (the node's ``publish_rate_hz``).
    :param metadata: extra metadata: ``str`` values go to the ``run`` record,
        ``dict`` values become records of their own (e.g. ``{"scenario": {...}}``),
        anything else is stored as JSON in ``run``.
    :param progress: called with the simulated time (s) after every step.
    :param chunk_s: simulated seconds per step of the loop.
    :param topics: record only these of :data:`RECORDED_TOPICS` (default all, as the node).
    :raises RecordingError: the bag cannot be created or written (raised before
        any simulation when the path is unusable).
    :raises SolverError: from the model; the bag is finalised first.
    """
    if isinstance(scenario, PatientParams):
        scenario = Scenario("parameters", scenario)
    if max_hours is None:
        max_hours = scenario.horizon_s / 3600.0 if scenario.horizon_s else DEFAULT_HORIZON_H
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
    meta = run_metadata(scenario.params, str(extra.pop("recorder", "preterm-lung simulate")),
                        extra)
    _check_free_space(Path(path), max_hours, publish_rate_hz, selected)
    writer = BagWriter(path, metadata=meta, compression=compression)
    t_wall = time.monotonic()
    engine = Engine(scenario, (), sampled(publish_rate_hz, chunk_s),
                    stop_on_failure=stop_on_failure, horizon_s=max_hours * 3600.0)
    sink: BagSink | None = None
    error: str | None = None
    restore = _terminate_as_exit()
    try:
        sink = BagSink(writer, selected, diagnostics)
        engine.sinks.append(sink)
        sink.start(engine)
        engine.run(progress=progress)
    except BaseException as exc:
        error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        restore()
        patient = engine.patient
        samples = sink.samples if sink is not None else 0
        breaths = sink.breaths if sink is not None else 0
        commands = [change.to_dict() for change in engine.history]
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
