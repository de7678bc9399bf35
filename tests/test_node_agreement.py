"""Node and in-process core agree for the same configuration and command sequence.

The patient runs as a process, started paused, through stop-start free runs
(``PHASES``): 25 breaths at real_time_factor 0 (as fast as possible), 6 at
real_time_factor 10 (changed at run time), pause, CPAP 5 cmH2O, 20 breaths at
0, 6 at 10.  Each pause response gives the exact simulated time, so the same
command sequence at the same simulated times is replayed on an in-process
:class:`Patient`:

* with 100 Hz samples (the node's integration path): every breath and every
  state sample the client received match to float round-off (1e-9 relative,
  1e-9 cmH2O for pressures near zero);
* with the batch CLI's path (:meth:`Patient.run_breaths`, no samples): V_T and
  EELV of every breath within 0.1%;
* the CPAP effect seen through the node -- mean P_A over the last 5 breaths
  before CPAP vs the last 5 of the run (real_time_factor 10 phases, where the
  client receives every sample), and the EELV shift -- equals the in-process
  prediction and is the physiological one (mean P_A up by about the CPAP
  level, EELV up by a few ml).
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from conftest import REPO, ProcessGroup
from test_node_support import RosClient, diag_values, rel_diff, stamp_s, start_node

rclpy = pytest.importorskip("rclpy")

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402

from preterm_lung_msgs.msg import BreathMetrics, RespiratoryState  # noqa: E402
from preterm_lung_sim.model import breath_loop as bl  # noqa: E402
from preterm_lung_sim.model.params import load_params  # noqa: E402
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, Patient  # noqa: E402
from preterm_lung_sim.nodes import _qos  # noqa: E402

CONFIG = REPO / "config" / "high_cw.yaml"
CPAP = 5.0
#: (real_time_factor, breaths to run, CPAP to send at the pause that ends the phase)
PHASES: list[tuple[float, int, float | None]] = [
    (0.0, 25, None), (10.0, 6, CPAP), (0.0, 20, None), (10.0, 6, None),
]
CPAP_AT_PAUSE = 1  # index of the pause after which CPAP is applied
START_TIMEOUT = 90.0
P_A = SAMPLE_COLUMNS.index("p_a_cmh2o")


@dataclass
class NodeRun:
    pauses: list[float]  # patient time of each pause (s)
    breaths: list[BreathMetrics]
    states: list[RespiratoryState]


def _pause_time(message: str) -> tuple[float, int]:
    fields = dict(item.split("=") for item in message.split()[2:])
    return float(fields["patient_time_s"]), int(fields["breath_index"])


@pytest.fixture(scope="module")
def node_run(ros_env: dict[str, str], tmp_path_factory: pytest.TempPathFactory
             ) -> Iterator[NodeRun]:
    log = tmp_path_factory.mktemp("agreement") / "patient.log"
    with ProcessGroup(env=ros_env) as pg:
        proc = start_node(pg, "patient_node", [
            "--params-file", str(CONFIG), "-p", "real_time_factor:=0.0",
            "-p", "start_paused:=true"], log=log)
        client = RosClient("agreement_client")
        try:
            states = client.subscribe("state", RespiratoryState, _qos.STREAM_QOS)
            breaths = client.subscribe("breath", BreathMetrics, _qos.BREATH_QOS)
            diag = client.subscribe("/diagnostics", DiagnosticArray, _qos.DIAGNOSTICS_QOS)
            client.wait_for(lambda: len(diag) > 0, START_TIMEOUT, "patient diagnostics", proc)
            assert diag_values(diag.last)["paused"] == "True"
            pauses: list[float] = []
            target = 0
            for rtf, n_run, cpap in PHASES:
                (result,) = client.set_params("/patient", real_time_factor=rtf)
                assert result.successful, result.reason
                client.pause(False, proc)
                target += n_run
                client.wait_for(lambda t=target: len(breaths) >= t, 60, f"{target} breaths", proc)
                t_pause, n_breaths = _pause_time(client.pause(True, proc).message)
                pauses.append(t_pause)
                target = n_breaths
                # everything published before the pause arrives (reliable breath stream)
                client.wait_for(lambda n=n_breaths: len(breaths) >= n, 30, "breaths", proc)
                assert breaths.last.breath_index == n_breaths - 1
                if cpap is not None:
                    client.publish_float("cpap_pressure", cpap)
                    client.wait_for(
                        lambda c=cpap: diag_values(diag.last)["cpap_pressure_cmh2o"] == f"{c:g}",
                        30, "CPAP acknowledged in diagnostics", proc)
            client.wait_for(lambda: states.msgs and stamp_s(states.last) >= pauses[-1] - 1e-6,
                            30, "last state sample", proc)
            yield NodeRun(pauses, list(breaths.msgs), list(states.msgs))
        finally:
            client.close()
            if proc.poll() is not None:
                print(log.read_text()[-3000:])
    assert proc.returncode == 0


def replay(pauses: list[float], sampled: bool) -> tuple[np.ndarray, np.ndarray]:
    """The same command sequence in-process: (breath metrics, samples)."""
    patient = Patient(load_params(CONFIG))
    breaths, samples = [], []
    for i, t_pause in enumerate(pauses):
        if i == CPAP_AT_PAUSE + 1:
            patient.set_cpap_pressure(CPAP)
        if sampled:
            chunk = patient.advance(t_pause - patient.t_s, 0.01)
            breaths.append(chunk.breaths)
            samples.append(chunk.samples)
        else:
            breaths.append(patient.run_breaths(10_000, stop_on_failure=False,
                                               max_time_s=t_pause))
        assert patient.t_s == pytest.approx(t_pause, abs=1e-9)
    return np.concatenate(breaths), (np.concatenate(samples) if samples else np.empty((0, 0)))


def test_node_matches_core_sample_for_sample(node_run: NodeRun) -> None:
    ref_breaths, ref_samples = replay(node_run.pauses, sampled=True)
    assert len(node_run.breaths) == len(ref_breaths) >= sum(p[1] for p in PHASES)
    for msg, ref in zip(node_run.breaths, ref_breaths, strict=True):
        assert msg.breath_index == int(ref[bl.M_INDEX])
        for name in ("tidal_volume_ml", "eelv_ml", "eilv_ml", "pip_cmh2o", "f_rec_ei",
                     "p_ao_cmh2o", "duration_s"):
            value = getattr(msg, name)
            assert value == pytest.approx(ref[bl.METRIC_NAMES.index(name)], rel=1e-9, abs=1e-12)
    by_time = {round(t * 100): row for t, row in zip(ref_samples[:, 0], ref_samples, strict=True)}
    assert len(node_run.states) > 100
    for msg in node_run.states:
        row = by_time[round(stamp_s(msg) * 100)]
        # chunk boundaries (0.01 s steps) vs one call: float round-off only
        assert msg.p_a_cmh2o == pytest.approx(row[P_A], rel=1e-7, abs=1e-9)
        assert msg.volume_ml == pytest.approx(row[SAMPLE_COLUMNS.index("volume_ml")], rel=1e-9)
        assert msg.p_ao_cmh2o == row[SAMPLE_COLUMNS.index("p_ao_cmh2o")]


def test_node_matches_batch_path_within_0_1_percent(node_run: NodeRun) -> None:
    ref, _ = replay(node_run.pauses, sampled=False)
    assert len(ref) == len(node_run.breaths)
    worst = 0.0
    for msg, row in zip(node_run.breaths, ref, strict=True):
        worst = max(worst, rel_diff(msg.tidal_volume_ml, row[bl.M_VT]),
                    rel_diff(msg.eelv_ml, row[bl.M_EELV]))
    print(f"worst V_T/EELV relative difference node vs batch path: {worst:.2e}")
    assert worst < 1e-3


def test_cpap_effect_as_core_predicts(node_run: NodeRun) -> None:
    _, ref_samples = replay(node_run.pauses, sampled=True)
    t_cpap = node_run.pauses[CPAP_AT_PAUSE]
    n = 5  # whole breaths at the end of the real_time_factor 10 phases
    before = [b for b in node_run.breaths if b.p_ao_cmh2o == 0.0][-n:]
    after = [b for b in node_run.breaths if b.p_ao_cmh2o == CPAP][-n:]
    assert len(before) == len(after) == n
    eelv_shift = np.mean([b.eelv_ml for b in after]) - np.mean([b.eelv_ml for b in before])

    def window(breath_msgs: list[BreathMetrics]) -> tuple[float, float]:
        last = breath_msgs[-1]
        return breath_msgs[0].start_time_s, last.start_time_s + last.duration_s

    node_pa = {round(stamp_s(m) * 100): m.p_a_cmh2o for m in node_run.states}
    ref_pa = {round(t * 100): pa for t, pa in zip(ref_samples[:, 0], ref_samples[:, P_A],
                                                  strict=True)}

    def indices(lo: float, hi: float) -> range:
        """Sample indices (t = k / 100 s) in [lo, hi)."""
        return range(math.ceil(lo * 100 - 1e-6), math.ceil(hi * 100 - 1e-6))

    def mean_pa_node(lo: float, hi: float) -> float:
        ks = indices(lo, hi)
        # at real_time_factor 10 the client keeps up: every sample of the window arrived
        missing = [k for k in ks if k not in node_pa]
        assert not missing, f"{len(missing)} of {len(ks)} samples missing"
        return float(np.mean([node_pa[k] for k in ks]))

    def mean_pa_ref(lo: float, hi: float) -> float:
        return float(np.mean([ref_pa[k] for k in indices(lo, hi)]))

    (b0, b1), (a0, a1) = window(before), window(after)
    assert b1 <= t_cpap <= a0
    node_shift = mean_pa_node(a0, a1) - mean_pa_node(b0, b1)
    ref_shift = mean_pa_ref(a0, a1) - mean_pa_ref(b0, b1)
    print(f"mean P_A shift node {node_shift:.4f} core {ref_shift:.4f} cmH2O; "
          f"EELV shift {eelv_shift:.3f} ml")
    assert node_shift == pytest.approx(ref_shift, rel=1e-6)
    assert 0.8 * CPAP < ref_shift < 1.2 * CPAP
    ref_breaths, _ = replay(node_run.pauses, sampled=True)
    pao = ref_breaths[:, bl.M_PAO]
    eelv = ref_breaths[:, bl.M_EELV]
    ref_eelv_shift = np.mean(eelv[pao == CPAP][-n:]) - np.mean(eelv[pao == 0.0][-n:])
    assert eelv_shift == pytest.approx(ref_eelv_shift, rel=1e-6)
    assert eelv_shift > 2.0  # CPAP recruits: end-expiratory lung volume rises by ml
