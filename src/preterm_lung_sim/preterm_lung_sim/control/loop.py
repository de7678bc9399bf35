"""A controller closed around the one simulation loop, in process (no ROS).

:func:`run_policy` builds a :class:`~preterm_lung_sim.runner.engine.Engine`
with one breath per step and calls the controller at the end of every
breath; what it returns applies from that breath's end (``Engine.run``), as
the lockstep trial over DDS does.  ``observation="device"`` adds 100 Hz
samples to each step and hands the controller what
:class:`~preterm_lung_sim.sensors.Device` measures instead of the model's
breath fields.  Nothing here advances a patient itself.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from preterm_lung_sim.interface.contract import DECISION_EVERY_BREATHS, is_decision_breath
from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
from preterm_lung_sim.runner.engine import (
    BREATHS,
    CPAP,
    LARYNX,
    BreathCollector,
    Cut,
    Engine,
    NullSink,
    Outcome,
    Sink,
    Step,
)
from preterm_lung_sim.sensors import Device, SensorConfig

from .protocol import OBSERVATION_MODES, Context, PolicyParameterError, as_command

#: Device mode: one breath per step, samples at the device's rate.
SAMPLE_RATE_HZ = 100.0
DEVICE_CUT = Cut(chunk_s=60.0, sample_rate_hz=SAMPLE_RATE_HZ, max_breaths=1)
_BOOL = {"apnea", "failed"}
_T, _PAO, _FLOW, _VOL = (SAMPLE_COLUMNS.index(c) for c in
                         ("t_s", "p_ao_cmh2o", "flow_ml_s", "volume_ml"))


def truth_observation(values: Mapping[str, Any]) -> dict[str, Any]:
    """The ``truth`` observation: the breath's fields with their types (node and loop alike)."""
    out: dict[str, Any] = {}
    for name in bl.METRIC_NAMES:
        v = values[name]
        out[name] = int(v) if name == "breath_index" else bool(v) if name in _BOOL else float(v)
    return out


#: field -> (column of the metrics row, the type its value is handed out as)
_FIELDS: dict[str, tuple[int, type]] = {
    name: (i, int if name == "breath_index" else bool if name in _BOOL else float)
    for i, name in enumerate(bl.METRIC_NAMES)}


class BreathObservation(Mapping[str, Any]):
    """The ``truth`` observation of a step's last breath: a read-only mapping over its row.

    The same keys, order, values and types as :func:`truth_observation` (what the
    ``policy_node`` hands a controller over DDS), read from the metrics row only
    when a controller asks for a field: building the dict of all 23 fields for
    every breath cost more than most controllers' ``decide`` (docs/trials.md,
    "Speed").  ``dict(obs)`` (or :meth:`to_dict`) gives that dict.
    """

    __slots__ = ("_breaths",)

    def __init__(self, breaths: np.ndarray) -> None:
        self._breaths = breaths  # (m >= 1, bl.N_MET): the observation is its last row

    def __getitem__(self, name: str) -> Any:
        column, kind = _FIELDS[name]
        return kind(self._breaths.item(-1, column))

    def get(self, name: str, default: Any = None) -> Any:
        field_ = _FIELDS.get(name)
        if field_ is None:
            return default
        return field_[1](self._breaths.item(-1, field_[0]))

    def __contains__(self, name: object) -> bool:
        return name in _FIELDS

    def __iter__(self) -> Iterator[str]:
        return iter(bl.METRIC_NAMES)

    def __len__(self) -> int:
        return bl.N_MET

    def to_dict(self) -> dict[str, Any]:
        """The observation as a plain dict (= :func:`truth_observation` of the row)."""
        row = self._breaths[-1].tolist()
        return {name: kind(row[i]) for name, (i, kind) in _FIELDS.items()}

    def __repr__(self) -> str:
        return f"BreathObservation({self.to_dict()!r})"


@dataclass
class LoopResult:
    """What a closed-loop run gave."""

    outcome: Outcome
    commands: list[tuple[float, str, float]] = field(default_factory=list)  # (t_s, name, value)
    breaths: np.ndarray = field(default_factory=lambda: np.empty((0, bl.N_MET)))
    observations: list[dict[str, Any]] = field(default_factory=list)  # kept on request
    device_truth: dict[str, float] = field(default_factory=dict)  # means over breaths
    wob_mj_total: float | None = None  # device mode: imposed work of breathing, summed

    @property
    def cpap_commands(self) -> list[tuple[float, float]]:
        return [(t, v) for t, n, v in self.commands if n == CPAP]


