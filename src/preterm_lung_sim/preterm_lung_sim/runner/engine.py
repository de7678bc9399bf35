"""The one simulation loop: a scenario's patient over time, handed to sinks.

Every path that runs a patient through time -- the ROS node, ``simulate``
(with or without a recording), ``run_batch``, Table 5, calibration, cohorts,
in-process trial policies, fits and steady state -- builds an :class:`Engine`
and calls :meth:`Engine.step` (or :meth:`Engine.run`, the loop below).
Nothing else advances a :class:`~preterm_lung_sim.model.patient.Patient`.

One step::

    apply what is due now (queued commands, then scenario events), once,
    with a history entry each;
    advance the patient to the next stop: the next event, the horizon,
    the cut's breath count or its chunk length, whichever comes first;
    hand the step's samples and breaths to every sink;
    note a CPAP trigger of the model, the failure, the horizon.

The loop (:meth:`Engine.run`) is observe, decide, step: after every step a
``controller`` callback may return commands, which the next step applies
(with ``Cut.max_breaths == 1`` that is exactly the end of the breath that
caused them, as the lockstep trial over DDS).

How time is cut into steps is a :class:`Cut`: it decides what a sink gets
at once and, where samples are taken, where the integrator must stop.  Two
runs of one scenario with the same cut are bit-identical whatever the sinks
(a sink never changes what the patient does).  Runs with different cuts
agree to the integrator's tolerance: sample instants and chunk ends are
integrator stops (docs/engine.md).

Pacing (real-time factor), lockstep and threads are adapters around this
loop (:mod:`.runner`); so are the ROS node and the recorders (sinks).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

import numpy as np

from preterm_lung_sim.interface.scenario import DEFAULT_HORIZON_H, Event, Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import ParameterError, PatientParams
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, Patient, SolverError, check_command

OK, WARN, ERROR = 0, 1, 2
TIME_EPS_S = 1e-9
#: With neither a chunk length nor a horizon, one step integrates at most this long.
MAX_STEP_S = 86_400.0

#: The two commands, by their contract names (``cpap_pressure``, ``larynx_resistance``).
CPAP, LARYNX = "cpap_pressure", "larynx_resistance"
#: A scenario event's key -> the command it sets.
EVENT_COMMANDS = {"cpap_pressure_cmh2o": CPAP, "larynx_resistance_cmh2o_s_l": LARYNX}


@dataclass(frozen=True)
class Cut:
    """How the loop cuts simulated time into steps.

    :param chunk_s: simulated seconds per step at most (``inf``: to the next stop).
    :param sample_rate_hz: sample rows at this rate (0: none; then no integrator
        stop at sample instants).
    :param max_breaths: completed breaths per step at most (1: one breath per step,
        ending exactly at its boundary; ``None``: no limit).
    """

    chunk_s: float = math.inf
    sample_rate_hz: float = 0.0
    max_breaths: int | None = 5000

    def __post_init__(self) -> None:
        if not self.chunk_s > 0.0:
            raise ValueError(f"Cut.chunk_s = {self.chunk_s!r} must be > 0")
        if not (self.sample_rate_hz >= 0.0 and math.isfinite(self.sample_rate_hz)):
            raise ValueError(f"Cut.sample_rate_hz = {self.sample_rate_hz!r} must be >= 0")
        if self.sample_rate_hz > 0.0 and not math.isfinite(self.chunk_s):
            raise ValueError("Cut: sampled steps need a finite chunk_s")
        if self.max_breaths is not None and self.max_breaths < 1:
            raise ValueError(f"Cut.max_breaths = {self.max_breaths!r} must be >= 1")

    @property
    def sample_period_s(self) -> float:
        return 1.0 / self.sample_rate_hz if self.sample_rate_hz > 0.0 else 0.0


#: Breath metrics only, thousands of breaths per step (Table 5, cohorts, run_batch).
BATCH = Cut()
#: One breath per step, no samples (in-process controllers, the node's breaths mode).
BREATHS = Cut(chunk_s=60.0, max_breaths=1)


def sampled(rate_hz: float = 100.0, chunk_s: float = 60.0) -> Cut:
    """Sample rows at ``rate_hz`` in steps of ``chunk_s`` (recordings, fits, the node)."""
    return Cut(chunk_s=chunk_s, sample_rate_hz=rate_hz, max_breaths=None)


@dataclass(frozen=True)
class Change:
    """One entry of a run's history: a command, an event or the model's CPAP trigger."""

    time_s: float  # simulated time since the start of this patient (t = 0)
    topic: str  # ``cpap_pressure``, ``larynx_resistance`` or ``event``
    value: Any  # the new value (an event: its description)
    old: Any = None
    source: str = "command"  # command / subscription / policy / scenario / model

    def to_dict(self, offset_s: float = 0.0) -> dict[str, Any]:
        out: dict[str, Any] = {"time_s": self.time_s + offset_s, "topic": self.topic,
                               "value": self.value, "source": self.source}
        if self.old is not None:
            out["old"] = self.old
        return out


class Step(NamedTuple):
    """What one step produced (arrays are the patient's; copy to keep).

    Immutable; a named tuple because the loop makes one per step (one per
    breath in process: ~4x cheaper than a frozen dataclass).
    """

    samples: np.ndarray  # (n, len(SAMPLE_COLUMNS)); t_s column is patient time
    breaths: np.ndarray  # (m, bl.N_MET)
    t_start_s: float
    t_end_s: float
    offset_s: float  # published time = offset_s + patient time


class Sink(Protocol):
    """Where the loop's output goes.  A sink never changes what the patient does."""

    def step(self, step: Step, engine: Engine) -> None:
        """Samples and breaths of one step."""

    def applied(self, change: Change, engine: Engine) -> None:
        """A command or event was applied (``change.old == change.value`` is possible)."""

    def note(self, level: int, message: str) -> None:
        """Something worth a log line (OK, WARN, ERROR)."""


class NullSink:
    """A sink that ignores everything (subclass and override what you need)."""

    def step(self, step: Step, engine: Engine) -> None:
        return None

    def applied(self, change: Change, engine: Engine) -> None:
        return None

    def note(self, level: int, message: str) -> None:
        return None


class BreathCollector(NullSink):
    """Keeps every breath's metric row (Table 5, cohorts, calibration, trials)."""

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []

    def step(self, step: Step, engine: Engine) -> None:
        if len(step.breaths):
            self._parts.append(step.breaths.copy())

    @property
    def metrics(self) -> np.ndarray:
        """Every breath so far, one row each (``bl.METRIC_NAMES`` columns)."""
        if not self._parts:
            return np.empty((0, bl.N_MET))
        if len(self._parts) > 1:
            self._parts = [np.concatenate(self._parts)]
        return self._parts[0]


class SampleCollector(NullSink):
    """Keeps every sample row (fits, tests); published time in column 0."""

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []

    def step(self, step: Step, engine: Engine) -> None:
        if len(step.samples):
            rows = step.samples.copy()
            rows[:, 0] += step.offset_s
            self._parts.append(rows)

    @property
    def samples(self) -> np.ndarray:
        if not self._parts:
            return np.empty((0, len(SAMPLE_COLUMNS)))
        if len(self._parts) > 1:
            self._parts = [np.concatenate(self._parts)]
        return self._parts[0]


@dataclass
class Outcome:
    """How a run ended."""

    scenario: str
    failed: bool
    ttf_s: float | None
    simulated_s: float
    breaths: int
    stop: str  # failure / horizon / controller
    history: list[Change] = field(default_factory=list)

    @property
    def ttf_hours(self) -> float | None:
        return None if self.ttf_s is None else self.ttf_s / 3600.0

    @property
    def cpap_start_s(self) -> float:
        """When the model's CPAP trigger fired (NaN: it did not)."""
        for change in self.history:
            if change.source == "model" and change.topic == CPAP:
                return change.time_s
        return math.nan


#: ``controller(step, engine)``: commands to apply from the next step on, or None.
Controller = Callable[[Step, "Engine"], Mapping[str, float] | None]


class Engine:
    """One scenario's patient over time (see the module docstring).

    :param scenario: the resolved scenario (parameters, events, horizon).
    :param sinks: where each step's output goes, in this order.
    :param cut: how time is cut into steps.
    :param stop_on_failure: stop at the failure criterion (the node may run on).
    :param horizon_s: override the scenario's horizon (``math.inf``: none);
        ``None`` takes the scenario's, and without one runs until failure.
    """

    def __init__(self, scenario: Scenario, sinks: Sequence[Sink] = (), cut: Cut = BATCH, *,
                 stop_on_failure: bool = True, horizon_s: float | None = None) -> None:
        self.scenario = scenario
        self.sinks: list[Sink] = list(sinks)
        self.cut = cut  # the property below: also sets the step's three numbers
        self.stop_on_failure = stop_on_failure
        self.horizon_s = math.inf
        self.set_horizon(horizon_s)
        self.params: PatientParams = scenario.params
        self.offset_s = 0.0
        self.history: list[Change] = []
        self.events_applied = 0
        self._queue: list[tuple[str, float, str]] = []
        self._start(scenario.params)
        self.commands = {CPAP: self.patient.p_ao_cmh2o,
                         LARYNX: self.patient.larynx_resistance_cmh2o_s_l}

    def _start(self, params: PatientParams) -> None:
        self.params = params
        self.patient = Patient(params)
        self._next_event = 0
        self._event_times = [e.at_s for e in self.scenario.events] + [math.inf]
        self.breaths_done = 0
        self.failure_noted = False
        self._t = self.patient.t_s  # patient time, read once per step (only advance moves it)

    @property
    def cut(self) -> Cut:
        """How time is cut into steps (may change between steps: the node, steady state)."""
        return self._cut

    @cut.setter
    def cut(self, cut: Cut) -> None:
        self._cut = cut
        # read by every step: kept as plain attributes (a Cut is frozen)
        self._chunk_s, self._sample_period_s = cut.chunk_s, cut.sample_period_s
        self._max_breaths = cut.max_breaths

    # ----------------------------------------------------------------- status
    @property
    def t_s(self) -> float:
        """Patient time (s since this patient's start)."""
        return self._t

    @property
    def sim_time_s(self) -> float:
        """Published time: monotonic across resets."""
        return self.offset_s + self._t

    @property
    def horizon_reached(self) -> bool:
        return self._t >= self.horizon_s - TIME_EPS_S

    @property
    def stopped_at_failure(self) -> bool:
        return self.stop_on_failure and self.failure_noted

    @property
    def done(self) -> bool:
        """Nothing more to integrate: failed (with stop_on_failure) or at the horizon."""
        return self.stopped_at_failure or self.horizon_reached

    def outcome(self, stop: str | None = None) -> Outcome:
        patient = self.patient
        if stop is None:
            stop = "failure" if patient.failed else "horizon" if self.horizon_reached else "open"
        return Outcome(self.scenario.name, patient.failed, patient.failure_time_s, patient.t_s,
                       self.breaths_done, stop, list(self.history))

    def values(self) -> dict[str, str]:
        """The loop's diagnostic values (strings, as DiagnosticStatus carries them)."""
        ttf = self.patient.failure_time_s
        return {
            "sim_time_s": f"{self.sim_time_s:.6f}", "patient_time_s": f"{self.patient.t_s:.6f}",
            "breath_index": str(self.patient.breath_index), "failed": str(self.patient.failed),
            "ttf_s": "" if ttf is None else f"{ttf:.3f}",
            "cpap_pressure_cmh2o": f"{self.commands[CPAP]:g}",
            "larynx_resistance_cmh2o_s_l": f"{self.commands[LARYNX]:g}",
            "events_applied": str(self.events_applied),
            "scenario": self.scenario.name,
        }

    # --------------------------------------------------------------- commands
    def command(self, name: str, value: float, source: str = "command") -> float:
        """Queue a command (validated now: ParameterError); it applies at the next step."""
        checked = check_command(name, value)
        self._queue.append((name, checked, source))
        return checked

    def _apply_command(self, name: str, value: float, source: str) -> None:
        if name == CPAP:
            self.patient.set_cpap_pressure(value)
        else:
            self.patient.set_larynx_resistance(value)
        old = self.commands[name]
        self.commands[name] = value
        change = Change(self._t, name, value, old, source)
        if value != old:
            self.history.append(change)
        for sink in self.sinks:
            sink.applied(change, self)

    def _apply_event(self, event: Event) -> None:
        command = EVENT_COMMANDS.get(event.kind)
        if command is not None:
            self.events_applied += 1
            self._note(OK, f"scenario event {event.describe()}")
            self._apply_command(command, float(event.value), "scenario")
            return
        if event.kind == "apnea_s":
            self.patient.start_apnea(float(event.value))
        else:  # "set"
            self.patient.update_parameters(dict(event.value))
            self.params = self.patient.params
        self.events_applied += 1
        change = Change(self._t, "event", event.describe(), None, "scenario")
        self.history.append(change)
        self._note(OK, f"scenario event {event.describe()}")
        for sink in self.sinks:
            sink.applied(change, self)

    def set_horizon(self, horizon_s: float | None) -> None:
        """A new horizon (None: the scenario's; ``inf`` or <= 0: none)."""
        horizon = self.scenario.horizon_s if horizon_s is None else horizon_s
        self.horizon_s = math.inf if horizon is None or horizon <= 0.0 else horizon

    def apply_due(self) -> None:
        """Queued commands, then the scenario events due now, once each."""
        while self._queue:
            self._apply_command(*self._queue.pop(0))
        events = self.scenario.events
        while self._event_times[self._next_event] <= self._t + TIME_EPS_S:
            event = events[self._next_event]
            self._next_event += 1
            try:
                self._apply_event(event)
            except (ParameterError, SolverError) as exc:
                self._note(ERROR, f"event {event.describe()} failed: {exc}")

    def _note(self, level: int, message: str) -> None:
        for sink in self.sinks:
            sink.note(level, message)

    # ------------------------------------------------------------------- step
    def step(self) -> Step | None:
        """One step (see the module docstring); None when :attr:`done`.

        :raises SolverError: the integrator could not advance (the run is over;
            :meth:`reset` starts again).
        """
        patient = self.patient
        t = self._t
        if self._queue or self._event_times[self._next_event] <= t + TIME_EPS_S:
            self.apply_due()
        horizon_s = self.horizon_s
        if t >= horizon_s - TIME_EPS_S or (self.stop_on_failure and self.failure_noted):
            return None
        stop_s = min(self._event_times[self._next_event], horizon_s)
        duration = min(self._chunk_s, stop_s - t, MAX_STEP_S)
        chunk = patient.advance(duration, self._sample_period_s, self.stop_on_failure,
                                self._max_breaths)
        breaths = chunk.breaths
        t_end = self._t = patient.t_s
        step = Step(chunk.samples, breaths, t, t_end, self.offset_s)
        newly_failed = False
        n_breaths = len(breaths)
        if n_breaths:  # CPAP trigger and failure change only at a breath's end
            self.breaths_done += n_breaths
            if patient.p_ao_cmh2o != self.commands[CPAP]:
                self._model_trigger(breaths)
            newly_failed = not self.failure_noted and breaths.item(-1, bl.M_FAILED) != 0.0
        for sink in self.sinks:
            sink.step(step, self)
        if newly_failed:
            self.failure_noted = True
            ttf = patient.failure_time_s or 0.0
            self._note(ERROR, f"failure criterion reached: TTF = {ttf:.1f} s "
                              f"({ttf / 3600.0:.3f} h) after {patient.breath_index} breaths")
        if t_end >= stop_s - TIME_EPS_S:
            if t_end >= self.horizon_s - TIME_EPS_S and duration > TIME_EPS_S:
                self._note(OK, f"horizon reached at t = {t_end:.1f} s")
            self.apply_due()  # events at the step's end apply now (a sink may read them)
        return step

    def _model_trigger(self, breaths: np.ndarray) -> None:
        """The model's own CPAP trigger fired in this step (Table 5, s9-s14)."""
        old, new = self.commands[CPAP], self.patient.p_ao_cmh2o
        pao = breaths[:, bl.M_PAO] if len(breaths) else np.empty(0)
        later = np.nonzero(pao != old)[0]
        if len(later):
            t = float(breaths[later[0], bl.M_START])
        elif len(breaths):  # fired at the step's last breath: from its end
            t = float(breaths[-1, bl.M_START] + breaths[-1, bl.M_DURATION])
        else:
            t = self._t
        self.commands[CPAP] = new
        change = Change(t, CPAP, new, old, "model")
        self.history.append(change)
        self._note(OK, f"{CPAP} = {new:g} from t = {t:.2f} s (the model's CPAP trigger)")
        for sink in self.sinks:
            sink.applied(change, self)

    def run(self, controller: Controller | None = None,
            progress: Callable[[float], None] | None = None) -> Outcome:
        """Step until failure or the horizon (or a controller returns ``{"stop": 1}``)."""
        step_once = self.step
        while True:
            step = step_once()
            if step is None:
                return self.outcome()
            if progress is not None:
                progress(self._t)
            if controller is not None and len(step.breaths):
                commands = controller(step, self)
                if commands:
                    if commands.get("stop"):
                        return self.outcome("controller")
                    for name, value in commands.items():
                        self.command(name, value, "policy")

    def reset(self, params: PatientParams | None = None, offset_s: float | None = None) -> None:
        """Back to t = 0 (of a patient with ``params``); the commands in force stay."""
        if offset_s is not None:
            self.offset_s = offset_s
        self._queue.clear()
        self._start(params or self.params)
        self.patient.set_cpap_pressure(self.commands[CPAP])
        self.patient.set_larynx_resistance(self.commands[LARYNX])


def run_scenario(scenario: Scenario, sinks: Sequence[Sink] = (), cut: Cut = BATCH, *,
                 max_hours: float | None = None, controller: Controller | None = None,
                 progress: Callable[[float], None] | None = None) -> Outcome:
    """Run ``scenario`` to failure or its horizon (``max_hours`` overrides; default 60 h)."""
    if max_hours is not None:
        horizon_s = max_hours * 3600.0
    elif scenario.horizon_s:
        horizon_s = scenario.horizon_s
    else:
        horizon_s = DEFAULT_HORIZON_H * 3600.0
    return Engine(scenario, sinks, cut, horizon_s=horizon_s).run(controller, progress)


def run_batch(scenario: Scenario, max_hours: float | None = None,
              progress: Callable[[float], None] | None = None, cut: Cut = BATCH,
              ) -> tuple[Outcome, np.ndarray]:
    """Run without ROS to failure or the horizon: the outcome and every breath's metrics.

    Metrics columns: ``model.breath_loop.METRIC_NAMES``.  ``max_hours``
    overrides the scenario's horizon (default 60 h when it has none).
    """
    collector = BreathCollector()
    outcome = run_scenario(scenario, [collector], cut, max_hours=max_hours, progress=progress)
    return outcome, collector.metrics
