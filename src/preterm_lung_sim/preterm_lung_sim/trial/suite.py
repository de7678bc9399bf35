"""Scenario suites for controller trials: loading and validation (no ROS).

A suite is a YAML file (built-in: ``config/suites/<name>.yaml``, e.g.
``smoke``, ``table5``) of this form::

    name: my_suite
    description: free text
    scenarios:
      - name: high_cw_fatigue          # [A-Za-z0-9_-]+, unique in the suite
        preset: high_cw                # a Table 3 preset (config/<preset>.yaml), or
        # table5: s11                  # a Table 5 row (preset + permanent closure)
        variant: constant              # constant | variable | variable_apnea
        parameters:                    # model overrides, nested or dotted group.field
          breathing.a_mus_cmh2o: 1.8
        horizon_h: 2.0                 # run to failure or this simulated time
        trigger_frec: 0.9              # F_rec,EI level for the reaction-time score
        controller_parameters:         # appended as -p name:=value to every controller
          trigger_frec: 0.95
        events:                        # at simulated times (s since start)
          - {at_s: 600.0, apnea_s: 20.0}
          - {at_s: 1200.0, set: {breathing.a_mus_cmh2o: 1.5}}
          - {at_s: 1800.0, larynx_resistance_cmh2o_s_l: 200.0}

The controller under test replaces the paper's fixed CPAP rule: a scenario's
patient always runs with ``interventions.cpap_trigger_f_rec = 0`` (the
``table5`` row's trigger becomes the default ``trigger_frec`` and the
``controller_parameters.trigger_frec`` passed to the controllers).

Every problem is reported at load as one line naming the suite, the entry
and the key (:class:`SuiteError`).
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from preterm_lung_sim.interface.scenario import MAX_HORIZON_H, Event, load_scenario, parse_events
from preterm_lung_sim.model.params import (
    ParameterError,
    PatientParams,
    check_value,
    flatten,
)
from preterm_lung_sim.model.ranges import Range
from preterm_lung_sim.model.scenarios import TABLE5, VARIANTS, config_dir

SCENARIO_KEYS = frozenset({"name", "preset", "table5", "variant", "parameters", "horizon_h",
                           "events", "controller_parameters", "trigger_frec", "description"})
SUITE_KEYS = frozenset({"name", "description", "scenarios"})
EVENT_ACTIONS = ("apnea_s", "set", "larynx_resistance_cmh2o_s_l")
NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
NO_TRIGGER = {"interventions.cpap_trigger_f_rec": 0.0}
#: A suite scenario's horizon: required, more than 0 (a scenario file's 0 means "none").
SUITE_HORIZON = Range(0.0, MAX_HORIZON_H, low_open=True, unit="h")
#: The F_rec,EI level a reference threshold controller reacts to (0 would never fire).
TRIGGER = Range(0.0, 1.0, low_open=True)


class SuiteError(ValueError):
    """A suite that cannot be loaded (one line: suite, entry, key, allowed values)."""


@dataclass(frozen=True)
class TrialScenario:
    """One validated scenario of a suite."""

    name: str
    preset: str | None
    table5: str | None
    variant: str
    parameters: dict[str, Any]  # dotted overrides (as given)
    horizon_s: float
    events: tuple[Event, ...]
    controller_parameters: dict[str, Any]
    trigger_frec: float
    description: str = ""

    def patient_params(self) -> PatientParams:
        """Full model parameters (the CPAP trigger of the core is always off)."""
        return self.resolved().params

    def resolved(self) -> Any:
        """The scenario through the patient node's own resolver
        (:func:`preterm_lung_sim.interface.scenario.load_scenario`)."""
        return load_scenario(self.scenario_mapping())

    def scenario_mapping(self) -> dict[str, Any]:
        """The scenario as the patient node's ``scenario`` YAML (issue 7 form)."""
        out: dict[str, Any] = {"name": self.name}
        if self.table5 is not None:
            out["table5"] = self.table5
        else:
            out["preset"] = self.preset
        out["variant"] = self.variant
        out["parameters"] = {**self.parameters, **NO_TRIGGER}
        out["horizon_h"] = self.horizon_s / 3600.0
        out["events"] = [e.to_mapping() for e in self.events]
        return out

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "preset": self.preset, "table5": self.table5,
                "variant": self.variant, "parameters": self.parameters,
                "horizon_h": self.horizon_s / 3600.0,
                "events": [e.to_mapping() for e in self.events],
                "controller_parameters": self.controller_parameters,
                "trigger_frec": self.trigger_frec, "description": self.description}


