"""``make demo`` end to end, capped at a few simulated minutes (the full run is ~30 s)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from conftest import VENV_PY, ProcessGroup


def test_demo_runs_two_processes_and_records(ros_env: dict[str, str], tmp_path: Path) -> None:
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start([str(VENV_PY), "-m", "preterm_lung_sim.tools.demo",
                         "--max-sim-hours", "0.02", "--bags", str(tmp_path), "--no-plots",
                         "--no-trial"],
                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out
    assert "ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in out
    assert "outcome         no failure within 0.02 simulated hours" in out
    assert "exit codes      patient 0, controller 0" in out
    assert "real-time factor" in out
    (bag,) = [p for p in tmp_path.iterdir() if p.is_dir() and p.name.startswith("demo-")]
    assert (bag / "metadata.yaml").is_file()
    assert str(bag) in out
