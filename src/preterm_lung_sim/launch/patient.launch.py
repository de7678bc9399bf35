"""The patient alone:  ros2 launch preterm_lung_sim patient.launch.py preset:=high_cw"""

import os
import sys

from launch import LaunchDescription
from launch.actions import OpaqueFunction

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from _common import PATIENT_ARGUMENTS, declare, patient_node  # noqa: E402


def _nodes(context, *_args, **_kwargs):
    values = {k: context.perform_substitution(v) for k, v in context.launch_configurations.items()}
    return [patient_node(values, values.get("namespace", ""))]


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([*declare(PATIENT_ARGUMENTS), OpaqueFunction(function=_nodes)])
