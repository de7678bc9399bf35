"""The patient's ROS parameters: read, validate, declare, coerce (from the contract).

Start: every override (``-p``, ``--params-file``, a ``ros2 param dump``) is
declared automatically by rclpy, read back through the public parameter
API, checked against the contract (unknown names, types, ranges: a
:class:`ParameterError` naming the parameter, which ``main`` turns into one
line and exit 2), resolved into a scenario, and re-declared with the
project's descriptors.  Run time: a pre-set callback coerces integers and
numeric strings for doubles (:func:`..interface.contract.to_number`), the
on-set callback validates with the same checks and answers with the
project's message, the post-set callback applies.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.scenario import Scenario, load_scenario
from preterm_lung_sim.model.params import (
    ParameterError,
    PatientParams,
    check_value,
    parameter_range,
    params_from_mapping,
    to_flat_dict,
)
from preterm_lung_sim.runner.paced import Settings

_DEFAULT_PARAMS = PatientParams()


def _model_type(name: str) -> type:
    default = to_flat_dict(_DEFAULT_PARAMS)[name]
    return type(default)


def _model_descriptor(name: str, value: Any) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=f"model parameter {name}", dynamic_typing=True)
    allowed = parameter_range(name)
    if allowed.kind != "bool":
        desc.additional_constraints = (allowed.describe() if allowed.kind == "choice"
                                       else f"allowed {allowed.describe()}")
    return desc


def _node_descriptor(spec: c.ParamSpec) -> ParameterDescriptor:
    # dynamic typing: a wrong type is answered by the project's check (on-set), not rclpy's
    desc = ParameterDescriptor(description=spec.description, read_only=spec.start_only,
                               dynamic_typing=True)
    if spec.type in ("double", "choice"):
        desc.additional_constraints = f"allowed {spec.allowed()}"
    return desc


def check_node_value(spec: c.ParamSpec, value: Any) -> Any:
    """A node parameter value checked by the contract (its one range type: a non-number
    for a double is reported as "not a number", not as "outside the allowed range")."""
    return spec.check(value)


def check_model_value(name: str, value: Any) -> Any:
    """A model parameter value, numbers coerced as the contract says."""
    if isinstance(value, str) and _model_type(name) in (float, int):
        number = c.to_number(value)
        value = number if number is not None else value
    return check_value(name, value)


@dataclass
class NodeParameters:
    """The patient's validated start-up parameters."""

    node_values: dict[str, Any]
    scenario: Scenario
    settings: Settings
    model_names: frozenset[str] = field(default_factory=frozenset)

    @classmethod
    def from_values(cls, given: dict[str, Any]) -> NodeParameters:
        """Validate everything given at start (names, types, ranges, the scenario)."""
        model_given, node_given = c.split_parameters(given)
        known_model = frozenset(to_flat_dict(_DEFAULT_PARAMS))
        for name in model_given:
            if name not in known_model:
                raise ParameterError(f"unknown parameter '{name}' (see `ros2 param list` or "
                                     "README 'For ROS users')")
        node_values = {spec.name: check_node_value(spec, node_given.get(spec.name, spec.default))
                       for spec in c.PATIENT_PARAMETERS}
        model = {name: check_model_value(name, v) for name, v in model_given.items()}
        scen_name, preset = node_values["scenario"], node_values["preset"]
        if scen_name and preset:
            raise ParameterError("parameters 'scenario' and 'preset': give only one")
        scenario = load_scenario(scen_name or preset or None, model)
        settings = Settings.from_values(node_values)
        return cls(node_values, scenario, settings, known_model)

    @classmethod
    def from_node(cls, node: Node) -> NodeParameters:
        """Read the overrides rclpy declared automatically (public API only)."""
        names = node.list_parameters([], 0).names
        return cls.from_values({n: node.get_parameter(n).value for n in names})

    def declarations(self) -> dict[str, tuple[Any, ParameterDescriptor]]:
        """Every parameter the node declares: name -> (value, descriptor)."""
        out: dict[str, tuple[Any, ParameterDescriptor]] = {}
        for name, value in to_flat_dict(self.scenario.params).items():
            out[name] = (value, _model_descriptor(name, value))
        for spec in c.PATIENT_PARAMETERS:
            out[spec.name] = (self.node_values[spec.name], _node_descriptor(spec))
        return out

    # -------------------------------------------------------------- run time
    def coerce(self, params: list[Parameter]) -> list[Parameter]:
        """Pre-set callback: integers and numeric strings become doubles where doubles go."""
        out = []
        for prm in params:
            spec = c.PATIENT_PARAM_BY_NAME.get(prm.name)
            wants = float if spec is not None and spec.type == "double" else (
                _model_type(prm.name) if prm.name in self.model_names else None)
            number = c.to_number(prm.value) if wants in (float, int) else None
            if number is not None and not isinstance(prm.value, bool):
                if wants is float and not isinstance(prm.value, float):
                    prm = Parameter(prm.name, Parameter.Type.DOUBLE, number)
                elif wants is int and not isinstance(prm.value, int) and number.is_integer():
                    prm = Parameter(prm.name, Parameter.Type.INTEGER, int(number))
            out.append(prm)
        return out

    def check_changes(self, changes: list[tuple[str, Any]], current_model: dict[str, Any]
                      ) -> tuple[dict[str, Any], dict[str, Any]]:
        """Validate run-time changes -> (node settings, model parameters for the next reset)."""
        node: dict[str, Any] = {}
        model: dict[str, Any] = {}
        for name, value in changes:
            if c.is_standard(name):
                continue
            spec = c.PATIENT_PARAM_BY_NAME.get(name)
            if spec is not None:
                if spec.start_only:
                    raise ParameterError(f"parameter '{name}' can only be set at start")
                node[name] = check_node_value(spec, value)
            elif name in self.model_names:
                if value is None:
                    raise ParameterError(f"parameter '{name}' cannot be undeclared")
                model[name] = check_model_value(name, value)
            else:
                raise ParameterError(f"unknown parameter '{name}'")
        if node:
            merged = {**self.node_values, **node}
            c.check_chunk_buffers(merged["publish_rate_hz"], merged["chunk_s"])
            self.node_values.update(node)
        if model:
            params_from_mapping({**current_model, **model})  # relations between parameters
        return node, model
