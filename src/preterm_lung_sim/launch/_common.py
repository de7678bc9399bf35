"""Shared by the launch files (plain ``launch`` / ``launch_ros``; runs on a full ROS 2 install).

Not a launch file itself: the ``*.launch.py`` files import it from their own directory.
"""

from __future__ import annotations

import os

from launch.actions import DeclareLaunchArgument
from launch_ros.actions import Node

PACKAGE = "preterm_lung_sim"

#: Launch argument -> (default, description); node parameters of the same name
#: (interface/contract.py PATIENT_PARAMETERS) except namespace/params_file.
PATIENT_ARGUMENTS = {
    "namespace": ("", "namespace of the bed (''= root; a bed's clock is <ns>/clock)"),
    "params_file": ("", "a ROS 2 parameter file for the patient (e.g. config/high_cw.yaml)"),
    "preset": ("", "a Table 3 preset (high_cw, low_cw, ...) when no params_file/scenario"),
    "scenario": ("", "a Table 5 row (s11) or a scenario YAML path"),
    "real_time_factor": ("1.0", "simulated/wall speed; 0 = as fast as possible"),
    "breath_sync": ("false", "lockstep with the controller's breath_ack"),
    "publish_mode": ("samples", "samples (100 Hz streams) or breaths (fast)"),
    "record_path": ("", "record the patient to this rosbag2 MCAP directory"),
}
CONTROLLER_ARGUMENTS = {
    "trigger_frec": ("0.9", "apply CPAP once F_rec,EI falls below this"),
    "cpap_cmh2o": ("5.0", "CPAP level (cmH2O)"),
}


def declare(arguments: dict[str, tuple[str, str]]) -> list[DeclareLaunchArgument]:
    return [DeclareLaunchArgument(name, default_value=default, description=text)
            for name, (default, text) in arguments.items()]


def _typed(value: str) -> object:
    low = value.strip().lower()
    if low in ("true", "false"):
        return low == "true"
    try:
        return float(value)
    except ValueError:
        return value


def clock_topic(namespace: str) -> str:
    """The contract's clock rule (interface/contract.py clock_topic)."""
    ns = namespace.strip("/")
    return f"/{ns}/clock" if ns else "/clock"


def patient_node(values: dict[str, str], namespace: str, record_suffix: str = "") -> Node:
    """The patient with the launch values (empty ones left to the node's defaults)."""
    params: list[object] = []
    if values.get("params_file"):
        params.append(os.path.expanduser(values["params_file"]))
    overrides = {k: _typed(v) for k, v in values.items()
                 if k not in ("namespace", "params_file") and k in PATIENT_ARGUMENTS and v}
    if overrides.get("record_path") and record_suffix:
        overrides["record_path"] = f"{overrides['record_path']}{record_suffix}"
    params.append(overrides)
    return Node(package=PACKAGE, executable="patient_node", name="patient",
                namespace=namespace or None, parameters=params, output="screen")


def controller_node(values: dict[str, str], namespace: str) -> Node:
    """The CPAP controller of the bed, on the bed's clock."""
    params = {k: _typed(values[k]) for k in CONTROLLER_ARGUMENTS}
    params["use_sim_time"] = True
    return Node(package=PACKAGE, executable="cpap_controller_node", name="cpap_controller",
                namespace=namespace or None, parameters=[params],
                remappings=[("/clock", clock_topic(namespace))], output="screen")
