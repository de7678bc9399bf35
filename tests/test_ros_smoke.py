"""Localhost-only DDS smoke test: preterm_lung_msgs over Fast DDS between processes.

Also exercises conftest.ProcessGroup teardown.
"""
import subprocess
import sys
import time

import pytest
from conftest import REPO, VENV_PY, ProcessGroup

TALKER = r"""
import rclpy, preterm_lung_msgs.msg as m
rclpy.init()
n = rclpy.create_node("smoke_talker")
pub = n.create_publisher(m.RespiratoryState, "smoke_state", 10)
i = 0
def tick():
    global i
    msg = m.RespiratoryState(); msg.breath_index = i; msg.volume_ml = 12.5
    pub.publish(msg); i += 1
n.create_timer(0.05, tick)
print("talker up", flush=True)
try:
    rclpy.spin(n)
except KeyboardInterrupt:
    pass
"""

LISTENER = r"""
import sys, rclpy, preterm_lung_msgs.msg as m
rclpy.init()
n = rclpy.create_node("smoke_listener")
got = []
n.create_subscription(m.RespiratoryState, "smoke_state", lambda msg: got.append(msg), 10)
import time
t0 = time.monotonic()
while not got and time.monotonic() - t0 < 30:
    rclpy.spin_once(n, timeout_sec=0.1)
print("received", len(got), got[0].volume_ml if got else None, flush=True)
sys.exit(0 if got and got[0].volume_ml == 12.5 else 1)
"""


@pytest.mark.parametrize("profile", [False, True], ids=["default", "fastdds_localhost_xml"])
def test_pubsub_between_processes(ros_env, profile):
    env = dict(ros_env)
    if profile:
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(REPO / "config/dds/fastdds_localhost.xml")
    with ProcessGroup(env=env) as pg:
        talker = pg.start([str(VENV_PY), "-c", TALKER], stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True)
        listener = pg.start([str(VENV_PY), "-c", LISTENER], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
        out, err = listener.communicate(timeout=60)
        assert listener.returncode == 0, (out, err)
        assert "received" in out
        assert talker.poll() is None  # still spinning; ProcessGroup stops it
    assert talker.poll() is not None


def test_process_group_kills_stubborn_children(ros_env):
    # A process ignoring SIGINT with a child: both must be gone after exit.
    code = ("import signal, subprocess, sys, time\n"
            "signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "c = subprocess.Popen([sys.executable, '-c', "
            "'import signal,time; signal.signal(signal.SIGINT, signal.SIG_IGN); "
            "time.sleep(600)'])\n"
            "print(c.pid, flush=True)\n"
            "time.sleep(600)\n")
    t0 = time.monotonic()
    with ProcessGroup(env=ros_env, sigint_timeout=1.0) as pg:
        p = pg.start([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        child_pid = int(p.stdout.readline())
    assert p.poll() is not None
    assert time.monotonic() - t0 < 20
    # child was in the same process group, so SIGKILL reached it too
    for _ in range(50):
        try:
            with open(f"/proc/{child_pid}/status") as f:
                state = next(ln for ln in f if ln.startswith("State:"))
            if "Z" in state:
                break
        except FileNotFoundError:
            break
        time.sleep(0.1)
    else:
        pytest.fail(f"child {child_pid} still alive")
