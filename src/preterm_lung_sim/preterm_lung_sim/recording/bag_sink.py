"""The bag writer as a sink of the one loop: the loop's steps as rosbag2 MCAP records.

:class:`BagSink` writes exactly the messages the patient node publishes in
the root namespace, with the same field mapping, topic names, offered QoS
and log time = simulated time:

* per sample, in this order: ``/alveolar_pressure``, ``/pleural_pressure``,
  ``/flow``, ``/volume`` (Float64), ``/state`` (RespiratoryState), ``/clock``;
* per completed breath: ``/breath`` (BreathMetrics) stamped at its end,
  placed after the last sample not later than that;
* per applied command (a scenario event, a policy, the model's CPAP trigger):
  its value on ``/cpap_pressure`` / ``/larynx_resistance`` at its time, as
  the node records the commands it applies;
* ``/diagnostics``: at the start, after every step, at failure and at the end
  (the node publishes them once per wall second, so their number differs).

The fixed-layout messages are serialised a step at a time with numpy
(:mod:`.cdr`), byte-compatible with ``rclpy.serialization.serialize_message``
up to padding bytes (checked in ``tests/test_recording_batch.py``).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from typing import Any

import numpy as np

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
from preterm_lung_sim.runner.engine import ERROR, OK, Change, Engine, NullSink, Step

from .bag_writer import BagWriter
from .cdr import fill_prefix, fill_stamp, layout, row_dtype_cached
from .definitions import BREATH_METRICS, CLOCK, FLOAT64, RESPIRATORY_STATE, TOPIC_TYPES

NS = 1_000_000_000

#: Float64 stream topics and the sample column they carry (the contract's FLOAT_STREAMS).
STREAM_TOPICS = tuple(("/" + name, column) for name, column in c.FLOAT_STREAMS.items())
#: Records of one sample row: (key, topic, type) in publish order.
SAMPLE_RECORDS = (
    *((topic.lstrip("/"), topic, FLOAT64) for topic, _ in STREAM_TOPICS),
    ("state", "/state", RESPIRATORY_STATE),
    ("clock", "/clock", CLOCK),
)
#: Topics a recording registers by default, in the node's order (the contract's).
RECORDED_TOPICS = tuple(TOPIC_TYPES)
BOOL_METRICS = frozenset({"apnea", "failed"})


def _sample_dtype(records: tuple[tuple[str, str, str], ...]) -> tuple[np.dtype, dict[str, int]]:
    return row_dtype_cached(tuple((key, msgtype) for key, _, msgtype in records))


def _breath_dtype() -> tuple[np.dtype, dict[str, int]]:
    return row_dtype_cached((("breath", BREATH_METRICS),))


def to_ns(t_s: np.ndarray) -> np.ndarray:
    """Simulated seconds -> int64 ns, rounded as the node's ``stamp()`` (``round``)."""
    return np.rint(np.asarray(t_s, dtype=float) * 1e9).astype(np.int64)


class BagEncoder:
    """Serialise sample rows (model.patient.SAMPLE_COLUMNS) and breath rows to MCAP records."""

    def __init__(
        self,
        writer: BagWriter,
        topics: Iterable[str] | None = None,
        sample_columns: tuple[str, ...] = SAMPLE_COLUMNS,
        metric_names: tuple[str, ...] = bl.METRIC_NAMES,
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


def diagnostics_message(engine: Engine, wall_rtf: float, samples: int) -> dict[str, Any]:
    """A DiagnosticArray dict with the node's keys (the loop's values + this run's)."""
    patient = engine.patient
    if patient.failed:
        ttf = patient.failure_time_s or 0.0
        level, message = ERROR, f"failure reached: TTF = {ttf:.1f} s ({ttf / 3600.0:.3f} h)"
    else:
        level, message = OK, "running"
    values = {**engine.values(), "paused": "False", "real_time_factor_setting": "0",
              "achieved_real_time_factor": f"{wall_rtf:.1f}",
              "samples_published": str(samples)}
    ns = int(to_ns(np.array([engine.sim_time_s]))[0])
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


class BagSink(NullSink):
    """Writes each step of the loop to an open :class:`BagWriter` (see the module docstring).

    Registers the topics of ``topics`` (default: every recorded topic, as the node)
    in the contract's order.  The caller owns the writer (metadata, closing).
    """

    def __init__(self, writer: BagWriter, topics: Iterable[str] | None = None,
                 diagnostics: bool = True) -> None:
        selected = tuple(TOPIC_TYPES) if topics is None else tuple(topics)
        unknown = sorted(set(selected) - set(TOPIC_TYPES))
        if unknown:
            raise ValueError(f"unknown topics {unknown}; choose from {list(TOPIC_TYPES)}")
        for topic in TOPIC_TYPES:
            if topic in selected:
                writer.add_topic(topic, TOPIC_TYPES[topic])
        self.writer = writer
        self.selected = frozenset(selected)
        self.encoder = BagEncoder(writer, selected)
        self.diagnostics = diagnostics and "/diagnostics" in self.selected
        self.samples = 0
        self.breaths = 0
        self._wall0 = time.monotonic()

    def start(self, engine: Engine) -> None:
        """The first diagnostics message (before the first step)."""
        self._diag(engine)

    def step(self, step: Step, engine: Engine) -> None:
        self.encoder.write(step.samples, step.breaths, step.offset_s)
        self.samples += len(step.samples)
        self.breaths += len(step.breaths)
        self._diag(engine)

    def applied(self, change: Change, engine: Engine) -> None:
        topic = "/" + change.topic  # the model's own CPAP trigger is no command message
        if topic in self.selected and change.topic in c.COMMAND_TOPICS \
                and change.source != "model":
            ns = int(to_ns(np.array([engine.offset_s + change.time_s]))[0])
            self.writer.write_dict(topic, ns, {"data": float(change.value)})

    def _diag(self, engine: Engine) -> None:
        if self.diagnostics:
            rtf = engine.t_s / max(time.monotonic() - self._wall0, 1e-9)
            ns = int(to_ns(np.array([engine.sim_time_s]))[0])
            self.writer.write_dict("/diagnostics", ns,
                                   diagnostics_message(engine, rtf, self.samples))
