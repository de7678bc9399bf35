"""ROS messages of the patient's output rows (sample rows, breath rows, reports).

Field orders come from the model (``SAMPLE_COLUMNS``, ``METRIC_NAMES``) and
the contract (``STATE_FIELDS``, ``FLOAT_STREAMS``); stamps are simulated time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64

from preterm_lung_msgs.msg import BreathMetrics, BreathWaveform, RespiratoryState
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.model.breath_loop import METRIC_NAMES
from preterm_lung_sim.runner.runner import ERROR, OK, WARN, DiagnosticReport

LEVELS = {OK: DiagnosticStatus.OK, WARN: DiagnosticStatus.WARN, ERROR: DiagnosticStatus.ERROR}
COLUMN = {name: i for i, name in enumerate(("t_s", "breath_index", *c.STATE_FIELDS))}
WAVE_FIELDS = [f for f in BreathWaveform.get_fields_and_field_types()
               if f not in ("header", "breath_index", "sample_period_s", "t_s")]
_BOOL_METRICS = frozenset({"apnea", "failed"})


def stamp(t_s: float) -> Time:
    """Simulated seconds -> builtin_interfaces/Time."""
    ns = round(t_s * 1e9)
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class SampleEncoder:
    """Publishes sample rows: the Float64 streams, ``state`` and ``clock`` (the hot path).

    Reuses one message object per type; with ``write`` (a recording) each message
    is serialised once, published as bytes and written with its time in ns.
    """

    def __init__(self, pubs: dict[str, Any]) -> None:
        self.state, self.float, self.clock = RespiratoryState(), Float64(), Clock()
        self._streams = [(pubs[n], COLUMN[col], pubs[n].topic_name)
                         for n, col in c.FLOAT_STREAMS.items()]
        self._state = (pubs["state"], pubs["state"].topic_name)
        self._clock = (pubs["clock"], pubs["clock"].topic_name)

    def publish(self, rows: np.ndarray, offset_s: float, clock: bool,
                write: Callable[[str, int, bytes], Any] | None) -> None:
        msg, fmsg, cmsg = self.state, self.float, self.clock
        (state_pub, state_topic), (clock_pub, clock_topic) = self._state, self._clock
        fields, streams = c.STATE_FIELDS, self._streams
        for row in rows.tolist():
            t = offset_s + row[0]
            st = stamp(t)
            msg.header.stamp = st
            msg.breath_index = int(row[1])
            for field, value in zip(fields, row[2:], strict=True):
                setattr(msg, field, value)
            if clock:
                cmsg.clock = st
            if write is None:
                for pub, col, _ in streams:
                    fmsg.data = row[col]
                    pub.publish(fmsg)
                state_pub.publish(msg)
                if clock:
                    clock_pub.publish(cmsg)
                continue
            ns = round(t * 1e9)
            for pub, col, topic in streams:
                fmsg.data = row[col]
                data = serialize_message(fmsg)
                pub.publish(data)
                write(topic, ns, data)
            data = serialize_message(msg)
            state_pub.publish(data)
            write(state_topic, ns, data)
            if clock:
                data = serialize_message(cmsg)
                clock_pub.publish(data)
                write(clock_topic, ns, data)


def breath_message(row: list[float], offset_s: float) -> tuple[BreathMetrics, float]:
    """One breath row -> BreathMetrics stamped at the end of the breath, and that time."""
    msg = BreathMetrics()
    for field, value in zip(METRIC_NAMES, row, strict=True):
        setattr(msg, field, int(value) if field == "breath_index" else
                bool(value) if field in _BOOL_METRICS else value)
    t_end = offset_s + msg.start_time_s + msg.duration_s
    msg.header.stamp = stamp(t_end)
    return msg, t_end


def waveform_message(breath: BreathMetrics, rows: np.ndarray, offset_s: float,
                     sample_period_s: float) -> BreathWaveform:
    """That breath's sample rows as one BreathWaveform."""
    wave = BreathWaveform(breath_index=breath.breath_index, sample_period_s=sample_period_s)
    wave.header.stamp = breath.header.stamp
    wave.t_s = (rows[:, 0] + offset_s).tolist()
    for field in WAVE_FIELDS:
        setattr(wave, field, rows[:, COLUMN[field]].tolist())
    return wave


def diagnostic_array(report: DiagnosticReport, node_name: str) -> DiagnosticArray:
    """The runner's report, named by the node's fully qualified name (beds apart)."""
    status = DiagnosticStatus(
        level=LEVELS[report.level], name=f"{node_name}: simulation", message=report.message,
        hardware_id=f"virtual_preterm_patient:{node_name}",
        values=[KeyValue(key=k, value=v) for k, v in report.values.items()])
    arr = DiagnosticArray(status=[status])
    arr.header.stamp = stamp(report.sim_time_s)
    return arr
