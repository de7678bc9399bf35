"""A lockstep bed with a decision period N > 1 (issue 16) equals the in-process loop at the
same N: the same CPAP onset and the same TTF (one short bed, domain 223)."""

from __future__ import annotations

import re
import threading
from pathlib import Path

import pytest

from preterm_lung_sim.control import load_controller
from preterm_lung_sim.control.loop import run_policy, ttf_s
from preterm_lung_sim.trial.suite import parse_scenario

pytestmark = pytest.mark.ros

EVERY = 3


def test_bed_with_a_decision_period_equals_the_loop(ros_env: dict[str, str],
                                                    tmp_path: Path) -> None:
    from preterm_lung_sim.trial.bed import PACKAGE, Bed, BedConfig, ControllerSpec
    from preterm_lung_sim.trial.bed import package_executable as exe
    from preterm_lung_sim.trial.suite_run import score_result

    # high C_w: F_rec,EI < 0.9 after ~17 min, the threshold rule's 2 cmH2O then; fails ~20 min
    scen = parse_scenario({"name": "period", "table5": "s3", "horizon_h": 0.4,
                           "controller_parameters": {"cpap_pressure_cmh2o": 2.0}}, "test")
    loop = run_policy(load_controller("threshold", {"cpap_pressure_cmh2o": 2.0}), scen.resolved(),
                      "truth",
                      horizon_s=scen.horizon_s, decision_every_breaths=EVERY)
    onset = next(t for t, v in loop.cpap_commands if v > 0)
    assert ttf_s(loop) is not None  # the infant fails within the horizon

    config = BedConfig(env=ros_env, decision_every_breaths=EVERY)
    ctl = ControllerSpec.from_command("threshold", str(exe(PACKAGE, "threshold_controller")))
    bed = Bed(scen, ctl, tmp_path / "bed", 223, config, exe(PACKAGE, "patient_node"),
              threading.Event())
    result = bed.run()
    entry, _ = score_result(result, scen, config)
    assert result.lockstep and result.fault is None, result.fault
    assert "lockstep lost" not in " ".join(result.notes)
    assert (entry["cpap_onset_s"], entry["ttf_s"]) == (onset, ttf_s(loop))
    decided = re.search(r"breath (\d+) \(t = ([0-9.]+) s",
                        (tmp_path / "bed" / "controller.log").read_text())
    assert decided is not None and float(decided.group(2)) == pytest.approx(onset)
    assert int(decided.group(1)) % EVERY == EVERY - 1  # on a decision breath
