"""Lockstep from breath 0, however the patient and the controller are started (issue 15).

``breath`` is volatile: a controller whose reader matched after breath 0 was
sent never sees it, and a patient in lockstep then waits for an ack that
never comes.  With ``breath_sync`` the patient holds breath 0 until an
acknowledging peer is ready -- its ``breath_ack`` publisher seen *and* a
reader matched to ``breath`` (``PatientNode.ack_peers``) -- so twenty
starts, both processes at the same instant in either order, at
``real_time_factor:=0``, give the same breath table and TTF, without a
timeout warning.  The starts run in waves of four beds in their own
namespaces (as ``beds.launch.py`` does), which also starts eight processes
at once.

The run is made sensitive to breath 0: the controller applies CPAP the first
time F_rec,EI < 0.999, which is already at breath 0, and a 0.5 cmH2O CPAP
from breath 1 or from breath 2 gives a different TTF (175 s / 174 s with
``volume_loss.gain`` 1.0, a fast-failing variant of config/high_cw.yaml:
~175 breaths a run).  The breath table is read from the patient's own
recording, so no test subscriber can stand in for the controller's reader.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest
from conftest import ProcessGroup
from test_node_support import start_node, write_params

pytest.importorskip("rclpy")

from preterm_lung_sim.interface.scenario import Scenario  # noqa: E402
from preterm_lung_sim.model.params import params_from_mapping, to_flat_dict  # noqa: E402
from preterm_lung_sim.recording.bag_reader import open_bag  # noqa: E402
from preterm_lung_sim.runner.engine import BREATHS, CPAP, Engine  # noqa: E402

STARTS = 20
WAVE = 4  # beds started at once (own namespaces): 5 waves
MODEL = {"chest_wall.d_w_cmh2o": 0.48, "breathing.a_mus_cmh2o": 1.85,
         "upper_airway.r_u_m_cmh2o_s_l": 20.0, "upper_airway.k_u_cmh2o_s2_l2": 60.0,
         "upper_airway.expiratory_r_u_m_cmh2o_s_l": 20.0, "volume_loss.gain": 1.0}
CPAP_PRESSURE_CMH2O = 0.5
FIELDS = ("breath_index", "start_time_s", "duration_s", "tidal_volume_ml", "eelv_ml",
          "f_rec_ei", "p_ao_cmh2o", "volume_loss_fraction", "failed")


def in_process_ttf(cpap_from_breath: int) -> float:
    """TTF in process (the one loop, a breath per step) with CPAP from that breath on."""
    engine = Engine(Scenario("lockstep", params_from_mapping(MODEL)), cut=BREATHS,
                    horizon_s=3600.0)
    if cpap_from_breath == 0:
        engine.command(CPAP, CPAP_PRESSURE_CMH2O)
    outcome = engine.run(lambda _step, eng: {CPAP: CPAP_PRESSURE_CMH2O}
                         if eng.breaths_done == cpap_from_breath else None)
    assert outcome.failed
    return float(outcome.ttf_s or 0.0)


def wait_for_text(path: Path, text: str, timeout_s: float, procs: list) -> str:
    end = time.monotonic() + timeout_s
    while True:
        log = path.read_text(errors="replace") if path.exists() else ""
        if text in log:
            return log
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"a node exited ({p.returncode}) before {text!r}:\n{log}")
        if time.monotonic() > end:
            raise AssertionError(f"no {text!r} within {timeout_s:g} s:\n{log}")
        time.sleep(0.05)


def start_pair(pg: ProcessGroup, tmp_path: Path, i: int, params: Path,
               patient_first: bool) -> tuple[list[Any], Path, Path]:
    """Patient + controller of start ``i`` (namespace /s<i>), started back to back."""
    ns = ["-r", f"__ns:=/s{i}"]
    plog, clog = tmp_path / f"patient{i}.log", tmp_path / f"controller{i}.log"
    patient_args = [*ns, "--params-file", str(params), "-p", "real_time_factor:=0.0",
                    "-p", "publish_mode:=breaths", "-p", "breath_sync:=true",
                    "-p", "stop_on_failure:=true", "-p", f"record_path:={tmp_path / f'run{i}'}"]
    ctrl_args = [*ns, "-p", "trigger_frec:=0.999",
                 "-p", f"cpap_pressure_cmh2o:={CPAP_PRESSURE_CMH2O}"]
    starts = [("patient_node", patient_args, plog), ("cpap_controller_node", ctrl_args, clog)]
    procs = [start_node(pg, exe, args, log=log)
             for exe, args, log in (starts if patient_first else starts[::-1])]
    return procs, plog, tmp_path / f"run{i}"


def breath_table(bag: Path, i: int) -> list[tuple]:
    msgs = open_bag(bag).messages([f"/s{i}/breath"])
    table = [tuple(getattr(m, f) for f in FIELDS) for _, _, m in msgs]
    assert table and table[-1][-1], f"run {i}: the recording does not end with the failure"
    return table


def test_twenty_starts_give_one_run(ros_env: dict[str, str], tmp_path: Path) -> None:
    """In waves of WAVE beds (own namespaces, one domain), each pair started together."""
    params = write_params(tmp_path / "fast_fail.yaml", to_flat_dict(params_from_mapping(MODEL)))
    expected_ttf = in_process_ttf(1)  # CPAP decided at breath 0, applied from breath 1
    assert expected_ttf != in_process_ttf(2)  # a missed breath 0 would show in the TTF
    tables, ttfs = [], []
    for first in range(0, STARTS, WAVE):
        runs = range(first, min(first + WAVE, STARTS))
        with ProcessGroup(env=ros_env) as pg:
            started = {i: start_pair(pg, tmp_path, i, params, patient_first=i % 2 == 0)
                       for i in runs}
            for procs, plog, _ in started.values():
                wait_for_text(plog, "failure criterion reached", 120.0, procs)
        for i in runs:
            log = started[i][1].read_text(errors="replace")
            assert "no breath_ack" not in log and "without it" not in log, f"run {i}:\n{log}"
            table = breath_table(started[i][2], i)
            tables.append(table)
            ttfs.append(table[-1][1] + table[-1][2])
    assert ttfs == [expected_ttf] * STARTS
    assert all(t == tables[0] for t in tables), "breath tables differ between starts"
    assert tables[0][0][0] == 0 and tables[0][1][FIELDS.index("p_ao_cmh2o")] == CPAP_PRESSURE_CMH2O


def test_ack_peer_ready_only_once_its_breath_reader_matched() -> None:
    """The count the start gate waits for: ack publishers, capped by matched breath readers."""
    import types

    from preterm_lung_sim.nodes.patient_node import PatientNode

    graph = {"acks": 1, "readers": 0}
    fake: Any = types.SimpleNamespace(
        _ack_cache=(0, 0.0), _ack_topic="/breath_ack",
        runner=types.SimpleNamespace(settings=types.SimpleNamespace(breath_waveforms=False)),
        _pubs={"breath": types.SimpleNamespace(get_subscription_count=lambda: graph["readers"])},
        count_publishers=lambda _topic: graph["acks"])
    assert PatientNode.ack_peers(fake) == 0  # ack publisher seen, breath reader not matched
    graph["readers"] = 1
    assert PatientNode.ack_peers(fake) == 1
    graph.update(acks=2, readers=1)
    assert PatientNode.ack_peers(fake) == 1  # cached for 0.5 s
    fake._ack_cache = (0, 0.0)
    assert PatientNode.ack_peers(fake) == 1  # two ack publishers, one matched reader
