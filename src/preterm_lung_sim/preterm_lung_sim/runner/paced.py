"""What the patient does over time, without ROS: pacing, lockstep, commands, events.

:class:`PatientRunner` owns a :class:`~preterm_lung_sim.model.patient.Patient`
and drives it in the simulation thread:

* **pacing** -- with ``real_time_factor`` r > 0 each chunk is published once
  the monotonic clock reaches ``anchor + simulated_elapsed / r`` (never
  early, no drift; re-anchored on resume, reset, r changes or when more than
  :data:`MAX_LAG_S` behind, so it never bursts to catch up); r = 0 runs as
  fast as possible;
* **publication modes** -- ``samples``: chunks of ``chunk_s`` sampled at
  ``publish_rate_hz``; ``breaths``: one breath per step (exactly to the
  breath boundary), optionally with that breath's sampled waveforms;
* **lockstep** -- with ``breath_sync`` and an acknowledging peer, after each
  breath (each N-th with ``decision_every_breaths`` N: the controller's
  decision period) the loop holds until ``ack(index)`` for it arrives or
  ``breath_sync_timeout_s`` passes (then it runs free until the next ack);
* **commands** -- applied once, at the next step boundary, with a history;
* **events and horizon** of the scenario, exactly at their simulated times;
* reset, pause, and the diagnostic values.

It publishes through a :class:`Sink` handed in by its owner (the ROS node,
or a list in the tests); requests from other threads go through
:meth:`post` / :meth:`post_and_wait`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from preterm_lung_sim.interface.contract import PATIENT_PARAM_BY_NAME, check_chunk_buffers
from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model.params import ParameterError, params_from_mapping, to_flat_dict
from preterm_lung_sim.model.patient import Patient, SolverError, check_command

from .engine import ERROR, OK, WARN, Change, Cut, Engine, NullSink, Step

WARN_HOLD_S = 5.0  # a rejected command keeps the status at WARN this long (wall)
MAX_LAG_S = 1.0  # further behind the wall deadline than this: re-anchor, do not burst
IDLE_SLICE_S = 0.1  # paused / stopped: wake up at least this often
SERVICE_TIMEOUT_S = 5.0
DIAG_PERIOD_S = 1.0  # wall
BREATH_STEP_MAX_S = 60.0  # breaths mode: one step never integrates more than this


class Sink(Protocol):
    """Where the runner's output goes (the node publishes and records it)."""

    def samples(self, rows: np.ndarray, offset_s: float, clock: bool) -> None:
        """Sample rows (``SAMPLE_COLUMNS``); ``clock``: also publish the clock."""

    def breaths(self, rows: np.ndarray, offset_s: float,
                waveforms: list[np.ndarray] | None) -> None:
        """Completed breaths (``METRIC_NAMES`` rows), optionally their sample rows."""

    def clock(self, t_s: float) -> None:
        """Simulated time (publish_mode breaths: once per breath)."""

    def diagnostics(self, report: DiagnosticReport) -> None:
        """The status, on events and at 1 Hz wall."""

    def applied(self, name: str, value: float, t_s: float) -> None:
        """A command was applied (the node records it)."""

    def log(self, level: int, message: str) -> None:
        """A message for the log (OK = info, WARN, ERROR)."""

    def ack_peers(self) -> int:
        """How many nodes publish breath acknowledgements."""


@dataclass(frozen=True)
class DiagnosticReport:
    """The patient's status as plain data."""

    level: int
    message: str
    sim_time_s: float
    values: dict[str, str]


@dataclass
class Settings:
    """Node parameters the runner uses (defaults and ranges: interface.contract)."""

    real_time_factor: float = 1.0
    publish_rate_hz: float = 100.0
    chunk_s: float = 0.01
    stop_on_failure: bool = False
    clock_max_rate_hz: float = 500.0
    breath_sync: bool = False
    breath_sync_timeout_s: float = 1.0
    horizon_h: float = 0.0
    publish_mode: str = "samples"
    breath_waveforms: bool = False
    publish_clock: bool = True
    start_paused: bool = False
    breath_sync_start_timeout_s: float = 10.0
    decision_every_breaths: int = 1

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> Settings:
        """Validated settings from node parameter values (unknown keys ignored)."""
        kwargs = {k: PATIENT_PARAM_BY_NAME[k].check(v) for k, v in values.items()
                  if k in cls.__dataclass_fields__}
        settings = cls(**kwargs)
        check_chunk_buffers(settings.publish_rate_hz, settings.chunk_s)
        return settings


