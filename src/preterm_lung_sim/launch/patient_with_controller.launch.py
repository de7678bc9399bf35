"""Patient + CPAP controller (lockstep by default):

    ros2 launch preterm_lung_sim patient_with_controller.launch.py scenario:=s13 trigger_frec:=0.95

Arguments: ``namespace``, ``params_file`` and every node parameter of the
patient and the controller (``breath_sync`` defaults to true here; ``--show-args``);
checks and failure behaviour: ``preterm_lung_sim.tools.launch_plan``
and docs/ros.md "Launch files".
"""

from launch import LaunchDescription

from preterm_lung_sim.tools.launch_plan import description


def generate_launch_description() -> LaunchDescription:
    return description("patient_with_controller")
