"""``policy_node``: any controller class of the protocol, over ROS, in lockstep.

::

    ros2 run preterm_lung_sim policy_node --ros-args \\
        -p policy:=my_pkg.my_module:MyController -p policy_params:="kp=100,ki=0.1"

``policy`` is ``package.module:Class`` (importable on the node's PYTHONPATH) or
a reference name (none, fixed, threshold, pi, vt_drop); ``policy_params`` is
``name=value,...`` (the class's validated parameters); ``observation`` is
``truth`` (default: read ``breath``, preterm_lung_msgs/BreathMetrics) or
``device`` (read only ``device_breath``, preterm_lung_msgs/DeviceBreath, from
the trial's sensor node); ``seed`` is passed to the class in its context.
The class is built and ``reset`` once at start, then ``decide`` is called on
every message with the same observation mapping the in-process loop gives, its
command is published on ``cpap_pressure`` / ``larynx_resistance``, and
``breath_ack`` follows (:class:`~.lockstep.LockstepController`): the same
commands at the same breath ends as :func:`preterm_lung_sim.control.loop.run_policy`.

A bad ``policy``, ``observation`` or parameter stops the node at start: exit
code 2, one line.
"""

from __future__ import annotations

import sys
from typing import Any

from preterm_lung_msgs.msg import BreathMetrics, DeviceBreath
from preterm_lung_sim.control.loop import truth_observation
from preterm_lung_sim.control.protocol import (
    Context,
    PolicyParameterError,
    as_command,
    load_controller,
    observations_of,
)
from preterm_lung_sim.interface.contract import INFANT_SEED
from preterm_lung_sim.model.breath_loop import METRIC_NAMES
from preterm_lung_sim.sensors import DEVICE_FIELDS

from ._startup import declare_given
from .lockstep import LockstepController, run_controller

NODE_NAME = "policy_node"


class PolicyNode(LockstepController):
    """A controller class (``policy``) as a lockstep node."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)  # declares observation (observation_topic)
        spec = declare_given(self, "policy", "", "package.module:Class or a reference")
        params = declare_given(self, "policy_params", "", "name=value,... of the class")
        if not isinstance(spec, str) or not spec:
            raise PolicyParameterError("parameter 'policy' is required: package.module:Class "
                                       "or a reference name")
        if not isinstance(params, str):
            raise PolicyParameterError(f"parameter 'policy_params' = {params!r}: must be text "
                                       "('name=value,...')")
        seed = INFANT_SEED.check(declare_given(self, INFANT_SEED.name, INFANT_SEED.default,
                                               INFANT_SEED.description, INFANT_SEED.allowed()))
        self.controller = load_controller(spec, params)
        if self.observation not in observations_of(self.controller):
            raise PolicyParameterError(f"policy {spec!r} reads only "
                                       f"{', '.join(observations_of(self.controller))}, not "
                                       f"{self.observation} (its OBSERVATIONS)")
        self.controller.reset(Context(observation=self.observation, seed=seed,
                                      infant=self.get_name()))
        self.get_logger().info(f"policy {spec} {getattr(self.controller, 'params', '')} "
                               f"(observation {self.observation})")

    def observation_topic(self) -> tuple[type[Any], str]:
        mode = declare_given(self, "observation", "truth", "truth or device")
        if mode not in ("truth", "device"):
            raise PolicyParameterError(f"parameter 'observation' = {mode!r}: must be truth or "
                                       "device")
        self.observation = str(mode)
        return (DeviceBreath, "device_breath") if mode == "device" else (BreathMetrics, "breath")

    def on_breath(self, msg: Any) -> None:
        if self.observation == "device":
            obs = device_observation(msg)
        else:
            obs = truth_observation({name: getattr(msg, name) for name in METRIC_NAMES})
        command = as_command(self.controller.decide(obs))
        if command is None:
            return
        if command.cpap_pressure_cmh2o is not None:
            self.publish_cpap(command.cpap_pressure_cmh2o)
        if command.larynx_resistance_cmh2o_s_l is not None:
            self.publish_larynx_resistance(command.larynx_resistance_cmh2o_s_l)


def device_observation(msg: Any) -> dict[str, Any]:
    """A DeviceBreath message as the mapping the in-process loop gives."""
    return {name: int(msg.breath_index) if name == "breath_index" else float(getattr(msg, name))
            for name in DEVICE_FIELDS}


def main(args: list[str] | None = None) -> int:
    """Entry point ``policy_node``."""
    return run_controller(PolicyNode, args, NODE_NAME, (PolicyParameterError,))


if __name__ == "__main__":
    sys.exit(main())