@dataclass(frozen=True)
class Suite:
    """A named list of scenarios."""

    name: str
    description: str
    scenarios: tuple[TrialScenario, ...]
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def select(self, names: list[str] | None) -> Suite:
        """Only the named scenarios (in suite order); SuiteError on an unknown name."""
        if not names:
            return self
        known = {s.name for s in self.scenarios}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise SuiteError(f"suite '{self.name}': unknown scenario(s) {', '.join(unknown)} "
                             f"(has: {', '.join(s.name for s in self.scenarios)})")
        return Suite(self.name, self.description,
                     tuple(s for s in self.scenarios if s.name in names), self.source)

    def capped(self, max_horizon_h: float | None) -> Suite:
        """Every horizon limited to ``max_horizon_h`` (quick runs)."""
        if max_horizon_h is None:
            return self
        cap = max_horizon_h * 3600.0

        return Suite(self.name, self.description,
                     tuple(replace(s, horizon_s=min(s.horizon_s, cap)) for s in self.scenarios),
                     self.source)

    def digest(self) -> str:
        """A stable text of the whole suite (part of the scorecard)."""
        return json.dumps([s.to_dict() for s in self.scenarios], sort_keys=True)


def builtin_suites() -> dict[str, Path]:
    """Built-in suite name -> file (config/suites/*.yaml)."""
    try:
        folder = config_dir() / "suites"
    except ParameterError:
        return {}
    return {p.stem: p for p in sorted(folder.glob("*.yaml"))}


def load_suite(spec: str) -> Suite:
    """A built-in suite name (``smoke``, ``table5``) or the path of a suite YAML."""
    builtins = builtin_suites()
    if spec in builtins:
        path = builtins[spec]
    else:
        path = Path(spec)
        if not path.is_file():
            raise SuiteError(f"unknown suite '{spec}': use one of {', '.join(builtins)} "
                             "or the path of a suite YAML")
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise SuiteError(f"suite '{path}': cannot read: {first}") from None
    return parse_suite(document, str(path), default_name=path.stem)


def parse_suite(document: Any, source: str, default_name: str = "suite") -> Suite:
    """Validate a suite document (mapping with ``scenarios`` or a bare list)."""
    if isinstance(document, list):
        document = {"scenarios": document}
    if not isinstance(document, Mapping):
        raise SuiteError(f"suite '{source}': expected a mapping with a 'scenarios' list")
    unknown = sorted(set(document) - SUITE_KEYS)
    if unknown:
        raise SuiteError(f"suite '{source}': unknown key(s) {', '.join(map(str, unknown))} "
                         f"(allowed: {', '.join(sorted(SUITE_KEYS))})")
    entries = document.get("scenarios")
    if not isinstance(entries, list) or not entries:
        raise SuiteError(f"suite '{source}': 'scenarios' must be a non-empty list")
    scenarios: list[TrialScenario] = []
    seen: set[str] = set()
    for i, entry in enumerate(entries, 1):
        scenario = parse_scenario(entry, f"suite '{source}': scenario {i}")
        if scenario.name in seen:
            raise SuiteError(f"suite '{source}': scenario {i}: duplicate name "
                             f"'{scenario.name}'")
        seen.add(scenario.name)
        scenarios.append(scenario)
    name = document.get("name", default_name)
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise SuiteError(f"suite '{source}': name = {name!r} must match [A-Za-z0-9_-]+")
    return Suite(name, str(document.get("description", "")), tuple(scenarios), source)


def _number(where: str, key: str, value: Any, allowed: Range) -> float:
    try:
        return float(allowed.check(f"{where}: {key}", value))
    except ParameterError as exc:
        raise SuiteError(str(exc)) from None


