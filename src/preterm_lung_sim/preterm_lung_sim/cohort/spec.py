"""Cohort files: loading and validation (one-line errors naming the input).

A cohort file is a ROS 2 parameter file like every other configuration of the
project::

    /**:
      ros__parameters:
        cohort:
          patients: 512          # sampled patients (per arm)
          seed: 1
          sampler: sobol         # sobol | lhs (scipy.stats.qmc) | saltelli (SALib)
          max_hours: 4.0         # horizon: no failure by then = censored
          batch_size: 0          # patients per Dask task; 0 = automatic
        arms:                    # base scenarios; every sampled patient runs in each
          no_cpap:
            scenario: s3         # Table 5 row (preset, CPAP rule, permanent closure)
            variant: constant    # constant | variable | variable_apnea
          cpap_095:
            preset: high_cw      # or a Table 3 preset plus overrides
            interventions:
              cpap_trigger_f_rec: 0.95
        distributions:           # per parameter, in its own units, always bounded
          chest_wall.d_w_cmh2o: {type: triangular, low: 0.36, mode: 0.48, high: 0.6}
          breathing.a_mus_cmh2o: {type: normal, mean: 1.85, sd: 0.1, low: 1.6, high: 2.1}

Everything is checked at load: unknown keys, parameter names and bounds
against :data:`preterm_lung_sim.model.params.RANGES`, and each arm's base
parameters. A combination that only fails once sampled (for example
``volumes.rv_ml`` >= ``volumes.tlc_ml``) is not an error of the file: that
patient becomes a row with status ``invalid``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from preterm_lung_sim.interface.scenario import Event, load_scenario
from preterm_lung_sim.model.params import (
    ParameterError,
    PatientParams,
    check_value,
    describe_range,
    flatten,
    params_from_mapping,
    read_yaml,
    ros_parameters,
    to_flat_dict,
)
from preterm_lung_sim.model.scenarios import (
    TABLE5,
    VARIANTS,
    preset_params,
    scenario_params,
    variant_overrides,
)

from .distributions import Distribution

SAMPLERS = ("sobol", "lhs", "saltelli")
COHORT_KEYS = ("name", "patients", "seed", "sampler", "max_hours", "batch_size")
ARM_KEYS = ("scenario", "preset", "variant", "max_hours")
MAX_PATIENTS = 100_000_000
MAX_HOURS = 1000.0


def _int(where: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ParameterError(f"{where} = {value!r}: must be an integer in [{lo}, {hi}]")
    return int(value)


def _hours(where: str, value: Any) -> float:
    if (isinstance(value, bool) or not isinstance(value, (int, float))
            or not math.isfinite(value) or not 0 < value <= MAX_HOURS):
        raise ParameterError(f"{where} = {value!r}: must be a number of hours in "
                             f"(0, {MAX_HOURS:g}]")
    return float(value)


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Flat (dotted) union of two nested/dotted override mappings, ``b`` wins."""
    return {**flatten(a), **flatten(b)}


@dataclass(frozen=True)
class Arm:
    """One base scenario of the cohort (a Table 5 row or a preset, plus overrides)."""

    name: str
    scenario: str | None
    preset: str | None
    variant: str | None
    overrides: dict[str, Any]
    max_hours: float
    base: PatientParams = field(compare=False, repr=False)
    #: the base scenario's timeline (scenario files), applied to every patient of the arm
    events: tuple[Event, ...] = field(default=(), compare=False, repr=False)

    def describe(self) -> str:
        if self.scenario in TABLE5:
            what = f"Table 5 {self.scenario} ({TABLE5[self.scenario].describe()})"
        else:
            what = f"scenario {self.scenario}" if self.scenario else f"preset {self.preset}"
        if self.events:
            what += f", {len(self.events)} events"
        if self.variant:
            what += f", {self.variant} f"
        if self.overrides:
            what += ", " + ", ".join(f"{k} = {v}" for k, v in flatten(self.overrides).items())
        return what

    def params(self, sampled: dict[str, float]) -> PatientParams:
        """The arm's parameters with the sampled values on top (ParameterError if invalid)."""
        return params_from_mapping(sampled, self.base) if sampled else self.base

    def as_dict(self) -> dict[str, Any]:
        return {"name": self.name, "scenario": self.scenario, "preset": self.preset,
                "variant": self.variant, "overrides": flatten(self.overrides),
                "events": [e.to_mapping() for e in self.events],
                "max_hours": self.max_hours}


