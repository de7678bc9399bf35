"""ament_python build script for preterm_lung_sim.

Used both by colcon (``colcon build --symlink-install``) and by
``pip install -e src/preterm_lung_sim`` (which puts ``preterm-lung`` into the
venv's bin/).  The canonical configuration directory is the repository-root
``config/``; ``src/preterm_lung_sim/config`` is a relative symlink to it.
"""
import os
from glob import glob

from setuptools import find_packages, setup

package_name = "preterm_lung_sim"
HERE = os.path.dirname(os.path.abspath(__file__))


def _rel_glob(pattern):
    """Glob relative to this file's directory, returning setup-relative paths."""
    return sorted(
        os.path.relpath(p, HERE)
        for p in glob(os.path.join(HERE, pattern))
        if os.path.isfile(p)
    )


data_files = [
    ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
    ("share/" + package_name, ["package.xml"]),
    (
        "share/" + package_name + "/config",
        _rel_glob("config/*.yaml") + _rel_glob("config/*.yml"),
    ),
]
_suites = _rel_glob("config/suites/*.yaml")
if _suites:
    data_files.append(("share/" + package_name + "/config/suites", _suites))
data_files.append(("share/" + package_name + "/launch", _rel_glob("launch/*.py")))
_dds = _rel_glob("config/dds/*.xml")
if _dds:
    data_files.append(("share/" + package_name + "/config/dds", _dds))

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "tests"]),
    package_data={package_name: ["monitor/static/*"]},  # the bedside page (HTML/JS/CSS)
    data_files=data_files,
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="preterm-lung-sim developers",
    maintainer_email="dev@example.com",
    description="ROS 2 virtual patient simulating preterm infant lung mechanics",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "patient_node = preterm_lung_sim.nodes.patient_node:main",
            "cpap_controller_node = preterm_lung_sim.nodes.cpap_controller_node:main",
            "recorder_node = preterm_lung_sim.nodes.recorder_node:main",
            "replay_node = preterm_lung_sim.nodes.replay_node:main",
            "monitor_node = preterm_lung_sim.cli.monitor_cmds:node_main",
            "preterm-lung = preterm_lung_sim.cli.main:main",
            "trial = preterm_lung_sim.cli.trial_cmds:main",
            "none_controller = preterm_lung_sim.nodes.reference_controllers:none_main",
            "fixed_controller = preterm_lung_sim.nodes.reference_controllers:fixed_main",
            "threshold_controller = preterm_lung_sim.nodes.reference_controllers:threshold_main",
            "pi_controller = preterm_lung_sim.nodes.reference_controllers:pi_main",
            "policy_node = preterm_lung_sim.nodes.policy_node:main",
        ],
    },
)
