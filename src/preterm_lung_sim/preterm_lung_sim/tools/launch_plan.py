"""What the three launch files in ``launch/`` do (each is one call of :func:`description`).

Two halves:

* **Plain logic, no ``launch`` import** -- :func:`arguments` (the launch
  arguments, derived from the contract's parameter lists: one source of
  truth), :func:`configurations` (what ``context.launch_configurations``
  holds: plain strings), :func:`plan` (check the strings, build
  :class:`NodeSpec` records), :func:`setup` (the body of the launch files'
  ``OpaqueFunction``) and :func:`on_required_exit` (the ``OnProcessExit``
  callback).  Tests call these with a fake context.
* **The launch actions** -- :func:`declare`, :func:`node_actions` and
  :func:`description` import ``launch`` / ``launch_ros`` when called
  (a full ROS 2 install).

Failure behaviour (docs/ros.md "Launch files"): a bad launch argument is one
line on stderr and exit code 2 before any node starts; a required node that
exits with a non-zero code ends the launch (the other nodes get SIGINT) with
a non-zero code and the message ``required node <name> exited with code N``.
"""

from __future__ import annotations

import math
import os
import re
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NoReturn

from preterm_lung_sim.interface import contract as c

PACKAGE = "preterm_lung_sim"
KINDS = ("patient", "patient_with_controller", "beds")
MAX_BEDS = 64
EXIT_BAD_ARGUMENT = 2

#: Launch-only arguments (everything else is a node parameter of the contract).
NAMESPACE = ("namespace", "", "namespace of the bed ('' = root; its clock is <ns>/clock)")
PARAMS_FILE = ("params_file", "", "a ROS 2 parameter file for the patient "
               "(e.g. config/high_cw.yaml; relative to the current directory)")
BEDS = ("beds", "2", f"number of beds /bed1 ... /bedN (an integer in [1, {MAX_BEDS}])")
#: With a controller, lockstep is on unless the launch says otherwise.
LOCKSTEP_DEFAULT = "true"


class LaunchArgumentError(ValueError):
    """A launch argument that cannot be used (the message names it and what is allowed)."""


@dataclass(frozen=True)
class Argument:
    """One launch argument: '' as default = not given (the node's default applies)."""

    name: str
    default: str
    description: str
    spec: c.ParamSpec | None = None  # the node parameter it sets, if any
    node: str = ""  # "patient" | "controller" | "" (launch-only)


@dataclass(frozen=True)
class NodeSpec:
    """A node to start, as plain data (what ``launch_ros.actions.Node`` gets)."""

    executable: str
    name: str
    namespace: str
    parameters: tuple[Any, ...] = ()  # parameter file paths (str) and dicts, in order
    remappings: tuple[tuple[str, str], ...] = ()

    @property
    def label(self) -> str:
        """The node's fully qualified name (``/bed1/patient``)."""
        return f"{self.namespace.rstrip('/')}/{self.name}" if self.namespace else f"/{self.name}"

    def parameter_dict(self) -> dict[str, Any]:
        """All dict parameters merged (files left out)."""
        out: dict[str, Any] = {}
        for item in self.parameters:
            if isinstance(item, dict):
                out.update(item)
        return out


def _node_argument(spec: c.ParamSpec, node: str, default: str = "") -> Argument:
    shown = str(spec.default).lower() if isinstance(spec.default, bool) else spec.default
    unset = f"the node's default {shown}" if shown != "" else "not set"
    text = (f"{spec.description} (node parameter; '' = {unset}, or the params_file's "
            f"value; allowed: {spec.allowed()})")
    return Argument(spec.name, default, text, spec, node)


def arguments(kind: str) -> dict[str, Argument]:
    """The launch arguments of ``kind`` (``patient``, ``patient_with_controller``, ``beds``)."""
    if kind not in KINDS:
        raise ValueError(f"unknown launch kind {kind!r}")
    out: dict[str, Argument] = {}
    if kind != "beds":
        out[NAMESPACE[0]] = Argument(*NAMESPACE)
    else:
        out[BEDS[0]] = Argument(*BEDS)
    out[PARAMS_FILE[0]] = Argument(*PARAMS_FILE)
    controller = kind != "patient"
    for spec in c.PATIENT_PARAMETERS:
        default = LOCKSTEP_DEFAULT if controller and spec.name == "breath_sync" else ""
        out[spec.name] = _node_argument(spec, "patient", default)
    if controller:
        for spec in c.CONTROLLER_PARAMETERS:
            out[spec.name] = _node_argument(spec, "controller")
    return out


