"""The controller protocol: what any CPAP controller is, without ROS.

A controller is any object with two methods::

    class MyController:
        PARAMETERS = {"gain": (1.0, 0.0, 10.0, False)}  # optional: (default, lo, hi, open lo)
        OBSERVATIONS = ("device",)                        # optional: the modes it can read

        def reset(self, context: Context) -> None:
            ...                                           # a new infant: forget the last one

        def decide(self, observation: Mapping[str, Any]) -> Command | float | None:
            ...                                           # one completed breath

``reset`` is called once per infant before its first breath, with a
:class:`Context` (what the bed knows: the observation mode, the settings in
force, the horizon, the infant's seed; never model parameters).  ``decide``
is called once per completed breath with that breath's observation (a
mapping of the ``truth`` fields, :data:`preterm_lung_sim.model.breath_loop.METRIC_NAMES`,
or of the ``device`` fields, :data:`preterm_lung_sim.sensors.DEVICE_FIELDS`)
and returns a :class:`Command`, a bare number (CPAP, cmH2O) or ``None`` (no
change).  The mapping is read-only: in process a ``truth`` observation is a
:class:`~preterm_lung_sim.control.loop.BreathObservation` (fields read from the
breath's metrics row when asked for), over DDS and in ``device`` mode a dict;
``dict(observation)`` is the same dict everywhere.  The command applies from
the end of that breath, in process
(:func:`preterm_lung_sim.control.loop.run_policy`) and over DDS (the
``policy_node``, in lockstep) alike.

Classes are named ``package.module:Class`` (or a reference: ``none``,
``fixed``, ``threshold``, ``pi``) and built by :func:`load_controller` with
validated parameters: every problem is one :class:`PolicyParameterError` line.

Parameter ranges: ``(default, low, high, low_open)`` tuples, checked by
:func:`check_range` with the model's one range type
(:class:`~preterm_lung_sim.model.ranges.Range`); a quantity the contract already
declares takes its spec's range (:func:`parameter`: the threshold policy's
``trigger_frec`` and ``cpap_pressure_cmh2o`` are the cpap_controller node's).
"""

from __future__ import annotations

import importlib
import inspect
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import yaml

from preterm_lung_sim.interface.contract import ParamSpec
from preterm_lung_sim.model.patient import COMMAND_RANGES
from preterm_lung_sim.model.ranges import ParameterError, Range

CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, _ = COMMAND_RANGES["cpap_pressure"]
LARYNX_MIN, LARYNX_MAX, _ = COMMAND_RANGES["larynx_resistance"]
OBSERVATION_MODES = ("truth", "device")


class PolicyParameterError(ValueError):
    """A controller that cannot be loaded or a parameter outside its range (one line)."""


def parameter(spec: ParamSpec, default: float | None = None,
              ) -> tuple[float, float, float, bool]:
    """A ``PARAMETERS`` entry from the contract's spec of the same quantity (one range)."""
    return (spec.default if default is None else default, spec.low, spec.high, spec.low_open)


def check_range(name: str, value: Any, lo: float, hi: float, open_lo: bool = False) -> float:
    """A finite number in [lo, hi] (or (lo, hi]) by the model's one range type
    (:class:`~preterm_lung_sim.model.ranges.Range`); else PolicyParameterError naming it."""
    try:
        return float(Range(lo, hi, low_open=open_lo).check(f"parameter '{name}'", value))
    except ParameterError as exc:
        raise PolicyParameterError(str(exc)) from None


@dataclass(frozen=True)
class Context:
    """What a controller is told about a new infant (what the bed knows)."""

    observation: str = "truth"  # truth | device
    cpap_pressure_cmh2o: float = 0.0  # the CPAP in force at the start
    larynx_resistance_cmh2o_s_l: float = 20.0  # expiratory R_u,m in force at the start
    horizon_s: float = math.inf
    seed: int = 0  # the infant's seed (device noise); the same in every arm
    infant: str = ""  # a label (cohort sample index, scenario name)


@dataclass(frozen=True)
class Command:
    """What a controller asks for after a breath (``None``: leave as is)."""

    cpap_pressure_cmh2o: float | None = None
    larynx_resistance_cmh2o_s_l: float | None = None
    stop: bool = False  # end the run here (in process only)

    def as_engine(self) -> dict[str, float]:
        """The engine's command names (runner.engine.CPAP / LARYNX)."""
        out: dict[str, float] = {}
        if self.cpap_pressure_cmh2o is not None:
            out["cpap_pressure"] = float(self.cpap_pressure_cmh2o)
        if self.larynx_resistance_cmh2o_s_l is not None:
            out["larynx_resistance"] = float(self.larynx_resistance_cmh2o_s_l)
        if self.stop:
            out["stop"] = 1.0
        return out


def as_command(value: Command | float | None) -> Command | None:
    """A controller's return value as a Command (None: no change)."""
    if value is None or isinstance(value, Command):
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"a controller returned {value!r}: expected a Command, a number "
                        "(CPAP, cmH2O) or None")
    return Command(cpap_pressure_cmh2o=float(value))


@runtime_checkable
class Controller(Protocol):
    """Any CPAP controller (see the module docstring)."""

    def reset(self, context: Context) -> None:
        """A new infant."""

    def decide(self, observation: Mapping[str, Any]) -> Command | float | None:
        """One completed breath: the command to apply from its end, or None."""


