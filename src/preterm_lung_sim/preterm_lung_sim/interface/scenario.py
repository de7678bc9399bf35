"""One resolver for presets, Table 5 rows and scenario files (node and CLI alike).

A *scenario* is what a patient is: its parameters, an optional horizon and
an optional timeline of events.  It is named by

* ``""`` -- the default parameters;
* a Table 3 preset, ``high_cw`` (``config/high_cw.yaml``);
* a Table 5 row, ``s11`` / ``11`` (its preset, CPAP rule and closure),
  with a breathing ``variant`` (constant, variable, variable_apnea);
* the path of a YAML file, either a ROS 2 parameter file
  (``/**: ros__parameters: {...}``, e.g. a ``ros2 param dump``) or a plain
  mapping.  Both may hold::

      preset: high_cw            # base: a preset ...
      scenario: s11              # ... or another scenario (row, preset, file)
      table5: s11                # ... or a Table 5 row
      variant: constant
      parameters: {breathing.a_mus_cmh2o: 1.7}   # model overrides (nested or dotted)
      chest_wall.d_w_cmh2o: 4.0  # model overrides may also stand at the top level
      horizon_h: 2.0
      events:                    # plain mappings only (not expressible as ROS parameters)
        - {at_s: 600, apnea_s: 20}
        - {at_s: 1200, set: {breathing.a_mus_cmh2o: 1.5}}
        - {at_s: 1800, larynx_resistance_cmh2o_s_l: 200}
        - {at_s: 2400, cpap_pressure_cmh2o: 5}

  Node parameters (``real_time_factor``, ``breath_sync``, ...) and rclpy's own
  (``use_sim_time``, ...) in such a file are returned in
  :attr:`Scenario.node_parameters` and never reach the model, so a parameter
  dump of a running patient is a valid scenario for the CLI.

Events take effect exactly at ``at_s`` (simulated seconds since the start):
the one loop (:class:`preterm_lung_sim.runner.engine.Engine`, under the node,
``simulate``, cohorts, trials and fits alike) stops integrating there, applies
it, and goes on.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from preterm_lung_sim.model import scenarios as table5
from preterm_lung_sim.model.params import (
    ParameterError,
    PatientParams,
    check_value,
    flatten,
    params_from_mapping,
    read_yaml,
)
from preterm_lung_sim.model.patient import check_command
from preterm_lung_sim.model.ranges import APNEA_DURATION, Range

from .contract import PATIENT_PARAM_BY_NAME, is_standard

EVENT_KINDS = ("apnea_s", "set", "larynx_resistance_cmh2o_s_l", "cpap_pressure_cmh2o")
DEFAULT_HORIZON_H = 60.0
#: Longest horizon a scenario, a suite or a cohort arm may ask for (simulated hours).
MAX_HORIZON_H = 1000.0
#: A scenario's ``horizon_h`` (0: none, as the node parameter).
HORIZON = Range(0.0, MAX_HORIZON_H, unit="h")
#: An event's ``at_s``: within the longest horizon.
EVENT_TIME = Range(0.0, MAX_HORIZON_H * 3600.0, unit="s")
_BASE_KEYS = ("preset", "scenario", "table5")
_SPECIAL = frozenset({*_BASE_KEYS, "variant", "parameters", "horizon_h", "events", "name",
                      "description"})


@dataclass(frozen=True)
class Event:
    """Something that happens to the patient at simulated time ``at_s``."""

    at_s: float
    kind: str  # one of EVENT_KINDS
    value: Any  # seconds, {name: value}, or a command value

    def to_mapping(self) -> dict[str, Any]:
        """The event as a scenario file writes it (``{at_s: 120, apnea_s: 20}``)."""
        value = dict(self.value) if self.kind == "set" else self.value
        return {"at_s": self.at_s, self.kind: value}

    def describe(self) -> str:
        if self.kind == "apnea_s":
            what = f"apnea of {self.value:g} s"
        elif self.kind == "set":
            what = ", ".join(f"{k} = {v}" for k, v in dict(self.value).items())
        elif self.kind == "larynx_resistance_cmh2o_s_l":
            what = f"larynx resistance {self.value:g} cmH2O s/L"
        else:
            what = f"CPAP {self.value:g} cmH2O"
        return f"t = {self.at_s:g} s: {what}"


@dataclass(frozen=True)
class Scenario:
    """A resolved scenario."""

    name: str
    params: PatientParams
    horizon_s: float | None = None
    events: tuple[Event, ...] = ()
    table5_row: str | None = None
    variant: str = "constant"
    node_parameters: dict[str, Any] = field(default_factory=dict)
    description: str = ""


def parse_events(raw: Any, source: str) -> tuple[Event, ...]:
    """Validate an ``events`` list; errors name the entry."""
    if raw is None:
        return ()
    if not isinstance(raw, list):
        raise ParameterError(f"{source}: 'events' must be a list of mappings")
    events = []
    for i, entry in enumerate(raw):
        where = f"{source}: events[{i}]"
        if not isinstance(entry, dict) or "at_s" not in entry:
            raise ParameterError(f"{where}: expected a mapping with 'at_s' and one of "
                                 f"{', '.join(EVENT_KINDS)}")
        kinds = [k for k in entry if k != "at_s"]
        if len(kinds) != 1 or kinds[0] not in EVENT_KINDS:
            raise ParameterError(f"{where}: expected exactly one of {', '.join(EVENT_KINDS)} "
                                 f"besides 'at_s' (got {', '.join(map(str, kinds)) or 'none'})")
        kind = kinds[0]
        at_s = EVENT_TIME.check(f"{where}.at_s", entry["at_s"])
        value = entry[kind]
        if kind == "apnea_s":
            value = APNEA_DURATION.check(f"{where}.apnea_s", value)
        elif kind == "set":
            if not isinstance(value, dict) or not value:
                raise ParameterError(f"{where}.set: expected a mapping of model parameters")
            try:
                value = {k: check_value(k, v) for k, v in flatten(value).items()}
            except ParameterError as exc:
                raise ParameterError(f"{where}.set: {exc}") from None
        else:
            command = "larynx_resistance" if kind.startswith("larynx") else "cpap_pressure"
            try:
                value = check_command(command, value)
            except ParameterError as exc:
                raise ParameterError(f"{where}: {exc}") from None
        events.append(Event(at_s, kind, value))
    return tuple(sorted(events, key=lambda e: e.at_s))


def _document_mapping(document: Any, source: str) -> dict[str, Any]:
    """The parameter mapping of a ROS 2 parameter file or a plain scenario mapping."""
    if document is None or document == {}:
        raise ParameterError(f"{source}: the file holds no parameters (empty)")
    if not isinstance(document, dict):
        raise ParameterError(f"{source}: expected a mapping (a scenario or a ROS 2 parameter "
                             "file '/**: ros__parameters:')")
    bodies = [v for v in document.values() if isinstance(v, dict) and "ros__parameters" in v]
    node_keys = [str(k) for k in document if str(k).startswith("/") or "*" in str(k)]
    if not bodies and node_keys:  # a ROS 2 parameter file that gives nothing
        raise ParameterError(f"{source}: entry '{node_keys[0]}' has no 'ros__parameters' "
                             "mapping: the file holds no parameters")
    if not bodies:
        return dict(document)
    merged: dict[str, Any] = {}
    for node_name, body in document.items():
        params = body.get("ros__parameters") if isinstance(body, dict) else None
        if params is None:
            continue
        if not isinstance(params, dict):
            raise ParameterError(f"{source}: 'ros__parameters' of '{node_name}' must be a mapping")
        merged.update(params)
    return merged


def load_scenario(spec: str | Mapping[str, Any] | None = None,
                  overrides: Mapping[str, Any] | None = None, *,
                  variant: str | None = None, _depth: int = 0) -> Scenario:
    """Resolve a scenario name, path or mapping; ``overrides`` (model) go on top."""
    if _depth > 8:
        raise ParameterError("scenario files refer to each other in a loop")
    if spec is None or spec == "":
        base = Scenario("default", PatientParams())
        return _with_overrides(base, dict(overrides or {}), "parameters")
    if isinstance(spec, Mapping):
        return _from_mapping(dict(spec), "scenario", overrides, variant, _depth)
    name = str(spec)
    key = name.lower()
    row = f"s{key}" if key.isdigit() else key
    if row in table5.TABLE5:
        v = variant or "constant"
        params = table5.scenario_params(table5.TABLE5[row], v)
        scen = Scenario(row, params, table5_row=row, variant=v,
                        description=table5.TABLE5[row].describe())
        return _with_overrides(scen, dict(overrides or {}), name)
    path = Path(name)
    if path.is_dir():
        raise ParameterError(f"scenario '{name}' is a directory: give a Table 5 row (s1..s14), "
                             "a preset or a scenario YAML file")
    if path.suffix.lower() in (".yaml", ".yml") or path.is_file():
        mapping = _document_mapping(read_yaml(path), name)
        return _from_mapping(mapping, name, overrides, variant, _depth, stem=path.stem)
    try:
        presets = sorted(p.stem for p in table5.config_dir().glob("*.yaml"))
    except ParameterError:
        presets = []
    if key in presets:
        scen = Scenario(key, table5.preset_params(key), description=f"preset {key}")
        return _with_overrides(scen, dict(overrides or {}), name)
    raise ParameterError(f"unknown scenario '{name}': use a Table 5 row (s1..s14), a preset "
                         f"({', '.join(presets)}) or the path of a scenario YAML")


def _from_mapping(mapping: dict[str, Any], source: str, overrides: Mapping[str, Any] | None,
                  variant: str | None, depth: int, stem: str = "scenario") -> Scenario:
    flat_top = {k: v for k, v in mapping.items() if k in _SPECIAL}
    rest = flatten({k: v for k, v in mapping.items() if k not in _SPECIAL})
    bases = [k for k in _BASE_KEYS if flat_top.get(k) not in (None, "")]
    if len(bases) > 1:
        raise ParameterError(f"{source}: give only one of {', '.join(bases)}")
    v = flat_top.get("variant", variant)
    if v is not None and v not in table5.VARIANTS:
        raise ParameterError(f"{source}: variant = {v!r}: must be one of "
                             f"{', '.join(table5.VARIANTS)}")
    base = load_scenario(str(flat_top[bases[0]]), variant=v, _depth=depth + 1) if bases \
        else Scenario(stem, PatientParams())
    if v is not None and base.table5_row is None:
        base = Scenario(base.name, params_from_mapping(table5.variant_overrides(v), base.params),
                        base.horizon_s, base.events, None, v, base.node_parameters,
                        base.description)
    node: dict[str, Any] = dict(base.node_parameters)
    model: dict[str, Any] = {}
    for name, value in rest.items():
        if is_standard(name):
            continue
        if name in PATIENT_PARAM_BY_NAME:
            node[name] = value
        else:
            model[name] = value
    params_block = flat_top.get("parameters")
    if params_block is not None:
        if not isinstance(params_block, dict):
            raise ParameterError(f"{source}: 'parameters' must be a mapping")
        model.update(flatten(params_block))
    model.update(dict(overrides or {}))
    horizon_s = base.horizon_s
    if flat_top.get("horizon_h") is not None:  # 0 = none (as the node parameter)
        horizon_h = HORIZON.check(f"{source}: horizon_h", flat_top["horizon_h"])
        horizon_s = horizon_h * 3600.0 if horizon_h > 0.0 else horizon_s
    events = base.events + parse_events(flat_top.get("events"), source)
    name = str(flat_top.get("name") or (stem if stem != "scenario" else base.name))
    scen = Scenario(name, base.params, horizon_s, tuple(sorted(events, key=lambda e: e.at_s)),
                    base.table5_row, v or base.variant, node,
                    str(flat_top.get("description") or base.description))
    return _with_overrides(scen, model, source)


def _with_overrides(scen: Scenario, model: dict[str, Any], source: str) -> Scenario:
    if not model:
        return scen
    try:
        params = params_from_mapping(model, scen.params)
    except ParameterError as exc:
        raise ParameterError(f"{source}: {exc}") from None
    return Scenario(scen.name, params, scen.horizon_s, scen.events, scen.table5_row,
                    scen.variant, scen.node_parameters, scen.description)
