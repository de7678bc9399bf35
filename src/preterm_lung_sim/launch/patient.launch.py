"""The patient alone:  ros2 launch preterm_lung_sim patient.launch.py preset:=high_cw

Arguments: ``namespace``, ``params_file`` and every node parameter of the
patient (``ros2 launch preterm_lung_sim patient.launch.py --show-args``);
checks and failure behaviour: ``_common.py`` and docs/ros.md "Launch files".
"""

import importlib.util
import os
import sys

from launch import LaunchDescription


def _common():
    """``_common.py`` beside this file, under a name no other package uses."""
    name = "preterm_lung_sim_launch_common"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(
            name, os.path.join(os.path.dirname(os.path.abspath(__file__)), "_common.py"))
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]


def generate_launch_description() -> LaunchDescription:
    return _common().description("patient")
