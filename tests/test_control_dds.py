"""One controller class, in process and over DDS (policy_node, lockstep): the same commands
and the same TTF.  Runs ``preterm-lung trial`` on one short smoke scenario (domains 214-215)."""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
from pathlib import Path

import pytest
from conftest import REPO, WS_INSTALL, ProcessGroup

pytestmark = pytest.mark.ros

CLI = REPO / ".venv" / "bin" / "preterm-lung"
POLICY_NODE = WS_INSTALL / "preterm_lung_sim" / "lib" / "preterm_lung_sim" / "policy_node"
SCENARIO = "high_cw_s11"
HORIZON_H = 0.3

USER = '''
from preterm_lung_sim.control import Command

class StepDown:
    """CPAP 6 once F_rec,EI < 0.95, then 1 cmH2O less every 30 breaths down to 4;
    the larynx braked (R_u,m 40) on the first breath."""
    PARAMETERS = {"start_cmh2o": (6.0, 0.0, 30.0, False)}

    def __init__(self, start_cmh2o=6.0):
        self.start = start_cmh2o

    def reset(self, context):
        self.level, self.on_at, self.n = None, None, 0

    def decide(self, obs):
        self.n += 1
        if self.n == 1:
            return Command(larynx_resistance_cmh2o_s_l=40.0)
        if self.level is None:
            if obs["f_rec_ei"] < 0.95:
                self.level, self.on_at = self.start, self.n
                return self.level
            return None
        if self.level > 4.0 and (self.n - self.on_at) % 30 == 0:
            self.level -= 1.0
            return self.level
        return None
'''


def test_policy_class_in_process_equals_policy_node_over_dds(ros_env: dict[str, str],
                                                             tmp_path: Path) -> None:
    from preterm_lung_sim.control import load_controller
    from preterm_lung_sim.control.loop import run_policy
    from preterm_lung_sim.trial.suite import load_suite

    assert POLICY_NODE.is_file(), "policy_node is not installed (scripts/setup.sh)"
    pkg = tmp_path / "lib" / "my_ctl"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text(textwrap.dedent(USER))
    env = {**ros_env, "PYTHONPATH": f"{tmp_path / 'lib'}{os.pathsep}"
                                    f"{ros_env.get('PYTHONPATH', '')}"}
    out = tmp_path / "trial"
    cmd = [str(CLI), "trial", "--controller",
           f"{POLICY_NODE} --ros-args -p policy:=my_ctl:StepDown -p policy_params:=start_cmh2o=6",
           "--label", "stepdown", "--suite", "smoke", "--scenarios", SCENARIO,
           "--max-horizon-h", str(HORIZON_H), "--references", "", "--out", str(out),
           "--no-progress", "--base-domain-id", "214", "--domain-span", "2"]
    with ProcessGroup(env=env) as pg:
        proc = pg.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    card = json.loads((out / "scorecard.json").read_text())
    over_dds = next(r for r in card["scenarios"] if r["name"] == SCENARIO)["results"]["stepdown"]
    assert over_dds["lockstep"] and over_dds["fault"] is None

    import sys
    sys.path.insert(0, str(tmp_path / "lib"))
    try:
        ctl = load_controller("my_ctl:StepDown", "start_cmh2o=6")
    finally:
        sys.path.remove(str(tmp_path / "lib"))
    scen = next(s for s in load_suite("smoke").scenarios if s.name == SCENARIO)
    local = run_policy(ctl, scen.resolved(), horizon_s=HORIZON_H * 3600.0)
    cpap = local.cpap_commands
    assert len(cpap) >= 3  # on, and stepped down at least twice within the horizon
    assert over_dds["ttf_s"] == local.outcome.ttf_s
    assert over_dds["commands_applied"] == len(local.commands)
    assert over_dds["cpap_onset_s"] == pytest.approx(cpap[0][0], abs=1e-6)
    assert over_dds["cpap_max_cmh2o"] == 6.0
    span = local.outcome.ttf_s or HORIZON_H * 3600.0
    from preterm_lung_sim.trial.population import pressure_endpoints

    ptp = pressure_endpoints(cpap, 0.0, span)["pressure_time_product_cmh2o_h"]
    assert over_dds["pressure_time_product_cmh2o_h"] == pytest.approx(ptp, abs=1e-4)