def _arm(name: str, body: Any, default_hours: float, where: str) -> Arm:
    if not isinstance(body, dict):
        raise ParameterError(f"{where}: expected a mapping (scenario or preset, overrides)")
    body = dict(body)
    scenario = body.pop("scenario", None)
    preset = body.pop("preset", None)
    variant = body.pop("variant", None)
    hours_given = body.pop("max_hours", None)
    if (scenario is None) == (preset is None):
        raise ParameterError(f"{where}: give exactly one of 'scenario' (s1..s14 or a "
                             "scenario file) or 'preset'")
    if variant is not None and variant not in VARIANTS:
        raise ParameterError(f"{where}.variant = {variant!r}: must be one of "
                             f"{', '.join(VARIANTS)}")
    overrides = body
    events: tuple[Event, ...] = ()
    hours = _hours(f"{where}.max_hours", default_hours if hours_given is None else hours_given)
    for name_ in flatten(overrides):
        if name_ in ("cohort", "arms", "distributions"):
            raise ParameterError(f"{where}: unexpected key '{name_}'")
    try:
        if scenario is not None:
            key = str(scenario).lower()
            key = f"s{key}" if key.isdigit() else key
            if key in TABLE5:
                scenario = key
                base = scenario_params(TABLE5[key], variant or "constant", overrides or None)
            else:  # a scenario file: its parameters, events and horizon (one infant)
                try:
                    resolved = load_scenario(str(scenario), flatten(overrides), variant=variant)
                except ParameterError as exc:
                    raise ParameterError(f"scenario = {scenario!r}: {exc}") from None
                scenario, base, events = str(scenario), resolved.params, resolved.events
                if hours_given is None and resolved.horizon_s:
                    hours = resolved.horizon_s / 3600.0
        else:
            if not isinstance(preset, str) or not preset or "/" in preset:
                raise ParameterError(f"preset = {preset!r}: must be a config name "
                                     "(high_cw, low_cw, high_cw_braking, low_cw_braking)")
            try:
                start = preset_params(preset)
            except ParameterError:
                raise ParameterError(f"preset = {preset!r}: no config/{preset}.yaml "
                                     "(high_cw, low_cw, high_cw_braking, low_cw_braking)"
                                     ) from None
            mapping = _merge(variant_overrides(variant) if variant else {}, overrides)
            base = params_from_mapping(mapping, start)
    except ParameterError as exc:
        raise ParameterError(f"{where}: {exc}") from None
    return Arm(name=name, scenario=scenario, preset=preset, variant=variant,
               overrides=overrides, max_hours=hours, base=base, events=events)


def _distributions(body: Any, where: str) -> dict[str, Distribution]:
    if not isinstance(body, dict) or not body:
        raise ParameterError(f"{where}: expected a mapping of parameter name -> distribution")
    entries: dict[str, Any] = {}

    def walk(mapping: dict[str, Any], prefix: str) -> None:
        for key, value in mapping.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict) and "type" not in value:
                walk(value, name + ".")
            else:
                entries[name] = value

    walk(body, "")
    defaults = to_flat_dict(PatientParams())
    out: dict[str, Distribution] = {}
    for name, spec in entries.items():
        here = f"{where}.{name}"
        if name not in defaults:
            raise ParameterError(f"{here}: unknown parameter '{name}'")
        default = defaults[name]
        if isinstance(default, (bool, str, int)):
            raise ParameterError(f"{here}: '{name}' is not a real-valued parameter and "
                                 "cannot be sampled")
        dist = Distribution.from_mapping(here, spec)
        if not dist.relative:
            for key in ("low", "high"):
                try:
                    check_value(name, getattr(dist, key))
                except ParameterError as exc:
                    raise ParameterError(f"{here}.{key}: {exc}") from None
        out[name] = dist
    return out


def _check_relative(dists: dict[str, Distribution], arms: tuple[Arm, ...], where: str) -> None:
    """Relative bounds times each arm's base value must be allowed values."""
    for name, dist in dists.items():
        if not dist.relative:
            continue
        for arm in arms:
            base = float(to_flat_dict(arm.base)[name])
            if base == 0.0:
                raise ParameterError(f"{where}.{name}: relative to arm '{arm.name}' whose "
                                     f"value is 0 (give absolute bounds)")
            for key in ("low", "high"):
                value = base * getattr(dist, key)
                try:
                    check_value(name, value)
                except ParameterError:
                    raise ParameterError(
                        f"{where}.{name}.{key}: x{getattr(dist, key):g} of arm '{arm.name}' "
                        f"value {base:g} = {value:g} is outside the allowed range "
                        f"{describe_range(name)}") from None