class _LoopEvents(NullSink):
    """The engine's notices, turned into the runner's sink calls (log, records, status)."""

    def __init__(self, runner: PatientRunner) -> None:
        self.runner = runner

    def applied(self, change: Change, engine: Engine) -> None:
        runner = self.runner
        if change.topic in runner.commands and change.source != "model":
            runner.sink.applied(change.topic, float(change.value),
                                engine.offset_s + change.time_s)
        if change.topic in runner.commands and change.value != change.old:
            runner.sink.log(OK, f"{change.topic} = {change.value:g} from t = "
                                f"{engine.offset_s + change.time_s:.2f} s (patient time "
                                f"{change.time_s:.2f} s, {change.source})")
            runner.publish_diagnostics()

    def note(self, level: int, message: str) -> None:
        if not message.startswith(("cpap_pressure =", "larynx_resistance =")):
            self.runner.sink.log(level, message)


class PatientRunner:
    """The patient over time, paced and in lockstep (see the module docstring).

    The loop itself (events, commands, horizon, failure) is the
    :class:`~.engine.Engine`; this class adds the wall clock, the lockstep
    gate, requests from other threads, reset, pause and the diagnostics.
    """

    def __init__(self, scenario: Scenario, settings: Settings, sink: Sink,
                 monotonic: Callable[[], float] = time.monotonic) -> None:
        self.scenario = scenario
        self.settings = settings
        self.sink = sink
        self._now = monotonic
        self.engine = Engine(scenario, [_LoopEvents(self)], self._cut(),
                             stop_on_failure=settings.stop_on_failure,
                             horizon_s=self._horizon_s())
        self._lock = threading.Lock()
        self._pending_model: dict[str, Any] = {}
        self._actions: deque[Callable[[], None]] = deque()
        self._wake = threading.Event()
        self._stop_event = threading.Event()
        self._last_stamp_s = -math.inf
        self.paused = settings.start_paused
        self.halted: str | None = None
        self.fault: str | None = None  # e.g. recording stopped: ERROR, but integration goes on
        self._last_warning: tuple[float, str] | None = None
        self.stopped = False
        self._reanchor = True
        self._anchor_wall = 0.0
        self._anchor_sim = 0.0
        self._diag_wall = self._now()
        self._diag_sim = 0.0
        self._clock_wall = -math.inf
        self.samples_published = 0
        self.breaths_published = 0
        self.commands_rejected = 0
        self._acked = -1
        self._sync_pending: int | None = None
        self._sync_deadline = 0.0
        self._sync_lost = False
        self._gate_deadline: float | None = None  # lockstep start gate (breath 0)

    # ------------------------------------------------------------ the loop's
    @property
    def patient(self) -> Patient:
        return self.engine.patient

    @property
    def params(self) -> Any:
        return self.engine.params

    @property
    def commands(self) -> dict[str, float]:
        """The commands in force, by contract name."""
        return self.engine.commands

    @property
    def command_history(self) -> list[dict[str, Any]]:
        """Every applied change (published time), as the recordings store it."""
        return [c.to_dict(self.engine.offset_s) for c in self.engine.history]

    @property
    def events_applied(self) -> int:
        return self.engine.events_applied

    @property
    def offset_s(self) -> float:
        return self.engine.offset_s

    def _cut(self) -> Cut:
        """How the loop cuts time for the current settings.

        Lockstep as fast as possible (``breath_sync``, ``real_time_factor`` 0) takes
        one breath (with its samples) per step: the loop waits at every breath end
        anyway, and a controller's command then applies exactly at the end of the
        breath that caused it, as in process (``control.loop.run_policy``).  Free
        running, a step is ``chunk_s`` (commands apply at its end).
        """
        s = self.settings
        if s.publish_mode == "samples" and s.breath_sync and s.real_time_factor == 0.0:
            return Cut(chunk_s=BREATH_STEP_MAX_S, sample_rate_hz=s.publish_rate_hz,
                       max_breaths=1)
        if s.publish_mode == "breaths":
            rate = s.publish_rate_hz if s.breath_waveforms else 0.0
            return Cut(chunk_s=BREATH_STEP_MAX_S, sample_rate_hz=rate, max_breaths=1)
        return Cut(chunk_s=s.chunk_s, sample_rate_hz=s.publish_rate_hz, max_breaths=None)

    def _horizon_s(self) -> float | None:
        return self.settings.horizon_h * 3600.0 if self.settings.horizon_h > 0.0 else None

    # ---------------------------------------------------------------- threads
    def post(self, action: Callable[[], None]) -> None:
        """Run ``action`` in the simulation thread at the next step boundary."""
        self._actions.append(action)
        self._wake.set()

    def post_and_wait(self, action: Callable[[], str],
                      timeout_s: float = SERVICE_TIMEOUT_S) -> tuple[bool, str]:
        """Run ``action`` in the simulation thread and wait for its message."""
        done = threading.Event()
        result: list[str] = []

        def run() -> None:
            try:
                result.append(action())
            finally:
                done.set()

        self.post(run)
        deadline = self._now() + timeout_s
        while not done.wait(0.05):
            if self.stopped or self._now() > deadline:
                return False, "the simulation loop did not answer (shutting down?)"
        return (True, result[0]) if result else (False, "request failed (see the log)")

    def run_actions(self) -> None:
        """Apply what other threads handed over (simulation thread)."""
        self._wake.clear()
        while self._actions:
            action = self._actions.popleft()
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - input must never kill the patient
                self.sink.log(ERROR, f"request failed: {exc!r}")

    def request_stop(self) -> None:
        """Leave :meth:`run` at once (any thread; not from a signal handler)."""
        self.stopped = True
        self._stop_event.set()
        self._wake.set()

    def stop_from_signal(self) -> None:
        """Leave :meth:`run` within :data:`IDLE_SLICE_S` (signal handlers).

        Only a flag: a Python signal handler runs in the main thread between
        two bytecodes, possibly inside ``Event.wait`` with the event's lock
        held, so setting an event here can deadlock the loop it should stop.
        Every wait of the loop is bounded by :data:`IDLE_SLICE_S`.
        """
        self.stopped = True

    # --------------------------------------------------------------- requests
    def command(self, name: str, value: float) -> None:
        """A command message arrived (any thread): checked once, applied at the next step."""
        try:
            value = check_command(name, value)
        except ParameterError as exc:
            self.reject(name, exc)
            return
        self.post(lambda: self._queue_command(name, value))

    def _queue_command(self, name: str, value: float) -> None:
        self.engine.command(name, value, "subscription")
        self.engine.apply_due()  # now, also while paused: the next step starts with it

    def reject(self, name: str, exc: Exception) -> None:
        """An invalid command: WARN for a while; the last valid value stays."""
        reason = f"rejected {name} command: {exc}; keeping {self.commands[name]:g}"
        self.commands_rejected += 1
        self._last_warning = (self._now(), reason)
        self.sink.log(WARN, reason)
        self.post(self.publish_diagnostics)

    def ack(self, index: int) -> None:
        """A controller has handled breath ``index`` (any thread)."""
        self.post(lambda: self._on_ack(index))

    def _on_ack(self, index: int) -> None:
        self._acked = max(self._acked, index)
        if self._sync_lost:
            self._sync_lost = False
            self.sink.log(OK, "breath_ack received again: lockstep resumed")

    def set_settings(self, values: dict[str, Any]) -> None:
        """Immediate node parameter changes (validated already; any thread)."""
        def apply() -> None:
            for key, value in values.items():
                if key in Settings.__dataclass_fields__:
                    setattr(self.settings, key, value)
            if {"real_time_factor", "chunk_s"} & set(values):
                self._reanchor = True
            if values.get("breath_sync") is False:
                self._sync_pending = None
            self.engine.cut = self._cut()
            self.engine.stop_on_failure = self.settings.stop_on_failure
            if "horizon_h" in values:
                self.engine.set_horizon(self._horizon_s())
        self.post(apply)

    def stage_model_parameters(self, values: dict[str, Any]) -> None:
        """Model parameter changes that apply at the next reset (any thread)."""
        with self._lock:
            self._pending_model.update(values)

    def pending_model_parameters(self) -> dict[str, Any]:
        with self._lock:
            return {**to_flat_dict(self.params), **self._pending_model}

    def reset(self) -> str:
        """Back to the initial conditions; published time keeps increasing (sim thread)."""
        with self._lock:
            pending, self._pending_model = self._pending_model, {}
        params = params_from_mapping({**to_flat_dict(self.params), **pending}) if pending \
            else self.params
        offset = self.offset_s
        if math.isfinite(self._last_stamp_s):
            offset = max(self.sim_time_s, self._last_stamp_s) \
                + 1.0 / self.settings.publish_rate_hz
        self.engine.reset(params, offset)
        self.halted = None
        self._reanchor = True
        self._acked = -1
        self._sync_pending = None
        self._gate_deadline = None
        message = (f"patient reset; simulated time continues at {self.offset_s:.3f} s "
                   "(breath_index restarts at 0)")
        self.sink.log(OK, message)
        self.publish_diagnostics()
        return message

    def pause(self, paused: bool) -> str:
        """Pause or resume (simulation thread); the message gives the exact times."""
        self.paused = paused
        self._reanchor = True
        if not paused:  # a pending breath_ack wait restarts its timeout
            self._sync_deadline = self._now() + self.settings.breath_sync_timeout_s
        message = (f"{'paused' if paused else 'running'} at sim_time_s={self.sim_time_s:.6f} "
                   f"patient_time_s={self.patient.t_s:.6f} "
                   f"breath_index={self.patient.breath_index}")
        self.sink.log(OK, message)
        self.publish_diagnostics()
        return message

    # ------------------------------------------------------------------ status
    @property
    def sim_time_s(self) -> float:
        """Simulated time as published (monotonic across resets)."""
        return self.engine.sim_time_s

    @property
    def horizon_s(self) -> float | None:
        h = self.engine.horizon_s
        return h if math.isfinite(h) else None

    @property
    def horizon_reached(self) -> bool:
        return self.engine.horizon_reached

    @property
    def integrating(self) -> bool:
        """True unless paused, halted, stopped at failure or at the horizon."""
        return not (self.paused or self.halted or self.engine.done)

    def status(self) -> tuple[int, str]:
        """Level and message."""
        if self.halted:
            return ERROR, self.halted
        if self.patient.failed:
            ttf = self.patient.failure_time_s or 0.0
            return ERROR, f"failure reached: TTF = {ttf:.1f} s ({ttf / 3600.0:.3f} h)"
        if self.fault:
            return ERROR, self.fault
        warning = self._last_warning
        if warning and self._now() - warning[0] < WARN_HOLD_S:
            return WARN, warning[1]
        if self.horizon_reached:
            return OK, f"horizon reached at {self.patient.t_s:.1f} s"
        if self._gate_deadline is not None and not self.paused:
            return OK, "lockstep: waiting for the breath_ack peer before breath 0"
        return OK, "paused" if self.paused else "running"

    def report(self) -> DiagnosticReport:
        """The diagnostic values (resets the achieved real-time-factor window)."""
        now = self._now()
        sim = self.sim_time_s
        rtf = (sim - self._diag_sim) / max(now - self._diag_wall, 1e-9)
        self._diag_wall, self._diag_sim = now, sim
        level, message = self.status()
        s = self.settings
        values = {
            **self.engine.values(), "paused": str(self.paused),
            "real_time_factor_setting": f"{s.real_time_factor:g}",
            "achieved_real_time_factor": f"{rtf:.1f}",
            "samples_published": str(self.samples_published),
            "breaths_published": str(self.breaths_published),
            "commands_rejected": str(self.commands_rejected),
            "publish_mode": s.publish_mode,
            "breath_sync": ("off" if not s.breath_sync else
                            "lost (no breath_ack)" if self._sync_lost else
                            "waiting for peer" if self._gate_deadline is not None else "on"),
            "breath_ack_publishers": str(self.sink.ack_peers()),
        }
        return DiagnosticReport(level, message, sim, values)

    def publish_diagnostics(self) -> None:
        self.sink.diagnostics(self.report())

    # -------------------------------------------------------------------- loop
    def _clock_due(self) -> bool:
        """Samples mode: /clock for this chunk?  At most clock_max_rate_hz per wall second."""
        if not self.settings.publish_clock:
            return False
        rate = self.settings.clock_max_rate_hz
        if rate <= 0.0:
            return True
        now = self._now()
        if now - self._clock_wall < 1.0 / rate:
            return False
        self._clock_wall = now
        return True

    def step(self) -> None:
        """One step of the loop (a chunk, or a breath) and its publication."""
        engine = self.engine
        noted = engine.failure_noted
        try:
            step = engine.step()
        except SolverError as exc:
            self.halted = f"solver error: {exc} (call reset)"
            self.sink.log(ERROR, self.halted)
            self.publish_diagnostics()
            return
        if step is None:
            return
        self._publish(step, self.settings.publish_mode == "breaths")
        if engine.failure_noted != noted or step.t_end_s >= engine.horizon_s - 1e-9:
            self.publish_diagnostics()

    def _publish(self, step: Step, breaths_mode: bool) -> None:
        off, samples, breaths = step.offset_s, step.samples, step.breaths
        if breaths_mode:
            waveforms = [samples] if self.settings.breath_waveforms else None
            if len(breaths):
                self.sink.breaths(breaths, off, waveforms)
                if self.settings.publish_clock:
                    self.sink.clock(off + step.t_end_s)
            self._last_stamp_s = off + step.t_end_s
        else:
            if len(samples):
                self.sink.samples(samples, off, self._clock_due())
                self.samples_published += len(samples)
                self._last_stamp_s = off + float(samples[-1, 0])
            if len(breaths):
                self.sink.breaths(breaths, off, None)
        self.breaths_published += len(breaths)
        if len(breaths) and self.settings.breath_sync and not self._sync_lost:
            held = self._decision_breath(breaths)
            if held is not None and self.sink.ack_peers() > 0:  # only with a controller there
                self._sync_pending = held
                self._sync_deadline = self._now() + self.settings.breath_sync_timeout_s

    def _decision_breath(self, breaths: np.ndarray) -> int | None:
        """The last breath of ``breaths`` the controller decides on (``breath_index % N ==
        N - 1``, N = ``decision_every_breaths``): lockstep holds for its ack; None: none."""
        n = self.settings.decision_every_breaths
        last = int(breaths[-1, 0])
        held = last - (last + 1) % n  # the last k <= last with is_decision_breath(k, n)
        return held if held >= int(breaths[0, 0]) else None

    def _start_gate(self) -> bool:
        """True while lockstep holds breath 0 until the acknowledging peer is ready.

        With ``breath_sync`` on, the first breath after start or reset waits until
        the sink reports a ready peer (``ack_peers() > 0``: a breath_ack publisher
        whose reader has matched ``breath``), at most ``breath_sync_start_timeout_s``
        (wall); then it starts without, with a warning.  So every way of starting
        patient and controller (together, in either order) gives the same run.
        """
        s = self.settings
        if not s.breath_sync or self.engine.t_s > 0.0:
            self._gate_deadline = None
            return False
        if self.sink.ack_peers() > 0:
            if self._gate_deadline is not None:
                self.sink.log(OK, "lockstep: breath_ack peer ready, starting at breath 0")
            self._gate_deadline = None
            return False
        now = self._now()
        if self._gate_deadline is None:
            self._gate_deadline = now + s.breath_sync_start_timeout_s
            self.sink.log(OK, "lockstep: holding breath 0 until a breath_ack peer is ready "
                              f"(at most {s.breath_sync_start_timeout_s:g} s)")
            self.publish_diagnostics()
        if now >= self._gate_deadline:
            self._gate_deadline = None
            self.sink.log(WARN, f"lockstep: no breath_ack peer within "
                                f"{s.breath_sync_start_timeout_s:g} s: starting breath 0 "
                                "without it")
            self._sync_lost = True
            return False
        return True

    def _sync_wait(self) -> bool:
        """True while lockstep holds the loop (waiting for a breath_ack)."""
        pending = self._sync_pending
        if pending is None:
            return False
        if self._acked >= pending or not self.settings.breath_sync:
            self._sync_pending = None
            return False
        if self._now() > self._sync_deadline:
            self._sync_pending = None
            self._sync_lost = True
            self.sink.log(WARN, f"no breath_ack for breath {pending} within "
                                f"{self.settings.breath_sync_timeout_s:g} s: continuing "
                                "without lockstep until the next ack")
            return False
        return True

    def _deadline(self, step_s: float) -> float:
        """Monotonic wall time at which the next step's end is due (r > 0)."""
        now = self._now()
        r = self.settings.real_time_factor
        if self._reanchor:
            self._anchor_wall, self._anchor_sim = now, self.sim_time_s
            self._reanchor = False
        due = self._anchor_wall + (self.sim_time_s + step_s - self._anchor_sim) / r
        if now - due > MAX_LAG_S:  # cannot keep up: do not burst to catch up
            self._anchor_wall, self._anchor_sim = now, self.sim_time_s
            due = now + step_s / r
        return due

    def run_once(self) -> None:
        """One iteration: requests, diagnostics, lockstep, pacing, a step."""
        self.run_actions()
        if self._now() - self._diag_wall >= DIAG_PERIOD_S:
            self.publish_diagnostics()
        if not self.integrating:
            self._reanchor = True
            self._wake.wait(IDLE_SLICE_S)
            return
        if self._start_gate():
            self._reanchor = True
            self._wake.wait(min(IDLE_SLICE_S / 4, max(0.0, (self._gate_deadline or 0.0)
                                                      - self._now())))
            return
        if self._sync_wait():
            self._wake.wait(min(IDLE_SLICE_S, max(0.0, self._sync_deadline - self._now())))
            return
        r = self.settings.real_time_factor
        if r > 0.0 and self.settings.publish_mode == "samples":
            remaining = self._deadline(self.settings.chunk_s) - self._now()
            if remaining > 0.0 and (self._wake.wait(min(remaining, IDLE_SLICE_S))
                                    or remaining > IDLE_SLICE_S):
                return  # apply the request (or see a stop) first, then wait for the rest
            self.step()
            return
        if r > 0.0:  # breaths mode: integrate the breath, publish it when it is due
            t_before = self.sim_time_s
            self._pace_after(lambda: self.step(), t_before)
            return
        self.step()

    def _pace_after(self, step: Callable[[], None], t_before: float) -> None:
        """Breaths mode at r > 0: hold the step's output until its end is due."""
        r = self.settings.real_time_factor
        if self._reanchor:
            self._anchor_wall, self._anchor_sim = self._now(), t_before
            self._reanchor = False
        buffered: list[tuple[str, tuple[Any, ...]]] = []
        real_sink = self.sink
        self.sink = _BufferingSink(real_sink, buffered)
        try:
            step()
        finally:
            self.sink = real_sink
        due = self._anchor_wall + (self.sim_time_s - self._anchor_sim) / r
        now = self._now()
        if now - due > MAX_LAG_S:  # cannot keep up: do not burst to catch up
            self._anchor_wall, self._anchor_sim = now, self.sim_time_s
        while due > now and not self.stopped:
            self._stop_event.wait(min(due - now, IDLE_SLICE_S))
            now = self._now()
        for method, args in buffered:
            getattr(real_sink, method)(*args)

    def run(self) -> None:
        """The simulation loop until :meth:`request_stop`."""
        while not self.stopped:
            self.run_once()


class _BufferingSink:
    """Holds publications until they are due (breaths mode at r > 0)."""

    def __init__(self, inner: Sink, out: list[tuple[str, tuple[Any, ...]]]) -> None:
        self._inner = inner
        self._out = out

    def __getattr__(self, name: str) -> Any:
        if name in ("samples", "breaths", "clock", "diagnostics", "applied"):
            return lambda *args: self._out.append((name, args))
        return getattr(self._inner, name)