class Policy:
    """Convenience base class: validated ``PARAMETERS``, ``reset`` re-inits the state."""

    #: parameter name -> (default, low, high, low bound open)
    PARAMETERS: dict[str, tuple[float, float, float, bool]] = {}
    #: observation modes the class can read (a reference without "device" reads truth)
    OBSERVATIONS: tuple[str, ...] = ("truth",)

    def __init__(self, **params: Any) -> None:
        unknown = set(params) - set(self.PARAMETERS)
        if unknown:
            raise PolicyParameterError(
                f"{type(self).__name__}: unknown parameter(s) {', '.join(sorted(unknown))} "
                f"(allowed: {', '.join(self.PARAMETERS) or 'none'})")
        self.params: dict[str, float] = {}
        for name, (default, lo, hi, open_lo) in self.PARAMETERS.items():
            self.params[name] = check_range(name, params.get(name, default), lo, hi, open_lo)
        self.context = Context()
        self.start()

    def start(self) -> None:
        """Override: set the per-infant state (called by __init__ and reset)."""

    def reset(self, context: Context) -> None:
        self.context = context
        self.start()

    def decide(self, observation: Mapping[str, Any]) -> Command | float | None:
        raise NotImplementedError


def parse_params(text: str | Mapping[str, Any] | None) -> dict[str, Any]:
    """``'kp=100,ki=0.1'``, a YAML/JSON mapping text, or a mapping -> a dict of values."""
    if text is None or text == "":
        return {}
    if isinstance(text, Mapping):
        return dict(text)
    stripped = text.strip()
    if stripped.startswith("{"):
        try:
            value = yaml.safe_load(stripped)
        except yaml.YAMLError as exc:
            raise PolicyParameterError(f"policy parameters {text!r}: not a mapping "
                                       f"({str(exc).splitlines()[0]})") from None
        if not isinstance(value, dict):
            raise PolicyParameterError(f"policy parameters {text!r}: not a mapping")
        return {str(k): v for k, v in value.items()}
    out: dict[str, Any] = {}
    for item in filter(None, (p.strip() for p in stripped.split(","))):
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise PolicyParameterError(f"policy parameters {text!r}: expected name=value, "
                                       f"got {item!r}")
        try:
            out[key.strip()] = yaml.safe_load(raw.strip())
        except yaml.YAMLError:
            out[key.strip()] = raw.strip()
    return out


def resolve_class(spec: str) -> type[Any]:
    """``package.module:Class`` or a reference name -> the class (one-line errors)."""
    from .policies import POLICIES

    if spec in POLICIES:
        return POLICIES[spec]
    module_name, colon, attr = spec.partition(":")
    if not colon or not module_name or not attr:
        raise PolicyParameterError(f"policy {spec!r}: expected package.module:Class or one of "
                                   f"{', '.join(POLICIES)}")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise PolicyParameterError(f"policy {spec!r}: cannot import module '{module_name}' "
                                   f"({exc})") from None
    except Exception as exc:  # noqa: BLE001 - a user module that fails at import
        raise PolicyParameterError(f"policy {spec!r}: importing '{module_name}' failed "
                                   f"({type(exc).__name__}: {exc})") from None
    obj: Any = module
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise PolicyParameterError(f"policy {spec!r}: module '{module_name}' has no "
                                       f"'{attr}'")
    if not inspect.isclass(obj):
        raise PolicyParameterError(f"policy {spec!r}: '{attr}' is not a class")
    missing = [m for m in ("reset", "decide") if not callable(getattr(obj, m, None))]
    if missing:
        raise PolicyParameterError(f"policy {spec!r}: class '{attr}' lacks "
                                   f"{' and '.join(missing)}() (see "
                                   "preterm_lung_sim.control.protocol)")
    return obj


def load_controller(spec: str, params: str | Mapping[str, Any] | None = None) -> Any:
    """Build the controller ``spec`` with ``params`` (validated; PolicyParameterError)."""
    cls = resolve_class(spec)
    values = parse_params(params)
    declared = getattr(cls, "PARAMETERS", None)
    if isinstance(declared, dict) and not issubclass(cls, Policy):
        unknown = sorted(set(values) - set(declared))
        if unknown:
            raise PolicyParameterError(f"policy {spec!r}: unknown parameter(s) "
                                       f"{', '.join(unknown)} (allowed: "
                                       f"{', '.join(declared) or 'none'})")
        for name, (default, lo, hi, open_lo) in declared.items():
            values[name] = check_range(name, values.get(name, default), lo, hi, open_lo)
    try:
        return cls(**values)
    except PolicyParameterError:
        raise
    except (TypeError, ValueError) as exc:
        raise PolicyParameterError(f"policy {spec!r}: {str(exc).splitlines()[0]}") from None


def observations_of(controller: Any) -> tuple[str, ...]:
    """The observation modes a controller declares (default: both)."""
    modes = getattr(controller, "OBSERVATIONS", OBSERVATION_MODES)
    return tuple(m for m in modes if m in OBSERVATION_MODES) or OBSERVATION_MODES


def describe_params(controller: Any) -> dict[str, Any]:
    """The parameter values of a controller (for reports), JSON-safe."""
    params = getattr(controller, "params", {})
    try:
        json.dumps(params)
    except (TypeError, ValueError):
        return {k: repr(v) for k, v in dict(params).items()}
    return dict(params)


@dataclass
class CommandLog:
    """The commands a loop applied: (time_s, name, value)."""

    entries: list[tuple[float, str, float]] = field(default_factory=list)

    def cpap(self) -> list[tuple[float, float]]:
        return [(t, v) for t, n, v in self.entries if n == "cpap_pressure"]