class _DeviceFeed:
    """Samples since the last breath -> the device observation of each breath."""

    def __init__(self, device: Device) -> None:
        self.device = device
        self.pending: list[np.ndarray] = []
        self.leak_sum = 0.0
        self.open_sum = 0.0
        self.wob_sum = 0.0
        self.n = 0

    def observe(self, step: Step, engine: Engine) -> dict[str, Any]:
        if len(step.samples):
            self.pending.append(step.samples)
        rows = np.concatenate(self.pending) if len(self.pending) != 1 else self.pending[0]
        self.pending = []
        obs = self.device.observe(rows[:, _T], rows[:, _PAO], rows[:, _FLOW], rows[:, _VOL],
                                  int(step.breaths[-1, bl.M_INDEX]), float(rows[-1, _PAO]))
        wob = obs["imposed_wob_mj"]
        if wob == wob:
            self.wob_sum += wob
        truth = self.device.truth
        if truth:
            self.leak_sum += truth["leak_l_min"]
            self.open_sum += truth["mouth_open_fraction"]
            self.n += 1
        return obs

    def keep(self, step: Step) -> None:
        """A step without a completed breath: its samples belong to the next one."""
        if len(step.samples):
            self.pending.append(step.samples.copy())


def run_policy(controller: Any, scenario: Scenario, observation: str = "truth", *,
               seed: int = 0, sensor: SensorConfig | None = None,
               horizon_s: float | None = None, sinks: Sequence[Sink] = (),
               keep_observations: bool = False, infant: str = "",
               decision_every_breaths: int = 1) -> LoopResult:
    """Close ``controller`` around ``scenario`` breath by breath (see the module docstring).

    :param observation: ``truth`` (the model's breath fields) or ``device``.
    :param seed: the infant's seed (device noise and leak episodes).
    :param horizon_s: override the scenario's horizon.
    :param decision_every_breaths: the decision period N of a lockstep trial: the
        controller is called only on breaths with breath_index % N == N - 1.
    """
    every = DECISION_EVERY_BREATHS.check(decision_every_breaths)
    if observation not in OBSERVATION_MODES:
        raise PolicyParameterError(f"observation = {observation!r}: must be one of "
                                   f"{', '.join(OBSERVATION_MODES)}")
    collector = BreathCollector()
    cut = DEVICE_CUT if observation == "device" else BREATHS
    engine = Engine(scenario, [collector, *sinks], cut, horizon_s=horizon_s)
    feed = _DeviceFeed(Device(sensor, seed, SAMPLE_RATE_HZ)) if observation == "device" \
        else None
    controller.reset(Context(observation=observation, cpap_pressure_cmh2o=engine.commands[CPAP],
                             larynx_resistance_cmh2o_s_l=engine.commands[LARYNX],
                             horizon_s=engine.horizon_s, seed=seed,
                             infant=infant or scenario.name))
    result = LoopResult(engine.outcome())
    observations = result.observations

    commands = result.commands

    def decide(step: Step, eng: Engine) -> dict[str, float] | None:
        # once per breath: kept lean (docs/trials.md, "Speed")
        obs: Mapping[str, Any]
        if feed is not None:
            obs = feed.observe(step, eng)
            if keep_observations:
                observations.append(obs)
        else:
            obs = BreathObservation(step.breaths)
            if keep_observations:
                observations.append(obs.to_dict())
        value = controller.decide(obs)
        if value is None:
            return None
        command = as_command(value)
        if command is None:
            return None
        out = command.as_engine()
        for name, v in out.items():
            if name != "stop":
                commands.append((eng.t_s, name, v))
        return out

    if feed is not None:
        device_feed = feed

        class _Keep(NullSink):
            def step(self, step: Step, engine: Engine) -> None:
                if not len(step.breaths):
                    device_feed.keep(step)

        engine.sinks.append(_Keep())
    result.outcome = engine.run(decide if every == 1 else _every(decide, every, feed))
    result.breaths = collector.metrics
    if feed is not None and feed.n:
        result.device_truth = {"leak_l_min_mean": feed.leak_sum / feed.n,
                               "mouth_open_fraction": feed.open_sum / feed.n}
        result.wob_mj_total = feed.wob_sum
    return result


def _every(decide: Any, every: int, feed: _DeviceFeed | None) -> Any:
    """``decide`` on every ``every``-th breath only (the device still measures each one)."""
    def period(step: Step, eng: Engine) -> dict[str, float] | None:
        if is_decision_breath(int(step.breaths.item(-1, bl.M_INDEX)), every):
            return decide(step, eng)
        if feed is not None:
            feed.observe(step, eng)
        return None
    return period


def ttf_s(result: LoopResult) -> float | None:
    """Time to failure of a loop run (None: censored)."""
    return result.outcome.ttf_s if result.outcome.failed else None


__all__ = ["DEVICE_CUT", "BreathObservation", "LoopResult", "run_policy",
           "truth_observation", "ttf_s"]
