"""ROS messages of the patient's output rows (sample rows, breath rows, reports).

Field orders come from the model (``SAMPLE_COLUMNS``, ``METRIC_NAMES``) and
the contract (``STATE_FIELDS``, ``FLOAT_STREAMS``); stamps are simulated time.
"""

from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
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
    """The message objects the sample hot path reuses (fill, publish, fill again)."""

    def __init__(self) -> None:
        self.state, self.float, self.clock = RespiratoryState(), Float64(), Clock()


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