@dataclass(frozen=True)
class CohortSpec:
    """A validated cohort file."""

    name: str
    source: str
    patients: int  # samples per arm actually run (saltelli: N (D + 2))
    requested_patients: int
    seed: int
    sampler: str
    max_hours: float
    batch_size: int
    arms: tuple[Arm, ...]
    distributions: dict[str, Distribution]

    @property
    def parameter_names(self) -> list[str]:
        return list(self.distributions)

    def arm_values(self, arm_index: int, unit_values: np.ndarray) -> np.ndarray:
        """Sampled values (patients, D) in the arm's units: relative ones times its base."""
        arm = self.arms[arm_index]
        base = to_flat_dict(arm.base)
        scale = np.array([float(base[n]) if d.relative else 1.0
                          for n, d in self.distributions.items()])
        return np.asarray(unit_values, dtype=float) * scale

    @property
    def n_rows(self) -> int:
        """Rows of the result table: every sampled patient in every arm."""
        return self.patients * len(self.arms)

    @property
    def saltelli_base_samples(self) -> int:
        """N of the Saltelli design (0 for other samplers)."""
        d = len(self.distributions)
        return self.patients // (d + 2) if self.sampler == "saltelli" else 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "patients": self.patients,
            "requested_patients": self.requested_patients, "seed": self.seed,
            "sampler": self.sampler, "max_hours": self.max_hours,
            "arms": [a.as_dict() for a in self.arms],
            "distributions": {k: d.as_dict() for k, d in self.distributions.items()},
        }

    def fingerprint(self) -> str:
        """Hash of everything that determines the rows (not batch size or source path).

        Includes every arm's full base parameters, so a rerun after the model's
        defaults or a preset changed does not mix old and new rows in one table.
        """
        body = {**self.as_dict(),
                "bases": [to_flat_dict(a.base) for a in self.arms]}
        text = json.dumps(body, sort_keys=True, allow_nan=False, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def spec_from_mapping(mapping: dict[str, Any], source: str = "cohort",
                      default_name: str = "cohort") -> CohortSpec:
    """Validate the ``ros__parameters`` mapping of a cohort file."""
    unknown = sorted(set(mapping) - {"cohort", "arms", "distributions"})
    if unknown:
        raise ParameterError(f"{source}: unknown top-level key '{unknown[0]}' "
                             "(expected cohort, arms, distributions)")
    head = mapping.get("cohort")
    if not isinstance(head, dict):
        raise ParameterError(f"{source}: missing 'cohort:' mapping (patients, seed, sampler, "
                             "max_hours)")
    bad = sorted(set(head) - set(COHORT_KEYS))
    if bad:
        raise ParameterError(f"{source}: unknown key 'cohort.{bad[0]}' (allowed: "
                             f"{', '.join(COHORT_KEYS)})")
    for key in ("patients", "seed", "sampler", "max_hours"):
        if key not in head:
            raise ParameterError(f"{source}: missing 'cohort.{key}'")
    name = head.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise ParameterError(f"{source}: cohort.name = {name!r}: must be a non-empty string")
    patients = _int(f"{source}: cohort.patients", head["patients"], 1, MAX_PATIENTS)
    seed = _int(f"{source}: cohort.seed", head["seed"], 0, 2**63 - 1)
    sampler = head["sampler"]
    if sampler not in SAMPLERS:
        raise ParameterError(f"{source}: cohort.sampler = {sampler!r}: must be one of "
                             f"{', '.join(SAMPLERS)}")
    max_hours = _hours(f"{source}: cohort.max_hours", head["max_hours"])
    batch_size = _int(f"{source}: cohort.batch_size", head.get("batch_size", 0), 0, 100_000)
    arms_body = mapping.get("arms")
    if not isinstance(arms_body, dict) or not arms_body:
        raise ParameterError(f"{source}: missing 'arms:' mapping (name -> scenario or preset)")
    arms = tuple(_arm(str(n), b, max_hours, f"{source}: arms.{n}")
                 for n, b in arms_body.items())
    dists = _distributions(mapping.get("distributions"), f"{source}: distributions")
    _check_relative(dists, arms, f"{source}: distributions")
    run_patients = patients
    if sampler == "saltelli":
        width = len(dists) + 2
        if patients < width:
            raise ParameterError(
                f"{source}: cohort.patients = {patients}: a saltelli design of {len(dists)} "
                f"parameters needs at least {width} patients (N (D + 2), N >= 1)")
        run_patients = (patients // width) * width
    return CohortSpec(name=name, source=source, patients=run_patients,
                      requested_patients=patients, seed=seed, sampler=sampler,
                      max_hours=max_hours, batch_size=batch_size, arms=arms,
                      distributions=dists)


def load_cohort(path: str | Path) -> CohortSpec:
    """Read and validate a cohort file (ParameterError with one line on any problem)."""
    mapping = ros_parameters(read_yaml(path), source=str(path))
    return spec_from_mapping(mapping, source=str(path), default_name=Path(path).stem)
