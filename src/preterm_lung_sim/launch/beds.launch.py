"""Several beds at once, each a patient + controller in /bed1, /bed2, ...:

    ros2 launch preterm_lung_sim beds.launch.py beds:=3 preset:=high_cw

Each bed publishes its own clock (/bedN/clock, the contract's clock rule) and
its controller is remapped to it, so simulated time never jumps between beds.
``record_path`` gets a ``_bedN`` suffix per bed; ``breath_sync`` defaults to
true.  Arguments: ``beds`` (1-64), ``params_file`` and every node parameter of
the patient and the controller (``--show-args``); checks and failure
behaviour: ``_common.py`` and docs/ros.md "Launch files".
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
    return _common().description("beds")
