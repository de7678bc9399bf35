"""Start-up shared by the executables: rclpy initialisation with a one-line error."""

from __future__ import annotations

import sys

import rclpy
from rclpy.signals import SignalHandlerOptions


def init_rclpy(args: list[str] | None, tag: str) -> bool:
    """``rclpy.init`` without rclpy's signal handlers; False (message printed) on bad args."""
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rcl's RCLError: bad --ros-args / params file
        print(f"[{tag}] invalid arguments: {str(exc).splitlines()[0]}", file=sys.stderr,
              flush=True)
        return False
    return True
