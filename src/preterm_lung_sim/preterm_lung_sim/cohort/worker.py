"""Worker side: run one batch of virtual patients to failure (no Dask, no ROS here).

A batch is a plain picklable :class:`Batch`; :func:`run_batch` returns the
result rows as a column mapping. Every patient ends as exactly one row,
whatever happens: an inadmissible sampled parameter set (``ParameterError``)
is status ``invalid``, an integrator failure (``SolverError``) is
``solver_error``, anything else ``error``; the message says why. A patient
whose run kills its worker process is an ``error`` row too, written by the
engine (:meth:`Batch.lost_rows`).
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import time
from dataclasses import dataclass
from typing import Any

from preterm_lung_sim.interface.scenario import Event, Scenario
from preterm_lung_sim.model import breath_loop as bl
from preterm_lung_sim.model.params import ParameterError, PatientParams, params_from_mapping
from preterm_lung_sim.model.patient import SolverError
from preterm_lung_sim.runner.engine import BREATHS, Engine
from preterm_lung_sim.runner.engine import run_batch as run_batch_of

STATUSES = ("ok", "invalid", "solver_error", "error")

#: Result columns besides the sampled parameters, with their meaning.
RESULT_COLUMNS: dict[str, str] = {
    "patient_id": "unique row id: arm index * patients + sample index",
    "arm": "arm (base scenario) name",
    "sample_index": "index of the sampled parameter set (the same infant across arms)",
    "status": "ok | invalid (inadmissible parameters) | solver_error | error",
    "message": "why the status is not ok ('' when ok)",
    "failed": "reached the failure criterion (volume loss >= 0.9) within the horizon",
    "censored": "ok but no failure by the horizon",
    "ttf_s": "time to failure, s (NaN when censored or not ok)",
    "observed_s": "simulated time reached: TTF if failed, else the horizon (s)",
    "horizon_s": "the arm's horizon (s)",
    "breaths": "breaths simulated (apnea included)",
    "cpap_start_s": "time CPAP started (NaN if never)",
    "vt_start_ml": "tidal volume V_T of the first breath (ml)",
    "eelv_start_ml": "end-expiratory lung volume of the first breath (ml)",
    "vt_end_ml": "V_T of the last breath: at failure, or at the horizon if censored (ml)",
    "eelv_end_ml": "EELV of the last breath (ml)",
    "wall_s": "wall time of this patient on its worker (s)",
    "cpu_s": "CPU time of this patient on its worker (s; unaffected by other load)",
    "worker": "host:pid of the worker process that ran it",
}


@dataclass(frozen=True)
class Batch:
    """Patients of one arm to run in one task."""

    arm: str
    base: PatientParams
    max_hours: float
    parameter_names: tuple[str, ...]
    patient_ids: tuple[int, ...]
    sample_indices: tuple[int, ...]
    values: tuple[tuple[float, ...], ...]
    events: tuple[Event, ...] = ()  # the arm's scenario timeline

    def one_by_one(self) -> list[Batch]:
        """A batch per patient (the engine reruns a batch so after a KilledWorker)."""
        return [dataclasses.replace(self, patient_ids=(p,), sample_indices=(s,), values=(v,))
                for p, s, v in zip(self.patient_ids, self.sample_indices, self.values,
                                   strict=True)]

    def lost_rows(self, message: str) -> dict[str, list[Any]]:
        """Status ``error`` rows (with ``message``) for patients whose run never returned."""
        rows = []
        for _ in self.patient_ids:
            row = _blank_row(self.max_hours)
            row.update(status="error", message=message, wall_s=math.nan, cpu_s=math.nan)
            rows.append(row)
        return _columns(self, rows, worker="")


def one_line(exc: BaseException) -> str:
    """An exception as the one-line message of a result row."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def run_patient(base: PatientParams, sampled: dict[str, float], max_hours: float,
                events: tuple[Event, ...] = ()) -> dict[str, Any]:
    """One virtual patient on the one loop to failure or ``max_hours``; its outcome columns."""
    start = time.perf_counter()
    cpu_start = time.process_time()
    row = _blank_row(max_hours)
    try:
        params = params_from_mapping(sampled, base) if sampled else base
        outcome, metrics = run_batch_of(Scenario("cohort", params, events=events),
                                       max_hours=max_hours)
    except ParameterError as exc:
        row.update(status="invalid", message=one_line(exc))
    except SolverError as exc:
        row.update(status="solver_error", message=one_line(exc))
    except Exception as exc:  # noqa: BLE001 - one bad patient must not stop a cohort
        row.update(status="error", message=f"{type(exc).__name__}: {one_line(exc)}")
    else:
        ttf = outcome.ttf_s
        row.update(failed=ttf is not None, censored=ttf is None,
                   ttf_s=math.nan if ttf is None else ttf,
                   observed_s=outcome.simulated_s if ttf is None else ttf,
                   breaths=len(metrics), cpap_start_s=outcome.cpap_start_s)
        if len(metrics):
            first = metrics[0]
            last = metrics[-1]
            row.update(vt_start_ml=float(first[bl.M_VT]), eelv_start_ml=float(first[bl.M_EELV]),
                       vt_end_ml=float(last[bl.M_VT]), eelv_end_ml=float(last[bl.M_EELV]))
    row["wall_s"] = time.perf_counter() - start
    row["cpu_s"] = time.process_time() - cpu_start
    return row


def _blank_row(max_hours: float) -> dict[str, Any]:
    """A patient's outcome columns before (or without) its run."""
    nan = math.nan
    return {"status": "ok", "message": "", "failed": False, "censored": False, "ttf_s": nan,
            "observed_s": nan, "horizon_s": max_hours * 3600.0, "breaths": 0,
            "cpap_start_s": nan, "vt_start_ml": nan, "eelv_start_ml": nan, "vt_end_ml": nan,
            "eelv_end_ml": nan}


def _columns(batch: Batch, rows: list[dict[str, Any]], worker: str) -> dict[str, list[Any]]:
    """The batch's rows (outcome columns, one per patient) as columns with the ids and the
    sampled parameters."""
    columns: dict[str, list[Any]] = {k: [] for k in RESULT_COLUMNS}
    for name in batch.parameter_names:
        columns[name] = []
    for row, pid, sample, values in zip(rows, batch.patient_ids, batch.sample_indices,
                                        batch.values, strict=True):
        row.update(patient_id=pid, arm=batch.arm, sample_index=sample, worker=worker)
        for key in RESULT_COLUMNS:
            columns[key].append(row[key])
        for name, value in zip(batch.parameter_names, values, strict=True):
            columns[name].append(value)
    return columns


def run_batch(batch: Batch) -> dict[str, list[Any]]:
    """Every patient of ``batch``; the rows as columns (sampled parameters included)."""
    rows = [run_patient(batch.base, dict(zip(batch.parameter_names, values, strict=True)),
                        batch.max_hours, batch.events) for values in batch.values]
    return _columns(batch, rows, worker=f"{socket.gethostname()}:{os.getpid()}")


def warm_up() -> float:
    """Load (or compile) the numba kernels in this process; return the seconds it took."""
    start = time.perf_counter()
    Engine(Scenario("warm-up", PatientParams()), cut=BREATHS).step()
    return time.perf_counter() - start
