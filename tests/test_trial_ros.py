"""Controller trials over DDS: real patient and controller processes, one domain per bed.

Each test runs ``preterm-lung trial`` as a user would (its own process group)
on one short ``smoke`` scenario.  Beds use ROS_DOMAIN_IDs 190-199 (this
helper's range), every test its own slice, so a crashed controller's stale
DDS participant cannot be mistaken for the next test's controller.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import REPO, ProcessGroup

pytestmark = pytest.mark.ros

CLI = REPO / ".venv" / "bin" / "preterm-lung"
SCENARIO = "high_cw_s11"  # fails at ~0.30 h without CPAP; F_rec,EI < 0.9 at ~988 s


def trial(ros_env: dict[str, str], out: Path, args: list[str], base_domain: int,
          span: int = 2, timeout: float = 300.0) -> tuple[subprocess.CompletedProcess[str],
                                                          dict[str, Any]]:
    cmd = [str(CLI), "trial", *args, "--out", str(out), "--no-progress",
           "--base-domain-id", str(base_domain), "--domain-span", str(span)]
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        stdout, stderr = proc.communicate(timeout=timeout)
    done = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    assert (out / "scorecard.json").is_file(), stderr
    return done, json.loads((out / "scorecard.json").read_text())


def results(card: dict[str, Any], scenario: str = SCENARIO) -> dict[str, dict[str, Any]]:
    return next(r for r in card["scenarios"] if r["name"] == scenario)["results"]


def batch_reference(policy: str, horizon_s: float) -> tuple[float | None, list[Any]]:
    """The same scenario in-process (no ROS), the policy closed breath by breath."""
    from preterm_lung_sim.control.loop import run_policy
    from preterm_lung_sim.control.policies import make_policy
    from preterm_lung_sim.trial.suite import load_suite

    scen = next(s for s in load_suite("smoke").scenarios if s.name == SCENARIO)
    result = run_policy(make_policy(policy), scen.resolved(), horizon_s=horizon_s)
    return result.outcome.ttf_s, result.cpap_commands


@pytest.mark.slow
def test_reference_controllers_and_deterministic_rerun(ros_env: dict[str, str],
                                                       tmp_path: Path) -> None:
    args = ["--ros-run", "preterm_lung_sim", "threshold_controller", "--suite", "smoke",
            "--scenarios", SCENARIO, "--max-horizon-h", "0.35"]
    run1, card = trial(ros_env, tmp_path / "a", [*args, "--references", "none,fixed,pi"], 190,
                       span=4)
    assert run1.returncode == 0, run1.stderr
    res = results(card)
    assert set(res) == {"threshold", "none", "fixed", "pi"}  # --ros-run of a reference
    horizon = 0.35 * 3600.0
    for label, r in res.items():
        assert r["status"] in ("failed", "censored"), (label, r)
        assert r["lockstep"] and r["fault"] is None and r["rejected_commands"] == 0
        ttf, cmds = batch_reference(label, horizon)
        assert r["ttf_s"] == ttf, label  # lockstep over DDS == the in-process loop
        onset = next((t for t, v in cmds if v > 0), None)
        assert r["cpap_onset_s"] == pytest.approx(onset, abs=1e-6) if onset else \
            r["cpap_onset_s"] is None, label
        assert r["commands_applied"] == len(cmds), label
    assert res["none"]["status"] == "failed"
    assert res["threshold"]["status"] == "censored"
    assert res["threshold"]["f_rec_ei_at_onset"] < 0.9
    assert 0.0 <= res["threshold"]["reaction_time_s"] <= 0.011
    assert res["threshold"]["time_gained_vs_none"]["kind"] == "at_least"
    assert res["fixed"]["cpap_onset_s"] == pytest.approx(1.0, abs=0.2)  # end of breath 0
    assert res["pi"]["cpap_max_cmh2o"] <= 8.0
    assert (tmp_path / "a" / "beds" / SCENARIO / "none" / "bag" / "metadata.yaml").is_file()
    html = (tmp_path / "a" / "report.html").read_text()
    assert "data:image/png;base64," in html and "none" in html
    # the same trial again: identical scorecard apart from the wall-clock section
    from preterm_lung_sim.trial.suite_run import deterministic_part

    run2, card2 = trial(ros_env, tmp_path / "b", [*args, "--references", "none,fixed,pi"], 194,
                        span=4)
    assert run2.returncode == 0, run2.stderr
    assert json.dumps(deterministic_part(card), sort_keys=True) == \
        json.dumps(deterministic_part(card2), sort_keys=True)


@pytest.mark.slow
def test_example_controller_with_default_qos(ros_env: dict[str, str], tmp_path: Path) -> None:
    """examples/minimal_cpap_controller.py unmodified (default QoS, no acks): free-running."""
    example = REPO / "examples" / "minimal_cpap_controller.py"
    run, card = trial(ros_env, tmp_path / "ex", [
        "--controller", f"{sys.executable} {example}", "--suite", "smoke",
        "--scenarios", SCENARIO, "--max-horizon-h", "0.33", "--references", "",
        "--mode", "free", "--rtf", "100"], 198, span=1)
    assert run.returncode == 0, run.stderr
    r = results(card)["minimal_cpap_controller"]
    assert r["fault"] is None and not r["lockstep"]
    assert r["cpap_onset_s"] is not None and r["cpap_max_cmh2o"] == 5.0
    assert r["f_rec_ei_at_onset"] < 0.9
    assert r["reaction_time_s"] is not None and r["reaction_time_s"] >= 0.0
    assert r["reaction_latency_wall_s"] == pytest.approx(r["reaction_time_s"] / 100.0, abs=1e-4)
    assert r["status"] == "censored"  # CPAP in time: no failure at 0.33 h (none: 0.30 h)
    assert card["mode"]["mode"] == "free" and card["mode"]["real_time_factor"] == 100.0


def test_device_realism_delay_and_rise(ros_env: dict[str, str], tmp_path: Path) -> None:
    """Beyond the paper: commands 10 s late and a first-order CPAP rise (lockstep kept)."""
    run, card = trial(ros_env, tmp_path / "dev", [
        "--ros-run", "preterm_lung_sim", "threshold_controller", "--suite", "smoke",
        "--scenarios", SCENARIO, "--max-horizon-h", "0.3", "--references", "",
        "--command-delay-s", "10", "--cpap-rise-time-s", "30"], 199, span=1)
    assert run.returncode == 0, run.stderr
    r = results(card)["threshold"]
    assert r["lockstep"] and r["fault"] is None
    assert card["mode"]["device"]["command_delay_s"] == 10.0
    assert r["reaction_time_s"] == pytest.approx(10.0, abs=0.011)  # one delay, in lockstep
    assert 0.0 < r["cpap_max_cmh2o"] <= 5.0 and r["command_changes"] > 5  # the rise, per breath
    assert r["cpap_mean_cmh2o"] < 5.0 * (1080 - r["cpap_onset_s"]) / 1080


CRASHER = '''
import math, os, sys
from preterm_lung_sim.nodes.lockstep import LockstepController, run_controller


class Crasher(LockstepController):
    def on_breath(self, msg):
        if msg.breath_index >= 5:
            self.publish_cpap(math.nan)      # flood: rejected by the patient
        if msg.breath_index >= 200:
            os._exit(3)                       # crash mid-run


sys.exit(run_controller(lambda: Crasher("crasher"), sys.argv[1:], "crasher"))
'''


def test_crashing_and_flooding_controller(ros_env: dict[str, str], tmp_path: Path) -> None:
    script = tmp_path / "crasher.py"
    script.write_text(CRASHER)
    run, card = trial(ros_env, tmp_path / "crash", [
        "--controller", f"{sys.executable} {script}", "--suite", "smoke",
        "--scenarios", SCENARIO, "--max-horizon-h", "0.1", "--references", "none"], 196)
    assert run.returncode == 0, run.stderr
    res = results(card)
    bad = res["crasher"]
    assert bad["status"] == "fault"
    assert bad["fault"]["kind"] == "controller_exited"
    assert "exit code 3" in bad["fault"]["detail"]
    assert 150.0 <= bad["fault"]["sim_time_s"] <= 360.0
    assert bad["rejected_commands"] >= 100 and bad["first_rejection_s"] == pytest.approx(
        6.0, abs=1.5)
    assert res["none"]["status"] == "censored"  # the trial went on
    assert card["overall"]["crasher"]["faults"] == 1
    assert card["faults"][0]["controller"] == "crasher"
    assert "controller_exited" in (tmp_path / "crash" / "report.md").read_text()
    assert "fault: high_cw_s11/crasher" in run.stdout


def test_controller_that_never_starts(ros_env: dict[str, str], tmp_path: Path) -> None:
    run, card = trial(ros_env, tmp_path / "hang", [
        "--controller", f"{sys.executable} -c 'import time; time.sleep(600)'", "--label", "hang",
        "--suite", "smoke", "--scenarios", SCENARIO,
        "--max-horizon-h", "0.02", "--references", "none", "--start-timeout-s", "15"], 192)
    assert run.returncode == 0, run.stderr
    res = results(card)
    assert res["hang"]["status"] == "fault"
    assert res["hang"]["fault"]["kind"] == "controller_not_ready"
    assert "never became ready" in res["hang"]["fault"]["detail"]
    assert res["none"]["status"] == "censored"
    run, card = trial(ros_env, tmp_path / "missing", [
        "--controller", str(tmp_path / "no_such_controller"), "--suite", "smoke",
        "--scenarios", SCENARIO, "--max-horizon-h", "0.02", "--references", ""], 192)
    assert run.returncode == 0, run.stderr
    fault = results(card)["no_such_controller"]["fault"]
    assert fault["kind"] == "controller_not_started" and "cannot start" in fault["detail"]


def _alive(pid: int) -> bool:
    """A live (not zombie) process."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def test_ctrl_c_stops_everything_and_writes_the_report(ros_env: dict[str, str],
                                                       tmp_path: Path) -> None:
    out = tmp_path / "int"
    cmd = [str(CLI), "trial", "--ros-run", "preterm_lung_sim", "threshold_controller",
           "--suite", "smoke", "--references", "none", "--mode", "free", "--rtf", "10",
           "--out", str(out), "--no-progress", "--base-domain-id", "194", "--domain-span", "2"]
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        logs = [out / "beds" / SCENARIO / c / "patient.log" for c in ("threshold", "none")]
        end = time.monotonic() + 120
        while not all(p.is_file() and "running at" in p.read_text() for p in logs):
            assert proc.poll() is None and time.monotonic() < end, "beds did not start"
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGINT)
        _, stderr = proc.communicate(timeout=60)
        assert proc.returncode == 130, stderr
    card = json.loads((out / "scorecard.json").read_text())
    assert card["timing"]["interrupted"]
    statuses = {label: r["status"] for row in card["scenarios"]
                for label, r in row["results"].items()}
    assert set(statuses.values()) <= {"interrupted", "not_run"}
    assert (out / "report.html").is_file()
    assert "INTERRUPTED" in (out / "report.md").read_text()
    pids = [pid for bed in card["timing"]["beds"] for pid in bed["pids"]]
    assert len(pids) == 4  # two beds: patient + controller each
    assert [pid for pid in pids if _alive(pid)] == []  # every process the trial started