def configurations(context: Any) -> dict[str, str]:
    """The launch configurations as ``launch`` hands them over: plain strings.

    (``launch_ros`` keeps non-string entries there too, e.g. ``global_params``
    lists; those are not launch arguments and are left out.)
    """
    return {str(k): v for k, v in context.launch_configurations.items() if isinstance(v, str)}


def typed_value(arg: Argument, text: str) -> Any:
    """The node parameter value of a launch argument's text (LaunchArgumentError if invalid)."""
    spec = arg.spec
    assert spec is not None
    raw = text.strip()
    where = f"launch argument '{arg.name}' = {text!r}"
    if spec.type == "bool":
        if raw.lower() not in ("true", "false"):
            raise LaunchArgumentError(f"{where}: must be true or false")
        return raw.lower() == "true"
    if spec.type == "double":
        number = c.to_number(raw)
        if number is None or not math.isfinite(number):
            raise LaunchArgumentError(f"{where} is not a number (allowed {spec.allowed()})")
        low_ok = number > spec.low if spec.low_open else number >= spec.low
        if not (low_ok and number <= spec.high):
            raise LaunchArgumentError(f"{where} is outside the allowed range {spec.allowed()}")
        return number
    if spec.type == "choice" and raw not in spec.choices:
        raise LaunchArgumentError(f"{where}: must be {spec.allowed()}")
    return raw


def beds_count(text: str) -> int:
    """The ``beds`` argument: an integer in [1, MAX_BEDS]."""
    raw = text.strip()
    if not re.fullmatch(r"\+?[0-9]+", raw) or not 1 <= int(raw) <= MAX_BEDS:
        raise LaunchArgumentError(f"launch argument 'beds' = {text!r}: must be an integer in "
                                  f"[1, {MAX_BEDS}]")
    return int(raw)


def params_file(text: str, cwd: str | None = None) -> str:
    """The ``params_file`` argument as an absolute path to an existing file."""
    path = os.path.expanduser(text.strip())
    full = os.path.abspath(os.path.join(cwd or os.getcwd(), path))
    if not os.path.isfile(full):
        raise LaunchArgumentError(f"launch argument 'params_file' = {text!r}: no such file "
                                  f"({full})")
    return full


@dataclass
class _Values:
    patient: dict[str, Any] = field(default_factory=dict)
    controller: dict[str, Any] = field(default_factory=dict)
    files: tuple[str, ...] = ()
    namespace: str = ""
    beds: int = 1


def _parse(kind: str, values: Mapping[str, str]) -> _Values:
    args = arguments(kind)
    out = _Values()
    for name, arg in args.items():
        text = values.get(name, arg.default)
        if arg.spec is None or not text.strip():
            continue
        (out.patient if arg.node == "patient" else out.controller)[name] = typed_value(arg, text)
    if values.get("params_file", "").strip():
        out.files = (params_file(values["params_file"]),)
    if kind == "beds":
        out.beds = beds_count(values.get("beds", BEDS[1]))
    else:
        ns = values.get("namespace", "").strip()
        out.namespace = "/" + ns.strip("/") if ns.strip("/") else ""
    return out


def patient_spec(v: _Values, namespace: str, record_suffix: str = "") -> NodeSpec:
    params = dict(v.patient)
    if params.get("record_path") and record_suffix:
        params["record_path"] = f"{params['record_path']}{record_suffix}"
    return NodeSpec("patient_node", c.PATIENT_NODE_NAME, namespace, (*v.files, params))


def controller_spec(v: _Values, namespace: str) -> NodeSpec:
    """The CPAP controller of the bed, on the bed's clock (the contract's clock rule)."""
    params = {**v.controller, "use_sim_time": True}
    remap = (("/clock", c.clock_topic(namespace)),) if namespace else ()
    return NodeSpec("cpap_controller_node", c.CONTROLLER_NODE_NAME, namespace, (params,), remap)


