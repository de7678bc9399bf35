"""Closed loop over DDS: patient_node + cpap_controller_node reproduce Table 5 s11/s13.

Two processes, as ``ros2 run`` starts them: the patient with the scenario's
parameters but *without* the core's built-in CPAP trigger
(``interventions.cpap_trigger_f_rec: 0``), and the controller applying
5 cmH2O once F_rec,EI < ``trigger_frec``.

The controller reacts in wall time, so at real_time_factor r a reaction
latency L delays CPAP by r * L simulated seconds, and these TTFs are steep in
that delay (in-process: -0.2% at 0.5 s, -0.6% at 0.7 s, -2% at 1 s; measured
delays on 2 loaded cores: 0.05-1.0 s at r = 100, 0.3-2 s at r = 0).  Hence:

* ``test_lockstep_reproduces_table5``: patient with ``breath_sync:=true``
  (it holds after each breath until the controller's ``breath_ack``), as fast
  as possible: the TTF must be within 2% of the in-process run of the same
  Table 5 cell with the built-in trigger
  (``runner.engine.run_batch(load_scenario(s))``, what the
  batch CLI does) -- and in practice is identical;
* ``test_free_running_loop_matches_core``: no lockstep, r = 0: the TTF must
  equal (0.1%) an in-process run with CPAP applied at the simulated time the
  patient actually applied it (from its log), and is reported beside Table 5.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from conftest import ProcessGroup
from test_node_support import RosClient, diag_values, start_node, write_params

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics  # noqa: E402
from preterm_lung_sim.interface.scenario import Event, Scenario, load_scenario  # noqa: E402
from preterm_lung_sim.model import breath_loop as bl  # noqa: E402
from preterm_lung_sim.model.params import PatientParams, to_flat_dict  # noqa: E402
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402
from preterm_lung_sim.runner.engine import run_batch, run_scenario  # noqa: E402

START_TIMEOUT = 90.0
CPAP = 5.0


def reference(name: str) -> tuple[float, float]:
    """In-process TTF (s) and CPAP onset (s) of the Table 5 cell (built-in trigger)."""
    outcome, metrics = run_batch(load_scenario(name), max_hours=30.0)
    assert outcome.failed, f"{name} did not fail in 30 h"
    on = metrics[metrics[:, bl.M_PAO] > 0.0]
    return float(outcome.ttf_s or 0.0), float(on[0, bl.M_START])


def node_params(name: str) -> PatientParams:
    """The cell without the core's trigger: the controller node applies CPAP."""
    return scenario_params(TABLE5[name], "constant",
                           {"interventions": {"cpap_trigger_f_rec": 0.0}})


@dataclass
class LoopRun:
    ttf_s: float
    applied_s: float  # simulated time the patient applied CPAP
    breaths: list[BreathMetrics]
    wall_s: float


def run_loop(ros_env: dict[str, str], tmp_path: Path, name: str, rtf: float,
             lockstep: bool) -> LoopRun:
    """Controller + patient processes until the patient reports failure."""
    scenario = TABLE5[name]
    params_file = write_params(tmp_path / f"{name}_patient.yaml",
                               to_flat_dict(node_params(name)))
    with ProcessGroup(env=ros_env) as pg:
        client = RosClient(f"closed_loop_{name}")
        try:
            breaths = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            ctrl = start_node(pg, "cpap_controller_node", [
                "-p", f"trigger_frec:={scenario.cpap_trigger_f_rec}",
                "-p", f"cpap_pressure_cmh2o:={CPAP}"], log=tmp_path / "controller.log")
            patient = start_node(pg, "patient_node", [
                "--params-file", str(params_file), "-p", f"real_time_factor:={rtf}",
                "-p", "stop_on_failure:=true", "-p", f"breath_sync:={str(lockstep).lower()}",
                "-p", "start_paused:=true"],
                log=tmp_path / "patient.log")
            # breath is volatile: resume only once the controller reads it and the patient
            # sees its breath_ack publisher, so lockstep holds from breath 0 (as the trial does)
            node = client.node

            def ready() -> bool:
                readers = [i.node_name for i in node.get_subscriptions_info_by_topic("/breath")]
                acks = diag.msgs and diag_values(diag.last).get("breath_ack_publishers") == "1"
                return "cpap_controller" in readers and bool(acks) and node.count_publishers(
                    "/breath") > 0
            client.wait_for(ready, START_TIMEOUT, "controller reading breath, ack seen", patient)
            client.pause(False, patient)
            client.wait_for(lambda: len(breaths) > 0, START_TIMEOUT, "first breath", patient)
            t0 = time.monotonic()
            client.wait_for(lambda: breaths.last.failed, 300, "failure", patient)
            wall = time.monotonic() - t0
            client.wait_for(lambda: diag.msgs and diag_values(diag.last)["ttf_s"] != "",
                            10, "TTF in diagnostics", patient)
            assert ctrl.poll() is None
        finally:
            client.close()
    status = diag.last.status[0]
    assert status.level == DiagnosticStatus.ERROR and "failure reached" in status.message
    ttf = float(diag_values(diag.last)["ttf_s"])
    failed = breaths.last
    assert ttf == pytest.approx(failed.start_time_s + failed.duration_s)
    assert "applying CPAP 5 cmH2O" in (tmp_path / "controller.log").read_text()
    log = (tmp_path / "patient.log").read_text()
    applied = re.search(r"cpap_pressure = 5 from t = ([0-9.]+) s", log)
    assert applied, "the patient did not log the CPAP command"
    if lockstep:
        assert "continuing without lockstep" not in log
    return LoopRun(ttf, float(applied.group(1)), list(breaths.msgs), wall)


