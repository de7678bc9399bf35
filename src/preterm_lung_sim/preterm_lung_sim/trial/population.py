"""Population trials: every sampled infant of a cohort file under every controller arm.

A *population* is a cohort file (:mod:`preterm_lung_sim.cohort.spec`) with
exactly one base arm (the infant the distributions vary around).  The trial's
arms are controllers: the one under test (``--policy module:Class``) and the
references (``none``, ``threshold``, ...), each run on every sampled infant
(paired: the same sample index, parameters and seed in every arm).  The
model's own CPAP trigger is always off: the arm's controller decides.

Each infant runs in process on the one simulation loop
(:func:`preterm_lung_sim.control.loop.run_policy`), observing ``truth`` or
``device``; a reference that cannot read ``device`` (threshold and PI read
F_rec,EI, which no device measures) runs on ``truth`` and its row says so.

Execution reuses the cohort machinery: the Dask engine (embedded
LocalCluster on 127.0.0.1 by default, ``scheduler=`` for a cluster), batches
as tasks, one Parquet part file per finished batch, resume (a rerun skips
every row on disk; the fingerprint refuses a changed trial).  A bad infant is
a row with its status (``invalid``, ``solver_error``, ``controller_error``,
``error``), never a lost run.

Row ids: ``patient_id = arm index x patients + sample index``.  Infant seed:
:func:`infant_seed` (cohort seed, sample index) -- the same in every arm.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow as pa

from preterm_lung_sim.cohort import engine
from preterm_lung_sim.cohort.sampling import design
from preterm_lung_sim.cohort.spec import CohortSpec
from preterm_lung_sim.cohort.worker import one_line
from preterm_lung_sim.control.loop import run_policy
from preterm_lung_sim.control.protocol import load_controller, observations_of
from preterm_lung_sim.interface import contract as c
from preterm_lung_sim.interface.scenario import Scenario
from preterm_lung_sim.model.params import (
    ParameterError,
    PatientParams,
    flatten,
    params_from_mapping,
)
from preterm_lung_sim.model.patient import SolverError
from preterm_lung_sim.model.scenarios import TABLE5
from preterm_lung_sim.sensors import SensorConfig

from .bed import PACKAGE, Bed, BedConfig, ControllerSpec, package_executable
from .score import cpap_summary
from .suite import NO_TRIGGER, TrialScenario
from .suite_run import score_result

STATUSES = ("ok", "invalid", "solver_error", "controller_error", "fault", "error")

#: Result columns besides the sampled parameters (name -> meaning); the Parquet schema.
ROW_COLUMNS: dict[str, str] = {
    "patient_id": "row id: arm index * patients + sample index",
    "arm": "controller arm label",
    "sample_index": "sampled infant (the same infant in every arm)",
    "seed": "the infant's seed (device noise, leak episodes): the same in every arm",
    "observation": "what the controller read: truth | device",
    "status": "ok | invalid | solver_error | controller_error | fault (ROS bed) | error",
    "message": "why the status is not ok ('' when ok)",
    "failed": "reached the failure criterion within the horizon",
    "censored": "ok and no failure by the horizon",
    "ttf_s": "time to failure, s (NaN when censored or not ok)",
    "observed_s": "TTF if failed, else the simulated time reached (the horizon)",
    "horizon_s": "the trial horizon, s",
    "breaths": "breaths simulated",
    "cpap_start_s": "first time CPAP > 0, s (NaN: never)",
    "cpap_mean_cmh2o": "time-weighted mean CPAP over the observed span",
    "cpap_max_cmh2o": "highest CPAP applied",
    "pressure_time_product_cmh2o_h": "integral of CPAP over the observed span, cmH2O h",
    "time_above_8_cmh2o_s": "time with CPAP above 8 cmH2O, s (safety)",
    "command_changes": "applied commands that changed a value",
    "imposed_wob_mj_per_min": "device mode: imposed work of breathing per minute (mJ/min)",
    "leak_l_min_mean": "device mode: true mean interface leak (L/min)",
    "mouth_open_fraction": "device mode: fraction of breaths' samples with the mouth open",
    "wall_s": "wall time of this row on its worker, s",
    "cpu_s": "CPU time of this row, s",
    "worker": "host:pid of the worker",
}


def _types() -> dict[str, Any]:
    ints = {"patient_id", "sample_index", "seed", "breaths", "command_changes"}
    text = {"arm", "observation", "status", "message", "worker"}
    bools = {"failed", "censored"}
    return {k: pa.int64() if k in ints else pa.string() if k in text
            else pa.bool_() if k in bools else pa.float64() for k in ROW_COLUMNS}


def infant_seed(cohort_seed: int, sample_index: int) -> int:
    """The infant's seed: a hash of (cohort seed, sample index), in [0, 2^31)."""
    digest = hashlib.sha256(f"{cohort_seed}:{sample_index}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


@dataclass(frozen=True)
class ArmSpec:
    """One controller arm: an in-process class, or a ROS command (a bed per infant)."""

    label: str
    policy: str = ""  # module:Class or a reference name (in process)
    params: tuple[tuple[str, Any], ...] = ()
    observation: str = "truth"
    reference: bool = False
    command: tuple[str, ...] = ()  # ROS arm: the controller's command line

    @property
    def ros(self) -> bool:
        return bool(self.command)

    def as_dict(self) -> dict[str, Any]:
        return {"label": self.label, "policy": self.policy, "params": dict(self.params),
                "observation": self.observation, "reference": self.reference,
                "command": list(self.command)}


@dataclass(frozen=True)
class PopulationSpec:
    """A validated population trial (duck-types CohortSpec for cohort.results)."""

    cohort: CohortSpec
    arms: tuple[ArmSpec, ...]
    horizon_s: float
    sensor: tuple[tuple[str, Any], ...] = ()
    beds: BedSettings | None = None  # ROS arms: domains and limits (not in the fingerprint)
    decision_every_breaths: int = 1  # the lockstep decision period N (every arm)

    @property
    def name(self) -> str:
        return self.cohort.name

    @property
    def source(self) -> str:
        return self.cohort.source

    @property
    def patients(self) -> int:
        return self.cohort.patients

    @property
    def parameter_names(self) -> list[str]:
        return self.cohort.parameter_names

    @property
    def n_rows(self) -> int:
        return self.patients * len(self.arms)

    def as_dict(self) -> dict[str, Any]:
        return {"format": "preterm_lung_sim.population_trial/1", "cohort": self.cohort.as_dict(),
                "cohort_fingerprint": self.cohort.fingerprint(),
                "arms": [a.as_dict() for a in self.arms], "horizon_s": self.horizon_s,
                "sensor": dict(self.sensor),
                # only when set: trials written before the option keep their fingerprint
                **({"decision_every_breaths": self.decision_every_breaths}
                   if self.decision_every_breaths != 1 else {})}

    def fingerprint(self) -> str:
        text = json.dumps(self.as_dict(), sort_keys=True, allow_nan=False, default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def make_population(cohort: CohortSpec, arms: list[ArmSpec], horizon_h: float | None = None,
                    sensor: dict[str, Any] | None = None, beds: BedSettings | None = None,
                    decision_every_breaths: int = 1) -> PopulationSpec:
    """Check the cohort (one base arm) and the arms; ParameterError (one line) otherwise."""
    if len(cohort.arms) != 1:
        raise ParameterError(f"{cohort.source}: a trial population needs exactly one base arm "
                             f"(found {len(cohort.arms)}: "
                             f"{', '.join(a.name for a in cohort.arms)}); the trial's arms are "
                             "the controllers")
    labels = [a.label for a in arms]
    if len(set(labels)) != len(labels):
        raise ParameterError(f"arm labels must differ: {labels}")
    checked = []
    for arm in arms:
        if arm.ros:
            if arm.observation not in ("truth", "device"):
                raise ParameterError(f"observation = {arm.observation!r}: truth or device")
            ros_scenario(cohort.arms[0], {}, 1.0, "check")  # a base the node can run
            checked.append(arm)
            continue
        ctl = load_controller(arm.policy, dict(arm.params))  # PolicyParameterError
        observation = arm.observation
        if observation not in observations_of(ctl):
            if not arm.reference:
                raise ParameterError(f"--policy {arm.policy}: the class reads only "
                                     f"{', '.join(observations_of(ctl))}, not {observation} "
                                     "(its OBSERVATIONS)")
            observation = "truth"
        checked.append(ArmSpec(arm.label, arm.policy, arm.params, observation, arm.reference))
    hours = cohort.max_hours if horizon_h is None else min(horizon_h, cohort.max_hours)
    cfg = SensorConfig.make(sensor)
    every = c.DECISION_EVERY_BREATHS.check(decision_every_breaths)
    return PopulationSpec(cohort, tuple(checked), hours * 3600.0, cfg.values, beds, every)


@dataclass(frozen=True)
class BedSettings:
    """How ROS arms run: one bed per infant, one ROS_DOMAIN_ID per Dask worker."""

    out_dir: str  # beds go to <out_dir>/beds/<arm>/<sample index>/
    base_domain_id: int = 170
    domain_span: int = 30
    start_timeout_s: float = 60.0
    max_wall_s: float = 3600.0


def ros_scenario(arm: Any, sampled: dict[str, float], horizon_s: float, name: str) -> Any:
    """A sampled infant as the patient node's scenario (trial.suite.TrialScenario)."""
    table5 = arm.scenario if arm.scenario in TABLE5 else None
    if table5 is None and arm.preset is None:
        raise ParameterError(f"arm '{arm.name}': ROS arms need a Table 5 row or a preset as "
                             "the population's base (not a scenario file)")
    return TrialScenario(name=name, preset=arm.preset, table5=table5,
                         variant=arm.variant or "constant",
                         parameters={**flatten(arm.overrides), **sampled},
                         horizon_s=horizon_s, events=tuple(arm.events),
                         controller_parameters={}, trigger_frec=0.9)


def _worker_domain(settings: BedSettings) -> int:
    """This worker's domain: base + the worker's index (LocalCluster names 0..n-1)."""
    try:
        from distributed import get_worker

        name = get_worker().name
        index = int(name) if isinstance(name, int) or str(name).isdigit() else \
            int(hashlib.sha256(str(name).encode()).hexdigest()[:8], 16)
    except (ImportError, ValueError):
        index = os.getpid()
    return settings.base_domain_id + index % settings.domain_span


def run_ros_infant(arm: ArmSpec, base_arm: Any, sampled: dict[str, float], horizon_s: float,
                   seed: int, sample: int, settings: BedSettings,
                   sensor: tuple[tuple[str, Any], ...] = (),
                   decision_every_breaths: int = 1) -> dict[str, Any]:
    """One infant as a ROS bed (patient + the arm's controller [+ sensor node]), scored."""
    nan = math.nan
    row = _blank_row(arm.observation, horizon_s)
    try:
        scenario = ros_scenario(base_arm, sampled, horizon_s, f"infant_{sample}")
        scenario.patient_params()  # ParameterError: an inadmissible sample
    except ParameterError as exc:
        row.update(status="invalid", message=one_line(exc))
        return row
    config = BedConfig(start_timeout_s=settings.start_timeout_s,
                       max_wall_s=settings.max_wall_s, observation=arm.observation,
                       sensor=dict(sensor), seed=seed, die_with_parent=True,
                       decision_every_breaths=decision_every_breaths)
    bed_dir = Path(settings.out_dir) / "beds" / arm.label / str(sample)
    shutil.rmtree(bed_dir, ignore_errors=True)  # left by a run whose row never reached disk
    bed = Bed(scenario, ControllerSpec(arm.label, arm.command), bed_dir,
              _worker_domain(settings), config, package_executable(PACKAGE, "patient_node"),
              threading.Event())
    result = bed.run()
    entry, _ = score_result(result, scenario, config)
    if entry["status"] not in ("failed", "censored"):
        fault = entry.get("fault") or {}
        row.update(status="fault", message=f"{fault.get('kind', entry['status'])}: "
                                           f"{fault.get('detail', '')}".strip())
        return row
    failed = entry["status"] == "failed"
    span = float(entry["ttf_s"] if failed else entry["scored_span_s"] or 0.0)
    row.update(failed=failed, censored=not failed, ttf_s=entry["ttf_s"] if failed else nan,
               observed_s=span, breaths=int(entry["breaths"]),
               command_changes=int(entry["command_changes"]),
               cpap_start_s=nan if entry["cpap_onset_s"] is None else entry["cpap_onset_s"],
               cpap_mean_cmh2o=entry["cpap_mean_cmh2o"], cpap_max_cmh2o=entry["cpap_max_cmh2o"],
               pressure_time_product_cmh2o_h=entry["pressure_time_product_cmh2o_h"],
               time_above_8_cmh2o_s=entry["time_above_8_cmh2o_s"])
    return row


# ------------------------------------------------------------------ worker side
@dataclass(frozen=True)
class PopBatch:
    """Infants of one arm for one task (picklable)."""

    arm: str
    arm_spec: ArmSpec
    base: PatientParams
    horizon_s: float
    parameter_names: tuple[str, ...]
    patient_ids: tuple[int, ...]
    sample_indices: tuple[int, ...]
    seeds: tuple[int, ...]
    values: tuple[tuple[float, ...], ...]
    sensor: tuple[tuple[str, Any], ...] = ()
    scenario_name: str = "infant"
    events: tuple[Any, ...] = ()  # the base arm's timeline
    base_arm: Any = None  # cohort.spec.Arm (ROS arms: the patient node's scenario)
    beds: BedSettings | None = None
    decision_every_breaths: int = 1

    def one_by_one(self) -> list[PopBatch]:
        """A batch per infant (the cohort engine reruns a batch so after a KilledWorker)."""
        return [dataclasses.replace(self, patient_ids=(p,), sample_indices=(s,), seeds=(d,),
                                    values=(v,))
                for p, s, d, v in zip(self.patient_ids, self.sample_indices, self.seeds,
                                      self.values, strict=True)]

    def lost_rows(self, message: str) -> dict[str, list[Any]]:
        """Status ``error`` rows (with ``message``) for infants whose run never returned."""
        return _columns(self, [_blank_row(self.arm_spec.observation, self.horizon_s, "error",
                                          message) for _ in self.patient_ids], worker="")


def pressure_endpoints(cpap: list[tuple[float, float]], initial: float, span_s: float,
                       ) -> dict[str, float]:
    """CPAP trace endpoints over [0, span_s] (trial.score's summary of the trace)."""
    onset, integral, highest, above = cpap_summary(cpap, initial, span_s)
    return {"cpap_start_s": math.nan if onset is None else onset,
            "cpap_mean_cmh2o": integral / span_s if span_s > 0 else float(initial),
            "cpap_max_cmh2o": highest,
            "pressure_time_product_cmh2o_h": integral / 3600.0,
            "time_above_8_cmh2o_s": above}


def run_infant(arm: ArmSpec, controller: Any, params: PatientParams, horizon_s: float,
               seed: int, sensor: Any, name: str, events: tuple[Any, ...] = (),
               decision_every_breaths: int = 1) -> dict[str, Any]:
    """One infant under one controller: the outcome columns of its row."""
    nan = math.nan
    row = _blank_row(arm.observation, horizon_s)
    try:
        scenario = Scenario(name, params, horizon_s, events=events)
        result = run_policy(controller, scenario, arm.observation, seed=seed, sensor=sensor,
                            horizon_s=horizon_s, infant=name,
                            decision_every_breaths=decision_every_breaths)
    except SolverError as exc:
        row.update(status="solver_error", message=one_line(exc))
        return row
    except ParameterError as exc:  # a command outside the accepted range
        row.update(status="controller_error", message=one_line(exc))
        return row
    except Exception as exc:  # noqa: BLE001 - a controller bug is this infant's row
        row.update(status="controller_error", message=f"{type(exc).__name__}: {one_line(exc)}")
        return row
    out = result.outcome
    span = out.ttf_s if out.failed and out.ttf_s is not None else out.simulated_s
    initial = float(params.interventions.p_ao_cmh2o)
    row.update(failed=out.failed, censored=not out.failed,
               ttf_s=out.ttf_s if out.failed and out.ttf_s is not None else nan,
               observed_s=span, breaths=out.breaths,
               command_changes=sum(1 for c in out.history
                                   if c.source == "policy" and c.value != c.old),
               **pressure_endpoints(result.cpap_commands, initial, span))
    if result.device_truth:
        row.update(leak_l_min_mean=result.device_truth["leak_l_min_mean"],
                   mouth_open_fraction=result.device_truth["mouth_open_fraction"])
    if arm.observation == "device" and result.wob_mj_total is not None and span > 0:
        row["imposed_wob_mj_per_min"] = result.wob_mj_total / (span / 60.0)
    return row


def run_population_batch(batch: PopBatch) -> dict[str, list[Any]]:
    """Every infant of ``batch`` (rows as columns, sampled parameters included)."""
    worker = f"{socket.gethostname()}:{os.getpid()}"
    rows: list[dict[str, Any]] = []
    arm = batch.arm_spec
    sensor = SensorConfig(batch.sensor) if batch.sensor else None
    for sample, seed, values in zip(batch.sample_indices, batch.seeds, batch.values,
                                    strict=True):
        start, cpu = time.perf_counter(), time.process_time()
        sampled = dict(zip(batch.parameter_names, values, strict=True))
        try:
            params = params_from_mapping({**sampled, **NO_TRIGGER}, batch.base)
        except ParameterError as exc:
            row = _blank_row(arm.observation, batch.horizon_s, "invalid", one_line(exc))
        else:
            if arm.ros and batch.beds is not None:
                row = run_ros_infant(arm, batch.base_arm, sampled, batch.horizon_s, seed,
                                     sample, batch.beds, batch.sensor,
                                     batch.decision_every_breaths)
            else:
                # A new instance per infant: a row never depends on which infants shared
                # its batch (a rerun after a killed worker or a resume batches differently).
                controller = load_controller(arm.policy, dict(arm.params))
                row = run_infant(arm, controller, params, batch.horizon_s, seed, sensor,
                                 f"{batch.scenario_name}-{sample}", batch.events,
                                 batch.decision_every_breaths)
        row.update(wall_s=time.perf_counter() - start, cpu_s=time.process_time() - cpu)
        rows.append(row)
    return _columns(batch, rows, worker)


def _blank_row(observation: str, horizon_s: float, status: str = "ok", message: str = "",
               ) -> dict[str, Any]:
    """An infant's outcome columns before (or without) its run."""
    row: dict[str, Any] = {k: math.nan for k in ROW_COLUMNS}
    row.update(status=status, message=message, failed=False, censored=False, breaths=0,
               command_changes=0, observation=observation, horizon_s=horizon_s)
    return row


def _columns(batch: PopBatch, rows: list[dict[str, Any]], worker: str,
             ) -> dict[str, list[Any]]:
    """The batch's rows (one per infant) as columns, with the ids and sampled parameters."""
    columns: dict[str, list[Any]] = {k: [] for k in ROW_COLUMNS}
    for name in batch.parameter_names:
        columns[name] = []
    for row, pid, sample, seed, values in zip(rows, batch.patient_ids, batch.sample_indices,
                                              batch.seeds, batch.values, strict=True):
        row.update(patient_id=pid, arm=batch.arm, sample_index=sample, seed=seed,
                   worker=worker)
        for key in ROW_COLUMNS:
            columns[key].append(row[key])
        for name, value in zip(batch.parameter_names, values, strict=True):
            columns[name].append(value)
    return columns


# ------------------------------------------------------------------ client side
def plan(spec: PopulationSpec, done: set[int], batch_size: int) -> Iterator[PopBatch]:
    """Batches (one arm each) of every row not in ``done``, in row order (lazily)."""
    cohort = spec.cohort
    values = cohort.arm_values(0, design(cohort))
    names = tuple(cohort.parameter_names)
    base = cohort.arms[0].base
    for a, arm in enumerate(spec.arms):
        todo = [s for s in range(cohort.patients) if a * cohort.patients + s not in done]
        for i in range(0, len(todo), batch_size):
            samples = todo[i:i + batch_size]
            yield PopBatch(
                arm=arm.label, arm_spec=arm, base=base, horizon_s=spec.horizon_s,
                parameter_names=names,
                patient_ids=tuple(a * cohort.patients + s for s in samples),
                sample_indices=tuple(samples),
                seeds=tuple(infant_seed(cohort.seed, s) for s in samples),
                values=tuple(tuple(float(v) for v in values[s]) for s in samples),
                sensor=spec.sensor, scenario_name=cohort.arms[0].name,
                events=tuple(cohort.arms[0].events), base_arm=cohort.arms[0],
                beds=spec.beds, decision_every_breaths=spec.decision_every_breaths)


def run_population(spec: PopulationSpec, out: str | Path, *, client: Any = None,
                   scheduler: str | None = None, n_workers: int | None = None,
                   batch_size: int | None = None, progress: bool = False,
                   on_batch: Callable[[Any], None] | None = None) -> Any:
    """Run (or resume) a population trial into ``out`` (cohort engine, Parquet parts);
    returns the cohort engine's RunStats."""

    out = Path(out)
    if any(a.ros for a in spec.arms) and spec.beds is None:
        raise ParameterError("ROS arms need bed settings (PopulationSpec.beds)")
    stats, done = engine.start_output(spec, out)  # a duck-typed spec
    remaining = spec.n_rows - stats.done_before
    if remaining == 0:
        return stats
    start = time.perf_counter()
    with engine.warm_client(client, scheduler, n_workers) as cl:
        threads = engine.worker_threads(cl)
        stats.workers = threads
        size = batch_size or engine.auto_batch_size(remaining, threads)
        stats.batch_size = size
        engine.submit_all(cl, plan(spec, done, size), spec, out, stats, threads, progress,
                           on_batch, task=run_population_batch, types=_types())
    stats.wall_s = time.perf_counter() - start
    return stats