def test_policy_node_bad_parameter_is_one_line(ros_env: dict[str, str]) -> None:
    done = subprocess.run([str(POLICY_NODE), "--ros-args", "-p", "policy:=threshold",
                           "-p", "policy_params:=trigger_frec=3"], env=ros_env,
                          capture_output=True, text=True, timeout=60, check=False)
    assert done.returncode == 2
    assert "'trigger_frec' = 3 is outside the allowed range (0, 1]" in done.stderr
    assert "Traceback" not in done.stderr


def _suite_trial(env: dict[str, str], out: Path, who: list[str], extra: list[str],
                 base_domain: int) -> dict:
    cmd = [str(CLI), "trial", *who, "--suite", "smoke", "--scenarios", SCENARIO,
           "--max-horizon-h", str(HORIZON_H), "--references", "", "--out", str(out),
           "--no-progress", "--base-domain-id", str(base_domain), "--domain-span", "1", *extra]
    with ProcessGroup(env=env) as pg:
        proc = pg.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 0, stderr
    card = json.loads((out / "scorecard.json").read_text())
    return next(r for r in card["scenarios"] if r["name"] == SCENARIO)["results"]


def test_device_policy_in_process_equals_over_dds(ros_env: dict[str, str],
                                                  tmp_path: Path) -> None:
    """observation device: the sensor node over DDS = sensors.Device in process, so a
    device controller gives the same commands and TTF both ways (seeded noise and leak)."""
    from preterm_lung_sim.control import load_controller
    from preterm_lung_sim.control.loop import run_policy
    from preterm_lung_sim.trial.suite import load_suite

    params = "fraction=0.97,baseline_breaths=30,window_breaths=10"
    res = _suite_trial(ros_env, tmp_path / "dev", [
        "--controller", f"{POLICY_NODE} --ros-args -p policy:=vt_drop "
                        f"-p policy_params:={params} -p observation:=device",
        "--label", "vt_drop_dev"], ["--observation", "device", "--noise-seed", "7"], 216)
    over_dds = res["vt_drop_dev"]
    assert over_dds["lockstep"] and over_dds["fault"] is None, over_dds
    scen = next(s for s in load_suite("smoke").scenarios if s.name == SCENARIO)
    local = run_policy(load_controller("vt_drop", params), scen.resolved(), "device", seed=7,
                       horizon_s=HORIZON_H * 3600.0)
    assert local.cpap_commands, "the rule should fire within the horizon"
    assert over_dds["ttf_s"] == local.outcome.ttf_s
    assert over_dds["commands_applied"] == len(local.commands)
    assert over_dds["cpap_onset_s"] == pytest.approx(local.cpap_commands[0][0], abs=1e-6)


def test_truth_reader_in_a_device_trial_is_a_fault(ros_env: dict[str, str],
                                                   tmp_path: Path) -> None:
    res = _suite_trial(ros_env, tmp_path / "cheat",
                       ["--ros-run", "preterm_lung_sim", "threshold_controller"],
                       ["--observation", "device"], 217)
    entry = res["threshold"]
    assert entry["status"] == "fault"
    assert entry["fault"]["kind"] == "controller_reads_truth"
    assert "subscribes to breath" in entry["fault"]["detail"]


