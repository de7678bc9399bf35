"""Start-up shared by the executables: rclpy initialisation and node creation, one-line errors."""

from __future__ import annotations

import gc
import inspect
import os
import re
import sys
import threading
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any, TypeVar

import rclpy
import yaml
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions

from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.model.params import ParameterError

N = TypeVar("N")


def init_rclpy(args: list[str] | None, tag: str) -> bool:
    """``rclpy.init`` without rclpy's signal handlers; False (message printed) on bad args."""
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rcl's RCLError: bad --ros-args / params file
        print(f"[{tag}] invalid arguments: {str(exc).splitlines()[0]}", file=sys.stderr,
              flush=True)
        return False
    return True


def probe_standard_parameters(name: str) -> None:
    """Let rclpy check its own parameters (``use_sim_time``) on a short-lived node.

    A node that declares its overrides automatically would otherwise get rclpy's
    multi-line complaint logged before the project's one-line message.
    """
    # no parameter services, no rosout: nothing of the probe stays in the graph
    probe = rclpy.create_node(name, start_parameter_services=False, enable_rosout=False,
                              parameter_overrides=[Parameter("start_type_description_service",
                                                             value=False)])
    probe.destroy_node()


def declare_given(node: Any, name: str, default: Any, description: str = "",
                  allowed: str = "", read_only: bool = True) -> Any:
    """Declare ``name`` and return its start value: the override given on the command
    line or in a parameter file (rclpy applies it), else ``default``.

    Declared with any type (``dynamic_typing``) and no range: the caller checks the value
    and a bad one is the caller's one-line error (exit 2), not rclpy's type or range
    exception.  ``allowed`` is shown by ``ros2 param describe``.
    """
    descriptor = ParameterDescriptor(description=description, read_only=read_only,
                                     dynamic_typing=True,
                                     additional_constraints=f"allowed {allowed}" if allowed
                                     else "")
    return node.declare_parameter(name, default, descriptor).value


def create_node(factory: Callable[[], N], tag: str,
                extra: tuple[type[BaseException], ...] = (), probe: str = "") -> N | None:
    """Build the node; None (one line on stderr, the caller exits 2) on an invalid parameter.

    Covers the project's checks (ParameterError, ``extra``) and rclpy's own
    type checks of its standard parameters (``-p use_sim_time:=maybe``).
    """
    try:
        if probe:
            probe_standard_parameters(probe)
        return factory()
    except (ParameterError, InvalidParameterTypeException,
            InvalidParameterValueException) as exc:
        text = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"[{tag}] invalid parameter: {text}", file=sys.stderr, flush=True)
    except extra as exc:
        print(f"[{tag}] invalid parameter: {exc}", file=sys.stderr, flush=True)
    return None


def _matches(pattern: str, fq_name: str) -> bool:
    """rcl's node-name pattern match in parameter files (``/**``, ``/*/patient``, ``patient``)."""

    pat = pattern if pattern.startswith("/") else "/" + pattern
    regex = re.escape(pat).replace(r"/\*\*", "(/.*)?").replace(r"\*\*", ".*")
    regex = regex.replace(r"\*", "[^/]*")
    return re.fullmatch(regex, fq_name) is not None


@dataclass(frozen=True)
class ParameterFile:
    """One readable ``--params-file``: what it gives this node, and its entries' names."""

    path: str
    mine: dict[str, Any]  # the ros__parameters of the entries matching the node (merged)
    entries: tuple[str, ...]


def parameter_files(args: list[str], fq_name: str) -> list[ParameterFile]:
    """The readable ``--params-file`` files of ``args`` as seen by node ``fq_name``."""

    files = [args[i + 1] for i, a in enumerate(args[:-1]) if a == "--params-file"]
    out = []
    for path in files:
        try:
            with open(path, encoding="utf-8") as fh:
                doc = yaml.safe_load(fh)
        except (OSError, ValueError, yaml.YAMLError):
            continue  # rcl has already refused an unreadable file
        entries = doc if isinstance(doc, dict) else {}
        mine: dict[str, Any] = {}
        for key, body in entries.items():
            if _matches(str(key), fq_name) and isinstance(body, dict) \
                    and isinstance(body.get("ros__parameters"), dict):
                mine.update(body["ros__parameters"])
        out.append(ParameterFile(path, mine, tuple(map(str, entries))))
    return out