def trigger_end(run: LoopRun, name: str) -> float:
    """End of the breath whose F_rec,EI first fell below the trigger."""
    trig = next(b for b in run.breaths if b.f_rec_ei < TABLE5[name].cpap_trigger_f_rec)
    return trig.start_time_s + trig.duration_s


@pytest.mark.parametrize("name", ["s11", "s13"])
def test_lockstep_reproduces_table5(ros_env: dict[str, str], tmp_path: Path,
                                    name: str) -> None:
    ref_ttf, ref_onset = reference(name)
    run = run_loop(ros_env, tmp_path, name, rtf=0.0, lockstep=True)
    delay = run.applied_s - trigger_end(run, name)
    t_sim = run.breaths[-1].start_time_s + run.breaths[-1].duration_s
    print(f"{name} lockstep: TTF {run.ttf_s:.1f} s vs in-process {ref_ttf:.1f} s "
          f"({(run.ttf_s / ref_ttf - 1) * 100:+.2f}%), CPAP at {run.applied_s:.2f} s "
          f"(in-process {ref_onset:.2f} s, delay {delay:.2f} s), {len(run.breaths)} breaths, "
          f"{run.wall_s:.1f} s wall = {t_sim / run.wall_s:.0f}x")
    assert delay == pytest.approx(0.0, abs=0.011)  # applied at the next chunk boundary
    assert run.ttf_s == pytest.approx(ref_ttf, rel=0.02)


def test_free_running_loop_matches_core(ros_env: dict[str, str], tmp_path: Path) -> None:
    name = "s11"
    ref_ttf, _ = reference(name)
    run = run_loop(ros_env, tmp_path, name, rtf=0.0, lockstep=False)
    replay = run_scenario(Scenario(name, node_params(name), events=(
        Event(run.applied_s, "cpap_pressure_cmh2o", CPAP),)), max_hours=30.0)
    assert replay.failed
    replay_ttf = float(replay.ttf_s or 0.0)
    delay = run.applied_s - trigger_end(run, name)
    print(f"{name} free-running r=0: TTF {run.ttf_s:.1f} s; in-process with CPAP at the "
          f"same {run.applied_s:.2f} s: {replay_ttf:.1f} s; Table 5 cell in-process "
          f"{ref_ttf:.1f} s ({(run.ttf_s / ref_ttf - 1) * 100:+.2f}%, CPAP delay {delay:.2f} s), "
          f"{run.wall_s:.1f} s wall")
    assert run.ttf_s == pytest.approx(replay_ttf, rel=1e-3)


def test_lockstep_holds_for_ack_and_times_out(ros_env: dict[str, str], tmp_path: Path) -> None:
    """breath_sync: each breath waits for breath_ack; a silent controller times out."""
    from std_msgs.msg import UInt32

    log = tmp_path / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        client = RosClient("lockstep_client")
        try:
            breaths = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            ack = client.node.create_publisher(UInt32, "breath_ack", _qos.ACK_QOS)
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            patient = start_node(pg, "patient_node", [
                "-p", "real_time_factor:=0.0", "-p", "breath_sync:=true",
                "-p", "breath_sync_timeout_s:=0.5", "-p", "start_paused:=true"], log=log)
            client.wait_for(lambda: diag.msgs and diag_values(diag.last).get(
                "breath_ack_publishers") == "1", START_TIMEOUT,
                "the patient sees our breath_ack publisher", patient)
            client.pause(False, patient)
            # acknowledged breaths: the patient goes on, one breath per ack
            client.wait_for(lambda: len(breaths) >= 1, 30, "breath 0", patient)
            for i in range(5):
                client.wait_for(lambda i=i: len(breaths) >= i + 1, 10, f"breath {i}", patient)
                n = len(breaths)
                client.spin_for(0.05)  # held: at r = 0 it would otherwise race ahead
                assert len(breaths) == n, "patient did not wait for the ack"
                ack.publish(UInt32(data=breaths.last.breath_index))
            # no ack: after the timeout it warns and runs free
            t0 = time.monotonic()
            client.wait_for(lambda: len(breaths) >= 30, 30, "free-running breaths", patient)
            assert time.monotonic() - t0 >= 0.45
        finally:
            client.close()
    assert "continuing without lockstep" in log.read_text()
