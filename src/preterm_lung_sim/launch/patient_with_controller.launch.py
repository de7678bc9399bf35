"""Patient + CPAP controller (lockstep by default):

    ros2 launch preterm_lung_sim patient_with_controller.launch.py scenario:=s13 trigger_frec:=0.95
"""

import os
import sys

from launch import LaunchDescription
from launch.actions import OpaqueFunction

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import (  # noqa: E402
    CONTROLLER_ARGUMENTS,
    PATIENT_ARGUMENTS,
    controller_node,
    declare,
    patient_node,
)

ARGUMENTS = {**PATIENT_ARGUMENTS, **CONTROLLER_ARGUMENTS,
             "breath_sync": ("true", "lockstep with the controller's breath_ack")}


def _nodes(context, *_args, **_kwargs):
    values = {k: context.perform_substitution(v) for k, v in context.launch_configurations.items()}
    ns = values.get("namespace", "")
    return [patient_node(values, ns), controller_node(values, ns)]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([*declare(ARGUMENTS), OpaqueFunction(function=_nodes)])