def parameter_file_warnings(args: list[str], fq_name: str) -> list[str]:
    """Warnings for ``--params-file`` files that give this node nothing.

    rcl silently applies no parameters from an empty file, a ``/**: {}`` file or
    a file addressed to another node; the node then runs on its defaults.  The
    node keeps that behaviour (a file may serve several nodes) but says so.
    """
    return [f"parameter file {f.path} has no parameters for {fq_name} "
            f"(entries: {', '.join(f.entries) or 'none'}): running on defaults"
            for f in parameter_files(args, fq_name) if not f.mine]


def scenario_label(name: str, args: list[str], fq_name: str,
                   node_parameters: Collection[str]) -> str:
    """The scenario's name for the log and the recording: a default scenario whose model
    parameters come from parameter files (``--params-file config/low_cw.yaml``, what
    the launch files' ``params_file`` passes) is named by those files."""
    if name != "default":
        return name
    files = [f.path for f in parameter_files(args, fq_name)
             if any(k not in node_parameters and not c.is_standard(k) for k in f.mine)]
    return " + ".join(files) if files else name


def spin_in_thread(executor: Any, node: Any, stopped: Callable[[], bool],
                   slice_s: float = 0.1) -> threading.Thread:
    """Serve ``node``'s callbacks (subscriptions, services, parameters) in a daemon thread
    while the main thread simulates; a failing callback is logged and serving goes on."""
    def spin() -> None:
        while not stopped() and node.context.ok():
            try:
                executor.spin_once(timeout_sec=slice_s)
            except (ExternalShutdownException, KeyboardInterrupt):
                break
            except Exception as exc:  # noqa: BLE001 - keep serving
                node.get_logger().error(f"callback failed: {exc!r}")

    thread = threading.Thread(target=spin, name=f"{node.get_name()}-executor", daemon=True)
    thread.start()
    return thread


def settle() -> None:
    """Call once the node is built: its objects (modules, numba kernels, the model) go
    to the collector's permanent generation.  They live as long as the process, so the
    collector stops traversing them: shorter pauses while running, and the exit after
    Ctrl-C takes 0.35 s instead of 2.1 s here (the interpreter's final collection
    walked them all; a launch escalates to SIGTERM after 5 s)."""
    gc.freeze()


EXECUTOR_ENV = "PRETERM_EXECUTOR"  # events (default) | single


def make_executor(context: Any = None) -> Any:
    """The executor of both ends of the lockstep loop (controllers and the patient node).

    Default: rclpy's EventsExecutor (``rclpy.experimental``, C++): it keeps no Python
    wait set, so a breath costs a controller ~0.5 ms of CPU instead of ~1.3 ms, and the
    patient's executor thread ~0.2 ms instead of ~1.1 ms, without holding the GIL the
    simulation thread needs (docs/trials.md, "ROS arms").  ``PRETERM_EXECUTOR=single``
    (or an rclpy without it) gives the SingleThreadedExecutor.  Callbacks that take the
    message info must be wrapped with :func:`with_message_info`.
    """
    if os.environ.get(EXECUTOR_ENV, "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor(context=context)
        except ImportError:
            pass
    return SingleThreadedExecutor(context=context)


def with_message_info(callback: Callable[[Any, Any], None]) -> Callable[..., None]:
    """A ``(msg, info)`` subscription callback that every executor calls correctly.

    rclpy's executors call a two-argument callback as ``callback(msg, info)``; the
    EventsExecutor of rclpy 7.x (Jazzy) calls it as ``callback((msg, info))``.  The
    wrapper takes both forms and declares two parameters, so rclpy still hands it the
    message info.
    """
    def wrapper(*args: Any) -> None:
        msg, info = args if len(args) == 2 else args[0]
        callback(msg, info)

    params = [inspect.Parameter(n, inspect.Parameter.POSITIONAL_ONLY) for n in ("msg", "info")]
    wrapper.__signature__ = inspect.Signature(params)  # type: ignore[attr-defined]
    return wrapper
