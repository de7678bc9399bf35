"""The model's output is bit-identical to a frozen reference run (0 ulp).

``tests/data/s3_first300.npy`` (the metric rows of Table 5 row s3's first 300
breaths) and ``tests/data/model_reference.npz`` (samples and breaths of runs
that exercise every path of the breath loop: commands mid-breath, mid-run
parameter changes at and between breath boundaries, requested and scheduled
apneas, variable rate, the CPAP trigger, failure and stop-on-failure) were
written by :func:`reference_runs` with the model of commit 10ef2b8 (flat
state vectors), before the state got names::

    git worktree add --detach /work/scratch/base 10ef2b8
    PYTHONPATH=/work/scratch/base/src/preterm_lung_sim \
        .venv/bin/python tests/test_model_reference.py --write

(not under ``scripts/with_ros_env``: the ROS overlay puts the workspace's own
copy of the package first on PYTHONPATH).

:func:`reference_runs` uses only ``Patient``'s public API, so the same code
drives the old and the new model.  A change of the integration order, of the
state layout or of a constant shows up here as a difference of a few ulp; a
deliberate change of the model's numbers regenerates the files (say so in
the commit).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from preterm_lung_sim.model.params import params_from_mapping
from preterm_lung_sim.model.patient import Patient
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params

DATA = Path(__file__).resolve().parent / "data"
S3_FIRST300 = DATA / "s3_first300.npy"
REFERENCE = DATA / "model_reference.npz"


def s3_first300() -> np.ndarray:
    """Metric rows of s3's first 300 breaths (constant rate)."""
    return Patient(scenario_params(TABLE5["s3"])).run_breaths(300, stop_on_failure=False)


def _state(patient: Patient) -> np.ndarray:
    """The public view of the patient's state as one row."""
    fail = patient.failure_time_s
    return np.array([patient.t_s, patient.breath_index, patient.failed,
                     -1.0 if fail is None else fail, patient.cpap_triggered,
                     patient.p_ao_cmh2o, patient.larynx_resistance_cmh2o_s_l])


def reference_runs() -> dict[str, np.ndarray]:
    """Runs through every path of the breath loop; arrays keyed by step."""
    out: dict[str, np.ndarray] = {}

    def keep(key: str, patient: Patient, chunk: object) -> None:
        if isinstance(chunk, np.ndarray):
            out[f"{key}_breaths"] = chunk
        else:
            out[f"{key}_samples"] = chunk.samples  # type: ignore[attr-defined]
            out[f"{key}_breaths"] = chunk.breaths  # type: ignore[attr-defined]
        out[f"{key}_state"] = _state(patient)

    # Variable rate with the scheduled apnea (at 120 s), commands and changes mid-run.
    pat = Patient(scenario_params(TABLE5["s3"], "variable_apnea"))
    keep("a1", pat, pat.advance(5.0, 0.05))
    pat.set_cpap_pressure(4.0)  # mid-breath
    keep("a2", pat, pat.advance(30.3))
    pat.set_larynx_resistance(200.0)
    keep("a3", pat, pat.advance(10.17, 0.1))
    pat.update_parameters({"breathing.a_mus_cmh2o": 2.0, "upper_airway.r_u_m_cmh2o_s_l": 25.0,
                           "chest_wall.d_w_cmh2o": 0.6})  # mid-breath: larynx command kept
    pat.start_apnea(7.5)  # mid-breath: from the next boundary
    keep("a4", pat, pat.advance(40.0, 0.25))
    keep("a5", pat, pat.run_breaths(3))  # ends at a breath boundary
    pat.update_parameters({"breathing.rate_br_min": 45.0, "small_airways.k_s": -12.0,
                           "breathing.target_minute_ventilation_ml_min": 330.0})
    pat.start_apnea(3.0)  # at a boundary: now
    keep("a6", pat, pat.advance(80.0, 0.3, max_breaths=40))
    pat.update_parameters({"upper_airway.expiratory_r_u_m_cmh2o_s_l": 50.0,
                           "volume_loss.gain": 0.1, "solver.rtol": 1e-4})
    keep("a7", pat, pat.run_breaths(200))

    # CPAP trigger (s12: permanent closure, trigger at F_rec|EI < 0.9), constant rate.
    pat = Patient(scenario_params(TABLE5["s12"]))
    keep("b1", pat, pat.run_breaths(1000, stop_on_failure=False))
    keep("b2", pat, pat.advance(2.0, 0.05))

    # Failure: a fast-failing s3 (gain 0.3), stop on failure, then keep breathing.
    pat = Patient(params_from_mapping({"volume_loss.gain": 0.3}, scenario_params(TABLE5["s3"])))
    keep("c1", pat, pat.advance(400.0, 2.0, stop_on_failure=True))
    keep("c2", pat, pat.advance(3.0, 0.1, stop_on_failure=False))
    pat.reset()
    parts = []  # what the removed Patient.run(0.01, chunk_breaths=7) did, inline
    while not pat.failed and pat.t_s < 36.0 - 1e-6:
        parts.append(pat.run_breaths(7, True, 36.0))
    keep("c3", pat, np.concatenate(parts))

    # Braking preset, rate variable, over a long chunk (large absolute times).
    pat = Patient(params_from_mapping({"breathing.rate_mode": "variable"},
                                      scenario_params(TABLE5["s7"])))
    keep("d1", pat, pat.run_breaths(600, stop_on_failure=False))
    keep("d2", pat, pat.advance(1.3, 0.05))
    return out


def test_s3_first300_metric_rows_bit_identical() -> None:
    np.testing.assert_array_equal(s3_first300(), np.load(S3_FIRST300))


def test_every_loop_path_bit_identical() -> None:
    expected = dict(np.load(REFERENCE))
    got = reference_runs()
    assert sorted(got) == sorted(expected)
    for key, value in expected.items():
        assert got[key].shape == value.shape, key
        np.testing.assert_array_equal(got[key], value, err_msg=key)


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    DATA.mkdir(exist_ok=True)
    np.save(S3_FIRST300, s3_first300())
    np.savez_compressed(REFERENCE, **reference_runs())
    print(f"wrote {S3_FIRST300} and {REFERENCE}")
