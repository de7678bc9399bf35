"""Start-up shared by the executables: rclpy initialisation and node creation, one-line errors."""

from __future__ import annotations

import sys
from collections.abc import Callable
from typing import TypeVar

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.signals import SignalHandlerOptions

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
    probe = rclpy.create_node(name)
    probe.destroy_node()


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
        print(f"[{tag}] {exc}", file=sys.stderr, flush=True)
    return None
