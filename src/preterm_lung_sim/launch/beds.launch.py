"""Several beds at once, each a patient + controller in /bed1, /bed2, ...:

    ros2 launch preterm_lung_sim beds.launch.py beds:=3 preset:=high_cw

Each bed publishes its own clock (/bedN/clock, the contract's clock rule) and
its controller is remapped to it, so simulated time never jumps between beds.
``record_path`` gets a ``_bedN`` suffix per bed; ``breath_sync`` defaults to
true.  Arguments: ``beds`` (1-64), ``params_file`` and every node parameter of
the patient and the controller (``--show-args``); checks and failure
behaviour: ``preterm_lung_sim.tools.launch_plan``
and docs/ros.md "Launch files".
"""

from launch import LaunchDescription

from preterm_lung_sim.tools.launch_plan import description


def generate_launch_description() -> LaunchDescription:
    return description("beds")
