"""The patient alone:  ros2 launch preterm_lung_sim patient.launch.py preset:=high_cw

Arguments: ``namespace``, ``params_file`` and every node parameter of the
patient (``ros2 launch preterm_lung_sim patient.launch.py --show-args``);
checks and failure behaviour: ``preterm_lung_sim.tools.launch_plan``
and docs/ros.md "Launch files".
"""

from launch import LaunchDescription

from preterm_lung_sim.tools.launch_plan import description


def generate_launch_description() -> LaunchDescription:
    return description("patient")