def _overrides(where: str, key: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise SuiteError(f"{where}: {key} must be a mapping of group.field: value")
    flat = flatten(dict(value))
    for name, v in flat.items():
        try:
            check_value(name, v)
        except ParameterError as exc:
            raise SuiteError(f"{where}: {key}: {exc}") from None
    return flat


def parse_event(entry: Any, where: str) -> Event:
    """One timeline event, checked as a scenario file's (one rule for every path).

    CPAP events are refused: in a trial the controller under test sets CPAP.
    """
    try:
        (event,) = parse_events([entry], where)
    except ParameterError as exc:
        raise SuiteError(str(exc).replace(": events[0]", "", 1)) from None
    if event.kind not in EVENT_ACTIONS:
        raise SuiteError(f"{where}: a {event.kind} event is not allowed in a trial suite (the "
                         f"controller under test sets CPAP); allowed: "
                         f"{', '.join(EVENT_ACTIONS)}")
    return event


def parse_scenario(entry: Any, where: str) -> TrialScenario:
    """Validate one scenario entry (see the module docstring)."""
    if not isinstance(entry, Mapping):
        raise SuiteError(f"{where}: expected a mapping")
    name = entry.get("name")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise SuiteError(f"{where}: name = {name!r} must match [A-Za-z0-9_-]{{1,64}}")
    where = f"{where} ('{name}')"
    unknown = sorted(set(entry) - SCENARIO_KEYS)
    if unknown:
        raise SuiteError(f"{where}: unknown key(s) {', '.join(map(str, unknown))} "
                         f"(allowed: {', '.join(sorted(SCENARIO_KEYS))})")
    preset, table5 = entry.get("preset"), entry.get("table5")
    if (preset is None) == (table5 is None):
        raise SuiteError(f"{where}: give exactly one of preset or table5")
    default_trigger = 0.9
    if table5 is not None:
        key = str(table5).lower()
        if key not in TABLE5:
            raise SuiteError(f"{where}: table5 = {table5!r} must be one of s1..s14")
        table5 = key
        default_trigger = TABLE5[key].cpap_trigger_f_rec or 0.9
    else:
        presets = sorted(p.stem for p in config_dir().glob("*.yaml"))
        if preset not in presets:
            raise SuiteError(f"{where}: preset = {preset!r} must be one of {', '.join(presets)}")
    variant = entry.get("variant", "constant")
    if variant not in VARIANTS:
        raise SuiteError(f"{where}: variant = {variant!r} must be one of {', '.join(VARIANTS)}")
    parameters = _overrides(where, "parameters", entry.get("parameters"))
    if "horizon_h" not in entry:
        raise SuiteError(f"{where}: horizon_h is required (simulated hours, (0, "
                         f"{MAX_HORIZON_H:g}])")
    horizon_s = _number(where, "horizon_h", entry["horizon_h"], SUITE_HORIZON) * 3600.0
    events_in = entry.get("events") or []
    if not isinstance(events_in, list):
        raise SuiteError(f"{where}: events must be a list")
    events = tuple(sorted((parse_event(e, f"{where}: event {j}")
                           for j, e in enumerate(events_in, 1)), key=lambda e: e.at_s))
    ctrl = entry.get("controller_parameters") or {}
    if not isinstance(ctrl, Mapping) or not all(
            isinstance(k, str) and re.match(r"^[A-Za-z_][A-Za-z0-9_.]*$", k)
            and isinstance(v, (bool, int, float, str)) for k, v in ctrl.items()):
        raise SuiteError(f"{where}: controller_parameters must map parameter names to "
                         "scalar values")
    ctrl = dict(ctrl)
    if table5 is not None and TABLE5[table5].cpap_trigger_f_rec and "trigger_frec" not in ctrl:
        ctrl["trigger_frec"] = TABLE5[table5].cpap_trigger_f_rec
    trigger = _number(where, "trigger_frec", entry.get("trigger_frec", default_trigger),
                      TRIGGER)
    scenario = TrialScenario(name, preset, table5, variant, parameters, horizon_s, events,
                             ctrl, trigger, str(entry.get("description", "")))
    try:
        scenario.patient_params()
    except ParameterError as exc:
        raise SuiteError(f"{where}: {exc}") from None
    return scenario
