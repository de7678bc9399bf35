"""Helpers for the node tests (no tests here): executables, a test client, waits.

The patient and the controller run as real processes, started the way
``ros2 run preterm_lung_sim <exe>`` resolves them (the ament index entry and
``ros2_ws/install/preterm_lung_sim/lib/preterm_lung_sim/<exe>``).  The test
client is an rclpy node in the test process with its own :class:`rclpy.Context`
(so it does not interfere with other in-process rclpy users); it is spun from
the calling thread only (:meth:`RosClient.wait_for`), so no locking is needed.
"""

from __future__ import annotations

import math
import os
import subprocess
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from conftest import WS_INSTALL, ProcessGroup

PACKAGE = "preterm_lung_sim"
PREFIX = WS_INSTALL / PACKAGE


def executable(name: str, env: dict[str, str] | None = None) -> Path:
    """Resolve ``ros2 run preterm_lung_sim <name>`` as ros2cli does.

    The package prefix comes from the ament index (``AMENT_PREFIX_PATH`` entry
    holding ``share/ament_index/resource_index/packages/preterm_lung_sim``);
    the executable is ``<prefix>/lib/preterm_lung_sim/<name>``.
    """
    env = env if env is not None else dict(os.environ)
    for prefix in env.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        marker = Path(prefix) / "share/ament_index/resource_index/packages" / PACKAGE
        if prefix and marker.is_file():
            exe = Path(prefix) / "lib" / PACKAGE / name
            if exe.is_file() and os.access(exe, os.X_OK):
                return exe
    raise FileNotFoundError(f"{PACKAGE}/{name} not found through AMENT_PREFIX_PATH")


def write_params(path: Path, params: dict[str, Any], node: str = "/**") -> Path:
    """A ROS 2 parameter file with the flat ``group.field`` mapping given."""
    nested: dict[str, Any] = {}
    for name, value in params.items():
        parts = name.split(".")
        cur = nested
        for key in parts[:-1]:
            cur = cur.setdefault(key, {})
        cur[parts[-1]] = value
    path.write_text(yaml.safe_dump({node: {"ros__parameters": nested}}))
    return path


def start_node(pg: ProcessGroup, name: str, ros_args: list[str],
               log: Path | None = None) -> subprocess.Popen:
    """Start an installed executable with ``--ros-args ...`` in the process group."""
    out: Any = open(log, "w") if log is not None else subprocess.DEVNULL  # noqa: SIM115
    return pg.start([str(executable(name, pg.env)), "--ros-args", *ros_args],
                    stdout=out, stderr=subprocess.STDOUT)


@dataclass
class Received:
    """Messages of one subscription with their wall arrival times."""

    msgs: list[Any] = field(default_factory=list)
    wall: list[float] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.msgs)

    def __iter__(self) -> Iterator[Any]:
        return iter(self.msgs)

    def clear(self) -> None:
        self.msgs.clear()
        self.wall.clear()

    @property
    def last(self) -> Any:
        return self.msgs[-1] if self.msgs else None


def stamp_s(msg: Any) -> float:
    """header.stamp (or Clock.clock) in seconds."""
    st = msg.clock if hasattr(msg, "clock") else msg.header.stamp
    return st.sec + st.nanosec * 1e-9


def diag_values(msg: Any) -> dict[str, str]:
    """Key/values of the first status of a DiagnosticArray."""
    return {kv.key: kv.value for kv in msg.status[0].values} if msg.status else {}


class RosClient:
    """A test-side rclpy node in a private context."""

    def __init__(self, name: str = "node_test_client", namespace: str = "") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx, domain_id=int(os.environ["ROS_DOMAIN_ID"]))
        self.node = rclpy.create_node(name, namespace=namespace or None, context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._pubs: dict[str, Any] = {}

    def subscribe(self, topic: str, msg_type: Any, qos: Any,
                  on_msg: Callable[[Any], None] | None = None) -> Received:
        rec = Received()

        def callback(msg: Any) -> None:
            rec.msgs.append(msg)
            rec.wall.append(time.monotonic())
            if on_msg is not None:
                on_msg(msg)

        self.node.create_subscription(msg_type, topic, callback, qos)
        return rec

    def publish(self, topic: str, msg: Any, qos: Any) -> None:
        if topic not in self._pubs:
            self._pubs[topic] = self.node.create_publisher(type(msg), topic, qos)
        self._pubs[topic].publish(msg)

    def publish_float(self, topic: str, value: float) -> None:
        """Publish a command the way a controller does (latched command QoS)."""
        from std_msgs.msg import Float64

        from preterm_lung_sim.nodes import _qos

        self.publish(topic, Float64(data=value), _qos.COMMAND_QOS)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=min(0.05, max(0.0, end - time.monotonic())))

    def wait_for(self, predicate: Callable[[], bool], timeout: float, what: str,
                 proc: subprocess.Popen | None = None) -> None:
        """Spin until ``predicate()``; fail with ``what`` on timeout or if ``proc`` died."""
        end = time.monotonic() + timeout
        while not predicate():
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"process exited ({proc.returncode}) while waiting "
                                     f"for {what}")
            if time.monotonic() > end:
                raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
            self.executor.spin_once(timeout_sec=0.05)

    def call(self, srv_type: Any, name: str, request: Any, timeout: float = 20.0,
             proc: subprocess.Popen | None = None) -> Any:
        """Call a service once it is up; return the response."""
        client = self.node.create_client(srv_type, name)
        try:
            self.wait_for(client.service_is_ready, timeout, f"service {name}", proc)
            future = client.call_async(request)
            self.wait_for(future.done, timeout, f"response of {name}", proc)
            return future.result()
        finally:
            self.node.destroy_client(client)

    def pause(self, paused: bool, proc: subprocess.Popen | None = None,
              service: str = "pause") -> Any:
        from std_srvs.srv import SetBool

        resp = self.call(SetBool, service, SetBool.Request(data=paused), proc=proc)
        assert resp.success, resp.message
        return resp

    def set_params(self, node: str, **values: Any) -> list[Any]:
        """Call ``<node>/set_parameters``; return the SetParametersResult list."""
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rcl_interfaces.msg import ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        msgs = []
        for name, value in values.items():
            pv = ParameterValue()
            if isinstance(value, bool):
                pv.type, pv.bool_value = ParameterType.PARAMETER_BOOL, value
            elif isinstance(value, int):
                pv.type, pv.integer_value = ParameterType.PARAMETER_INTEGER, value
            elif isinstance(value, float):
                pv.type, pv.double_value = ParameterType.PARAMETER_DOUBLE, value
            else:
                pv.type, pv.string_value = ParameterType.PARAMETER_STRING, value
            msgs.append(ParameterMsg(name=name, value=pv))
        resp = self.call(SetParameters, f"{node}/set_parameters",
                         SetParameters.Request(parameters=msgs))
        return list(resp.results)

    def topic_types(self) -> dict[str, list[str]]:
        return dict(self.node.get_topic_names_and_types())

    def close(self) -> None:
        import rclpy

        self.executor.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def wait_exit(proc: subprocess.Popen, timeout: float) -> int:
    """Return code of ``proc`` within ``timeout`` (raises on timeout)."""
    return proc.wait(timeout=timeout)


def rel_diff(a: float, b: float) -> float:
    """|a - b| / |b| (inf for b = 0 and a != b)."""
    if a == b:
        return 0.0
    return abs(a - b) / abs(b) if b != 0 else math.inf
