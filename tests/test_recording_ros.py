"""recorder_node / replay with real rclpy (skipped without ROS)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
std_msgs = pytest.importorskip("std_msgs.msg")
rosgraph_msgs = pytest.importorskip("rosgraph_msgs.msg")

from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from preterm_lung_sim.recording.bag_reader import open_bag  # noqa: E402
from preterm_lung_sim.recording.synthetic import write_synthetic_bag  # noqa: E402


def _spin_for(executor: SingleThreadedExecutor, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.01)


def test_record_and_replay(tmp_path: Path) -> None:
    from rclpy.parameter import Parameter

    from preterm_lung_sim.nodes.recorder_node import RecorderNode
    from preterm_lung_sim.nodes.replay_node import replay
    from preterm_lung_sim.recording.ros_types import subscription_qos

    rclpy.init()
    try:
        recorder = RecorderNode(
            parameter_overrides=[
                Parameter("record_path", value=str(tmp_path / "rec")),
                Parameter("topics", value=["flow", "/clock", "cpap_pressure"]),
            ]
        )
        pub_node = rclpy.create_node("test_pub")
        flow = pub_node.create_publisher(std_msgs.Float64, "/flow", 10)
        clock = pub_node.create_publisher(rosgraph_msgs.Clock, "/clock", subscription_qos("/clock"))
        cpap = pub_node.create_publisher(
            std_msgs.Float64, "/cpap_pressure", subscription_qos("/cpap_pressure")
        )
        ex = SingleThreadedExecutor()
        ex.add_node(recorder)
        ex.add_node(pub_node)
        cpap.publish(std_msgs.Float64(data=6.0))
        _spin_for(ex, 1.5)
        for i in range(1, 51):
            msg = rosgraph_msgs.Clock()
            msg.clock.sec, msg.clock.nanosec = 10 + i // 100, (i % 100) * 10_000_000
            clock.publish(msg)
            _spin_for(ex, 0.005)
            flow.publish(std_msgs.Float64(data=float(i)))
            _spin_for(ex, 0.01)
        _spin_for(ex, 0.5)
        recorder.writer.close()
        ex.shutdown()
        recorder.destroy_node()

        bag = open_bag(tmp_path / "rec")
        assert not bag.truncated
        flows = [(t, m.data) for _, t, m in bag.messages(["/flow"])]
        assert len(flows) >= 45
        exact = 0
        for t, value in flows:  # log time = latest /clock received (best effort, own queue)
            expected = 10 * 10**9 + int(value) * 10_000_000
            assert expected - 30_000_000 <= t <= expected
            exact += t == expected
        assert exact >= 0.8 * len(flows)
        assert [t for t, _ in flows] == sorted(t for t, _ in flows)
        assert [m.data for _, _, m in bag.messages(["/cpap_pressure"])] == [6.0]
        assert bag.qos_profiles["/cpap_pressure"][0]["durability"] == "transient_local"

        # replay a synthetic 2 s bag at 2x, check count and timing
        write_synthetic_bag(
            tmp_path / "syn",
            duration_s=2.0,
            rate_hz=50.0,
            floats=False,
            breaths=False,
            commands=False,
        )
        got: list[tuple[float, float]] = []  # (send time, simulated time)
        sub_node = rclpy.create_node("test_sub")
        sub_node.create_subscription(
            rosgraph_msgs.Clock,
            "/clock",
            lambda m, info: got.append(
                (info["source_timestamp"] * 1e-9, m.clock.sec + m.clock.nanosec * 1e-9)
            ),
            subscription_qos("/clock"),
        )
        sub_ex = SingleThreadedExecutor()
        sub_ex.add_node(sub_node)
        stop = threading.Event()
        th = threading.Thread(
            target=lambda: [sub_ex.spin_once(timeout_sec=0.01) for _ in iter(stop.is_set, True)]
        )
        th.start()
        play_node = rclpy.create_node("replay_node_test")
        try:
            count = replay(str(tmp_path / "syn"), rate=2.0, node=play_node)
            deadline = time.monotonic() + 3.0  # the last messages may still be in flight
            while len(got) < 100 and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            stop.set()
            th.join()
        assert count == 200  # 100 state + 100 clock
        assert len(got) >= 90
        wall, sim = got[-1][0] - got[0][0], got[-1][1] - got[0][1]
        assert sim > 1.7
        assert wall == pytest.approx(sim / 2.0, rel=0.05)
    finally:
        rclpy.try_shutdown()
