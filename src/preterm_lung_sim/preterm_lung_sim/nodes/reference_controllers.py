"""Reference CPAP controllers, shipped as nodes so every trial report compares with them.

Executables (all :class:`~.lockstep.LockstepController` nodes: they acknowledge
every breath, so a trial against them is deterministic in lockstep):

=====================  =====================  ==============================================
executable             node name              behaviour
=====================  =====================  ==============================================
``none_controller``    ``none_controller``    never commands CPAP (the untreated infant)
``fixed_controller``   ``fixed_controller``   ``cpap_pressure_cmh2o`` (5) from the end of
                                              breath 0 on
``threshold_controller`` ``threshold_controller`` the paper's rule (Table 5 s9-s14):
                                              ``cpap_pressure_cmh2o`` (5) once F_rec,EI <
                                              ``trigger_frec`` (0.9)
``pi_controller``      ``pi_controller``      **beyond the paper**: bounded, slew-limited PI
                                              on F_rec,EI
                                              (:class:`~preterm_lung_sim.control.policies.PiPolicy`)
=====================  =====================  ==============================================

Parameters are the policy's (``ros2 param list``); values outside their range
stop the node at start with exit code 2 and one line naming the parameter.
The decision logic lives in :mod:`preterm_lung_sim.control.policies` (no ROS).
"""

from __future__ import annotations

import sys
from typing import Any

from preterm_lung_msgs.msg import BreathMetrics
from preterm_lung_sim.control.policies import POLICIES, make_policy
from preterm_lung_sim.control.protocol import PolicyParameterError, as_command

from ._startup import declare_given
from .lockstep import LockstepController, run_controller


class PolicyController(LockstepController):
    """A :class:`~preterm_lung_sim.control.protocol.Policy` as a lockstep node."""

    def __init__(self, policy_name: str, **kwargs: Any) -> None:
        super().__init__(f"{policy_name}_controller", **kwargs)
        cls = POLICIES[policy_name]
        given = {name: declare_given(self, name, default, name,
                                     f"{'(' if open_lo else '['}{lo:g}, {hi:g}]")
                 for name, (default, lo, hi, open_lo) in cls.PARAMETERS.items()}
        self.policy = make_policy(policy_name, **given)  # raises PolicyParameterError
        self.policy_name = policy_name
        self.get_logger().info(
            f"{policy_name} controller: "
            + ", ".join(f"{k}={v:g}" for k, v in self.policy.params.items())
            + f" (use_sim_time {self.get_parameter('use_sim_time').value})")

    def on_breath(self, msg: BreathMetrics) -> None:
        breath = {"f_rec_ei": msg.f_rec_ei, "duration_s": msg.duration_s,
                  "apnea": msg.apnea, "breath_index": msg.breath_index,
                  "eelv_ml": msg.eelv_ml, "failed": msg.failed}
        command = as_command(self.policy.decide(breath))
        if command is None or command.cpap_pressure_cmh2o is None:
            return
        value = command.cpap_pressure_cmh2o
        self.publish_cpap(value)
        if self.policy_name != "pi" or self.commands_sent == 1:
            t = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            self.get_logger().info(f"breath {msg.breath_index} (t = {t:.2f} s, F_rec,EI = "
                                   f"{msg.f_rec_ei:.4f}): CPAP {value:g} cmH2O")


def _main(policy_name: str, args: list[str] | None) -> int:
    return run_controller(lambda: PolicyController(policy_name), args,
                          f"{policy_name}_controller", (PolicyParameterError,))


def none_main(args: list[str] | None = None) -> int:
    """Entry point ``none_controller``."""
    return _main("none", args)


def fixed_main(args: list[str] | None = None) -> int:
    """Entry point ``fixed_controller``."""
    return _main("fixed", args)


def threshold_main(args: list[str] | None = None) -> int:
    """Entry point ``threshold_controller``."""
    return _main("threshold", args)


def pi_main(args: list[str] | None = None) -> int:
    """Entry point ``pi_controller``."""
    return _main("pi", args)


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1] if len(sys.argv) > 1 else "threshold", sys.argv[2:]))
