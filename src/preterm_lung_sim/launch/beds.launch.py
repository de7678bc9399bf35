"""Several beds at once, each a patient + controller in /bed1, /bed2, ...:

    ros2 launch preterm_lung_sim beds.launch.py beds:=3 preset:=high_cw

Each bed publishes its own clock (/bedN/clock, the contract's clock rule) and
its controller is remapped to it, so simulated time never jumps between beds.
``record_path`` gets a ``_bedN`` suffix per bed.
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

ARGUMENTS = {**{k: v for k, v in PATIENT_ARGUMENTS.items() if k != "namespace"},
             **CONTROLLER_ARGUMENTS,
             "beds": ("2", "number of beds"),
             "breath_sync": ("true", "lockstep with each bed's controller")}


def _nodes(context, *_args, **_kwargs):
    values = {k: context.perform_substitution(v) for k, v in context.launch_configurations.items()}
    nodes = []
    for i in range(1, int(values.get("beds", "2")) + 1):
        ns = f"/bed{i}"
        nodes += [patient_node(values, ns, record_suffix=f"_bed{i}"), controller_node(values, ns)]
    return nodes


def generate_launch_description() -> LaunchDescription:
    return LaunchDescription([*declare(ARGUMENTS), OpaqueFunction(function=_nodes)])
