"""Closed loop over DDS: patient_node + cpap_controller_node reproduce Table 5 s11/s13.

Two processes, as ``ros2 run`` starts them: the patient with the scenario's
parameters but *without* the core's built-in CPAP trigger
(``interventions.cpap_trigger_f_rec: 0``), and the controller applying
5 cmH2O once F_rec,EI < ``trigger_frec``.  The time to failure must be within
2% of the in-process run of the same Table 5 cell with the built-in trigger
(``Patient(scenario_params(TABLE5[s], 'constant')).run(...)``, what the batch
CLI does).

The controller reacts in wall time, so at real_time_factor r a reaction
latency L delays CPAP by r * L simulated seconds (measured on 2 loaded cores:
~0.05 s at r = 100, 0.3-0.8 s at r = 0, i.e. ~250x).  The TTF of these cells
is steep in that delay (in-process: -0.2% at 0.5 s, -0.6% at 0.7 s, -2% at
1 s), so the tests run at r = 100 (s11 ~25 s wall, s13 ~55 s wall, marked slow),
which kept the delay at 0.05-0.65 s even with a load average of 6 on 2 cores;
``make demo`` runs s11 at r = 0.
"""

from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
from conftest import ProcessGroup
from test_node_support import RosClient, diag_values, start_node, write_params

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics  # noqa: E402
from preterm_lung_sim.model.params import to_flat_dict  # noqa: E402
from preterm_lung_sim.model.patient import Patient  # noqa: E402
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402

START_TIMEOUT = 90.0


def reference(name: str) -> tuple[float, float, int]:
    """In-process TTF (s), CPAP onset (end of the trigger breath, s), breaths."""
    patient = Patient(scenario_params(TABLE5[name], "constant"))
    metrics = patient.run(max_hours=30.0)
    assert patient.failed, f"{name} did not fail in 30 h"
    from preterm_lung_sim.model import breath_loop as bl

    on = metrics[metrics[:, bl.M_PAO] > 0.0]
    onset = float(on[0, bl.M_START]) if len(on) else float("nan")
    return float(patient.failure_time_s or 0.0), onset, len(metrics)


@pytest.mark.parametrize("name,rtf", [
    ("s11", 100.0),
    pytest.param("s13", 100.0, marks=pytest.mark.slow),  # ~55 s wall
])
def test_closed_loop_reproduces_table5(ros_env: dict[str, str], tmp_path: Path,
                                       name: str, rtf: float) -> None:
    scenario = TABLE5[name]
    ref_ttf, ref_onset, ref_breaths = reference(name)
    params = to_flat_dict(scenario_params(scenario, "constant",
                                          {"interventions": {"cpap_trigger_f_rec": 0.0}}))
    params_file = write_params(tmp_path / f"{name}_patient.yaml", params)
    with ProcessGroup(env=ros_env) as pg:
        client = RosClient(f"closed_loop_{name}")
        try:
            breaths = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            ctrl = start_node(pg, "cpap_controller_node", [
                "-p", f"trigger_frec:={scenario.cpap_trigger_f_rec}", "-p", "cpap_cmh2o:=5.0"],
                log=tmp_path / "controller.log")
            patient = start_node(pg, "patient_node", [
                "--params-file", str(params_file), "-p", f"real_time_factor:={rtf}",
                "-p", "stop_on_failure:=true"], log=tmp_path / "patient.log")
            client.wait_for(lambda: len(breaths) > 0, START_TIMEOUT, "first breath", patient)
            t0 = time.monotonic()
            client.wait_for(lambda: breaths.last.failed, 3 * ref_ttf / (rtf or 100.0) + 60,
                            "failure", patient)
            wall = time.monotonic() - t0
            client.wait_for(lambda: diag.msgs and diag_values(diag.last)["ttf_s"] != "",
                            10, "TTF in diagnostics", patient)
            assert ctrl.poll() is None
        finally:
            client.close()
    ttf = float(diag_values(diag.last)["ttf_s"])
    assert diag.last.status[0].level == DiagnosticStatus.ERROR
    assert "failure reached" in diag.last.status[0].message
    failed = breaths.last
    assert ttf == pytest.approx(failed.start_time_s + failed.duration_s)
    cpap = [b for b in breaths.msgs if b.p_ao_cmh2o == 5.0]
    assert cpap, "the controller never applied CPAP"
    onset = cpap[0].start_time_s
    controller_log = (tmp_path / "controller.log").read_text()
    assert "applying CPAP 5 cmH2O" in controller_log
    applied = re.search(r"cpap_pressure = 5 from t = ([0-9.]+) s",
                        (tmp_path / "patient.log").read_text())
    assert applied, "the patient did not log the CPAP command"
    trigger = next(b for b in breaths.msgs if b.f_rec_ei < scenario.cpap_trigger_f_rec)
    delay = float(applied.group(1)) - (trigger.start_time_s + trigger.duration_s)
    print(f"{name}: closed-loop TTF {ttf:.1f} s vs in-process {ref_ttf:.1f} s "
          f"({(ttf / ref_ttf - 1) * 100:+.2f}%), CPAP from breath starting {onset:.1f} s "
          f"(in-process {ref_onset:.1f} s), applied {delay:.2f} s simulated after the trigger "
          f"breath, {len(breaths)} vs {ref_breaths} breaths, "
          f"real_time_factor {rtf:g}, {wall:.1f} s wall")
    assert ttf == pytest.approx(ref_ttf, rel=0.02)
