"""The patient node's own recording (``record_path``): a rosbag2 MCAP bag, no rclpy.

A bad ``record_path`` (an existing non-empty bag, a file, an unwritable
place) is a :class:`RecordingError` at start, which the node turns into one
line and exit 2.  The node writes through :attr:`NodeRecorder.writer` (blocks
of records, ``nodes._messages.SampleEncoder``).  A write failure later (disk
full) never stops the patient: the node sets :attr:`problem`, reports it (log
+ diagnostics ERROR) and closes the recording, so the bag holds everything up
to the failure and is readable.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.runner.paced import PatientRunner, Settings

from .bag_writer import BagWriter, RecordingError
from .batch import run_metadata
from .qos import default_qos


class NodeParameters(Protocol):
    """What the recorder reads of the node's parameters (``nodes._parameters``)."""

    node_values: dict[str, Any]
    scenario: Scenario
    settings: Settings


class NodeRecorder:
    """Records what the patient publishes and the commands it applies."""

    def __init__(self, writer: BagWriter, path: str, resolve: Callable[[str], str]) -> None:
        self.writer = writer
        self.path = path
        self._resolve = resolve
        self.problem: str | None = None

    @classmethod
    def open(cls, parameters: NodeParameters, node_name: str,
             resolve: Callable[[str], str], clock_topic: str) -> NodeRecorder | None:
        """A recorder when ``record_path`` is set (RecordingError if it cannot start)."""
        path = str(parameters.node_values["record_path"])
        if not path:
            return None
        scenario = parameters.scenario
        writer = BagWriter(path, metadata=run_metadata(
            scenario.params, "patient_node",
            {"node_name": node_name, "scenario": scenario.name,
             "publish_mode": parameters.settings.publish_mode}))
        try:
            for spec in c.TOPICS:
                if spec.name == "breath_ack" or spec.direction == "device" or (
                        spec.name == "breath_waveform"
                        and not parameters.settings.breath_waveforms):
                    continue
                full = clock_topic if spec.name == "clock" else (
                    spec.name if spec.name.startswith("/") else resolve(spec.name))
                writer.add_topic(full, spec.msg_type, default_qos(full))
        except Exception:
            writer.close()
            raise
        return cls(writer, path, resolve)

    def close(self, runner: PatientRunner) -> None:
        """Command history and result records, then the summary; never raises."""
        patient = runner.patient
        failure = patient.failure_time_s
        try:
            if self.problem is None:
                history = [{**entry, "topic": self._resolve(entry["topic"])}
                           if entry["topic"] in c.COMMAND_TOPICS else entry
                           for entry in runner.command_history]
                self.writer.add_metadata("command_history", {"commands": history})
                self.writer.add_metadata("result", {
                    "simulated_s": runner.sim_time_s,
                    "breaths": runner.breaths_published,
                    "failed": patient.failed,
                    "failure_time_s": failure,
                    "ttf_hours": None if failure is None else failure / 3600.0,
                })
        except (RecordingError, OSError) as exc:
            self.problem = self.problem or f"recording to {self.path}: {exc}"
        finally:
            try:
                self.writer.close()
            except (RecordingError, OSError) as exc:
                self.problem = self.problem or f"recording to {self.path}: {exc}"
