"""Shared pytest helpers for preterm-lung-sim.

Network rule: every ROS process started by a test must use
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and an explicit ``ROS_DOMAIN_ID``.
This module enforces both for the pytest process itself at import time (so
in-process rclpy obeys) and provides:

* ``REPO``, ``WS_INSTALL``, ``DOMAIN_ID`` -- constants;
* ``ros_env`` -- session fixture: dict of environment variables for
  subprocesses (inherits os.environ + the ROS workspace overlay, LOCALHOST
  discovery, the session's ROS_DOMAIN_ID, PYTHONUNBUFFERED=1);
* ``ProcessGroup`` -- context manager starting subprocesses in their own
  session and tearing the whole process group down on exit
  (SIGINT, wait, then SIGKILL); ``process_group`` is a fixture yielding one.

Run the suite through ``scripts/with_ros_env`` (``make test`` does): the
dynamic loader needs the workspace's LD_LIBRARY_PATH at process start for
in-process rclpy to use preterm_lung_msgs.  ``ros_env`` works either way.

Test modules can ``from conftest import ProcessGroup, REPO, WS_INSTALL``.
"""
from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path
from typing import Self

import pytest

REPO = Path(__file__).resolve().parent.parent
WS_INSTALL = REPO / "ros2_ws" / "install"
VENV_PY = REPO / ".venv" / "bin" / "python"

# Unique-ish per session, valid for Fast DDS (0..232); 100..200 keeps clear of
# the 1..100 range scripts/ros_env.sh picks for interactive shells.
DOMAIN_ID = int(os.environ.get("PRETERM_TEST_DOMAIN_ID", 100 + os.getpid() % 101))

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
os.environ.setdefault("PYTHONUNBUFFERED", "1")


def _overlay_env() -> dict[str, str]:
    """os.environ, plus scripts/ros_env.sh sourced if the overlay is missing."""
    env = dict(os.environ)
    if str(WS_INSTALL) in env.get("AMENT_PREFIX_PATH", ""):
        return env
    script = REPO / "scripts" / "ros_env.sh"
    if not script.exists():
        return env
    try:
        out = subprocess.run(
            ["bash", "-c", f'source "{script}" >/dev/null 2>&1; env -0'],
            env=env, capture_output=True, check=True, timeout=30,
        ).stdout
    except (subprocess.SubprocessError, OSError):
        return env
    for item in out.split(b"\0"):
        if b"=" in item:
            k, _, v = item.partition(b"=")
            env[k.decode()] = v.decode(errors="replace")
    return env


@pytest.fixture(scope="session")
def ros_env() -> dict[str, str]:
    env = _overlay_env()
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["ROS_DOMAIN_ID"] = str(DOMAIN_ID)
    env["PYTHONUNBUFFERED"] = "1"
    return env


class ProcessGroup:
    """Start subprocesses, each in a new session; kill their groups on exit.

    >>> with ProcessGroup(env=ros_env) as pg:
    ...     p = pg.start([str(VENV_PY), "-m", "preterm_lung_sim.nodes.patient_node"])
    """

    def __init__(self, env: dict[str, str] | None = None, sigint_timeout: float = 10.0,
                 kill_timeout: float = 5.0):
        self.env = env
        self.sigint_timeout = sigint_timeout
        self.kill_timeout = kill_timeout
        self.procs: list[subprocess.Popen] = []

    def start(self, cmd, **kwargs) -> subprocess.Popen:
        kwargs.setdefault("env", self.env)
        kwargs.setdefault("cwd", str(REPO))
        kwargs["start_new_session"] = True
        env = kwargs["env"]
        if env is not None and (env.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST"
                                or not env.get("ROS_DOMAIN_ID")):
            raise ValueError("ROS subprocess env must set ROS_AUTOMATIC_DISCOVERY_RANGE="
                             "LOCALHOST and ROS_DOMAIN_ID (use the ros_env fixture)")
        p = subprocess.Popen(cmd, **kwargs)
        self.procs.append(p)
        return p

    @staticmethod
    def _signal_group(p: subprocess.Popen, sig: int) -> None:
        try:
            os.killpg(p.pid, sig)  # pgid == pid thanks to start_new_session
        except (ProcessLookupError, PermissionError):
            pass

    def stop(self) -> None:
        for p in self.procs:
            self._signal_group(p, signal.SIGINT)
        deadline = time.monotonic() + self.sigint_timeout
        for p in self.procs:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        # Kill whatever is left in each group (the leader or its children).
        for p in self.procs:
            self._signal_group(p, signal.SIGKILL)
        for p in self.procs:
            try:
                p.wait(timeout=self.kill_timeout)
            except subprocess.TimeoutExpired:
                pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


@pytest.fixture
def process_group(ros_env):
    with ProcessGroup(env=ros_env) as pg:
        yield pg


class BackgroundNode:
    """An rclpy node in its own context, spun by a daemon thread (test clients).

    Subclasses create their subscriptions on ``self.node`` and then call
    :meth:`start`; :meth:`close` stops the thread and shuts the context down.
    """

    def __init__(self, name: str) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set():
            self.executor.spin_once(timeout_sec=0.05)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


_ROS_MODULES = ("test_node_", "test_ros_", "test_recording_ros", "test_recording_node",
                "test_trial")


#: Whole modules that run long simulations or process pools (``make test`` runs them).
_SLOW_MODULES = ("test_cohort_dask", "test_model_later_code", "test_paper_", "test_fit_")


#: ROS modules that run patients, controllers or clients over DDS: ``make test`` runs
#: them one at a time on one xdist worker (one group); the other ``ros`` modules only
#: start the CLI in the ROS environment and run beside them, a module per group.
#: (The population-trial modules run in-process policies on Dask: their own groups.)
_DDS_MODULES = ("test_node_", "test_ros_", "test_recording_ros", "test_recording_node",
                "test_trial.py", "test_trial_ros", "test_trial_readme", "test_control_dds",
                "test_monitor_browser", "test_parity", "test_faults_node", "test_faults_record",
                "test_layout")


def pytest_collection_modifyitems(config, items) -> None:
    """Mark every test that starts DDS or ROS processes ``ros`` (``make test-fast`` skips
    them): by module, or because it uses the ``ros_env`` / ``process_group`` fixtures;
    the long-running modules ``slow``; and each ``ros`` test's xdist group (``dds`` for
    the DDS modules, else its module) for ``make test``'s ``--dist loadgroup``."""
    for item in items:
        module = item.path.name if hasattr(item, "path") else ""
        uses_ros = {"ros_env", "process_group"} & set(getattr(item, "fixturenames", ()))
        if module.startswith(_ROS_MODULES) or uses_ros:
            item.add_marker(pytest.mark.ros)
            group = "dds" if module.startswith(_DDS_MODULES) else module
            item.add_marker(pytest.mark.xdist_group(group))
        if module.startswith(_SLOW_MODULES):
            item.add_marker(pytest.mark.slow)