def test_plain_rclpy_device_controller_equals_its_class(ros_env: dict[str, str],
                                                        tmp_path: Path) -> None:
    """examples/device_cpap_controller.py (plain rclpy, device_breath only) = the vt_drop
    class with the same rule in process: same TTF and commands."""
    from preterm_lung_sim.control import load_controller
    from preterm_lung_sim.control.loop import run_policy
    from preterm_lung_sim.trial.suite import load_suite

    example = REPO / "examples" / "device_cpap_controller.py"
    res = _suite_trial(ros_env, tmp_path / "ex", [
        "--controller", f"{REPO / '.venv' / 'bin' / 'python'} {example}", "--label", "example"],
        ["--observation", "device", "--noise-seed", "3", "--max-horizon-h", "0.3"], 218)
    over_dds = res["example"]
    assert over_dds["lockstep"] and over_dds["fault"] is None, over_dds
    scen = next(s for s in load_suite("smoke").scenarios if s.name == SCENARIO)
    ctl = load_controller("vt_drop", "fraction=0.85,baseline_breaths=60,window_breaths=20")
    local = run_policy(ctl, scen.resolved(), "device", seed=3, horizon_s=HORIZON_H * 3600.0)
    assert over_dds["ttf_s"] == local.outcome.ttf_s
    assert over_dds["commands_applied"] == len(local.commands)
    if local.cpap_commands:
        assert over_dds["cpap_onset_s"] == pytest.approx(local.cpap_commands[0][0], abs=1e-6)


POPULATION = """\
/**:
  ros__parameters:
    cohort: {patients: 2, seed: 5, sampler: sobol, max_hours: 0.3}
    arms:
      infant: {scenario: s3, variant: constant}
    distributions:
      chest_wall.d_w_cmh2o: {type: uniform, low: 0.4, high: 0.6}
      breathing.a_mus_cmh2o: {type: uniform, low: 1.6, high: 2.1}
"""


def test_ros_arm_of_a_population_trial_equals_the_class(ros_env: dict[str, str],
                                                        tmp_path: Path) -> None:
    """--cohort with --controller: one bed per infant on the Dask worker; the policy_node arm
    and the same class as an in-process reference give the same TTF per infant."""
    import pandas as pd

    cohort = tmp_path / "pop2.yaml"
    cohort.write_text(POPULATION)
    out = tmp_path / "pop"
    cmd = [str(CLI), "trial", "--cohort", str(cohort), "--controller",
           f"{POLICY_NODE} --ros-args -p policy:=threshold -p policy_params:=trigger_frec=0.95",
           "--label", "thr_ros", "--references", "none", "--out", str(out), "--workers", "1",
           "--base-domain-id", "219", "--domain-span", "1", "--no-progress"]
    with ProcessGroup(env=ros_env) as pg:
        proc = pg.start(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        _, stderr = proc.communicate(timeout=400)
    assert proc.returncode == 0, stderr
    rows = pd.read_parquet(out / "results.parquet")
    ros = rows[rows["arm"] == "thr_ros"].set_index("sample_index")
    assert (ros["status"] == "ok").all(), ros["message"].tolist()
    assert (out / "beds" / "thr_ros" / "0" / "bag").is_dir()

    from preterm_lung_sim.cohort.spec import load_cohort
    from preterm_lung_sim.control import load_controller
    from preterm_lung_sim.trial.population import (
        ArmSpec,
        make_population,
        plan,
        run_population_batch,
    )

    spec = make_population(load_cohort(cohort), [ArmSpec(
        "thr", "threshold", (("trigger_frec", 0.95),))])
    assert load_controller("threshold", "trigger_frec=0.95")
    local = pd.DataFrame(run_population_batch(next(plan(spec, set(), 2)))).set_index(
        "sample_index")
    assert ros["cpap_start_s"].notna().any()  # the rule fired
    for s in local.index:
        assert ros.loc[s, "failed"] == local.loc[s, "failed"], s
        assert ros.loc[s, "observed_s"] == pytest.approx(local.loc[s, "observed_s"], abs=1e-6)
        assert ros.loc[s, "cpap_start_s"] == pytest.approx(local.loc[s, "cpap_start_s"],
                                                           abs=1e-6, nan_ok=True)