def plan(kind: str, values: Mapping[str, str]) -> list[NodeSpec]:
    """The nodes a launch of ``kind`` starts; LaunchArgumentError for a bad argument."""
    v = _parse(kind, values)
    if kind == "patient":
        return [patient_spec(v, v.namespace)]
    if kind == "patient_with_controller":
        return [patient_spec(v, v.namespace), controller_spec(v, v.namespace)]
    specs = []
    for i in range(1, v.beds + 1):
        ns = f"/bed{i}"
        specs += [patient_spec(v, ns, record_suffix=f"_bed{i}"), controller_spec(v, ns)]
    return specs


class RequiredNodeExited(RuntimeError):
    """Raised in the launch's event loop: ``launch`` logs it, shuts down, returns 1."""


def on_required_exit(label: str, shutdown: Callable[[str], Any]) -> Callable[[Any, Any], Any]:
    """The ``OnProcessExit`` callback of a required node.

    While the launch is shutting down (Ctrl-C, another node failed) an exit is
    expected: nothing.  A non-zero exit raises :class:`RequiredNodeExited`,
    which ``launch`` reports as ``Caught exception in launch ...: required node
    /bed1/patient exited with code 2 ...``; it then shuts everything down and
    ``ros2 launch`` returns 1.  A clean exit (code 0) ends the launch with
    ``shutdown(reason)`` (a ``Shutdown`` action), exit code 0.
    """
    def callback(event: Any, context: Any) -> Any:
        if getattr(context, "is_shutdown", False):
            return None
        code = int(event.returncode)
        if code != 0:
            how = f"was killed by signal {-code}" if code < 0 else f"exited with code {code}"
            raise RequiredNodeExited(f"required node {label} {how} (its log is above): "
                                     "stopping the launch")
        return [shutdown(f"required node {label} exited: stopping the launch")]
    return callback


def fail(message: str, stream: Any = None) -> NoReturn:
    """One line on stderr, exit code 2 (a bad launch argument; nothing has started)."""
    print(f"[{PACKAGE} launch] {message}", file=stream or sys.stderr, flush=True)
    raise SystemExit(EXIT_BAD_ARGUMENT)


def setup(kind: str, context: Any,
          build: Callable[[list[NodeSpec]], list[Any]] | None = None) -> list[Any]:
    """The launch files' ``OpaqueFunction``: check the arguments, then the node actions."""
    try:
        specs = plan(kind, configurations(context))
    except LaunchArgumentError as exc:
        fail(str(exc))
    return (build or node_actions)(specs)


# ------------------------------------------------- launch actions (full ROS 2 install)
def declare(kind: str) -> list[Any]:
    """``DeclareLaunchArgument`` for every argument of ``kind``."""
    from launch.actions import DeclareLaunchArgument

    return [DeclareLaunchArgument(a.name, default_value=a.default, description=a.description)
            for a in arguments(kind).values()]


def node_actions(specs: list[NodeSpec]) -> list[Any]:
    """A ``Node`` per spec, each required: its exit ends the launch (:func:`on_required_exit`)."""
    from launch.actions import RegisterEventHandler, Shutdown
    from launch.event_handlers import OnProcessExit
    from launch_ros.actions import Node

    out: list[Any] = []
    for spec in specs:
        node = Node(package=PACKAGE, executable=spec.executable, name=spec.name,
                    namespace=spec.namespace or None, parameters=list(spec.parameters),
                    remappings=list(spec.remappings), output="screen")
        out.append(RegisterEventHandler(OnProcessExit(
            target_action=node,
            on_exit=on_required_exit(spec.label, lambda reason: Shutdown(reason=reason)))))
        out.append(node)
    return out


def description(kind: str) -> Any:
    """The whole ``LaunchDescription`` of ``kind``."""
    from launch import LaunchDescription
    from launch.actions import OpaqueFunction

    return LaunchDescription([*declare(kind), OpaqueFunction(
        function=lambda context, *_a, **_k: setup(kind, context))])
