"""A population trial survives Ctrl-C and a killed Dask worker (issue 16's acceptance).

The real CLI runs in its own process group with its own LocalCluster of two
worker processes, one infant per task (``--batch-size 1``): 6 infants x 2 arms
(``none``: most fail within the 0.4 h horizon; ``threshold``: censored).

1. Ctrl-C (SIGINT to the group, as a terminal sends it) once a few part files
   exist: exit 130, one line saying what was kept and how to resume, no
   traceback, no report of a partial trial.
2. The same command again: it resumes (says so) and, while it runs, one of its
   worker processes is SIGKILLed in the middle of the trial (the worker named in
   the first new part file: it is running its next infant). The trial still
   completes: every (infant, arm) row exactly once in the part files, none lost,
   none written twice.
3. The rows and the endpoints in summary.json equal an uninterrupted
   computation of the same trial: every infant run directly (no Dask, one batch
   per arm, so batched differently) and scored by the same endpoint code.

Readiness is the part files on disk, never a sleep; the group is torn down by
``ProcessGroup`` whatever happens.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pandas as pd
import pyarrow.parquet as pq
import pytest
from conftest import REPO, ProcessGroup

from preterm_lung_sim.cli.trial_cmds import add_arguments, population_from_args
from preterm_lung_sim.cohort import results
from preterm_lung_sim.trial import endpoints, population

pytest.importorskip("distributed")

CLI = REPO / ".venv" / "bin" / "preterm-lung"
#: Columns that depend on the machine and the run, not on the infant.
MACHINE = ["wall_s", "cpu_s", "worker"]
ROWS = 12  # 6 infants x 2 arms
POPULATION = """\
/**:
  ros__parameters:
    cohort: {patients: 6, seed: 5, sampler: sobol, max_hours: 0.4}
    arms:
      infant: {scenario: s3, variant: constant}
    distributions:
      chest_wall.d_w_cmh2o: {type: uniform, low: 0.4, high: 0.6}
      breathing.a_mus_cmh2o: {type: uniform, low: 1.6, high: 2.1}
"""
TIMEOUT_S = 400.0


def _wait_for(cond: Callable[[], bool], proc: subprocess.Popen[str], what: str) -> None:
    """Poll ``cond`` (files on disk) until true; fail if the CLI exits first."""
    deadline = time.monotonic() + TIMEOUT_S
    while not cond():
        if proc.poll() is not None:
            _, err = proc.communicate()
            raise AssertionError(f"the trial exited ({proc.returncode}) before {what}:\n{err}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def _parts(out: Path) -> list[Path]:
    return sorted((out / results.PARTS).glob("part-*.parquet"))


def _raw_ids(out: Path) -> list[int]:
    """Every patient_id in every part file (duplicates kept)."""
    return [i for p in _parts(out) for i in pq.read_table(p, columns=["patient_id"])
            ["patient_id"].to_pylist()]


def _endpoints(rows: pd.DataFrame, spec: population.PopulationSpec) -> dict:
    """The endpoints as summary.json holds them (JSON round trip)."""
    summary = endpoints.summarise(rows, [a.label for a in spec.arms], "threshold",
                                  spec.horizon_s)
    return json.loads(json.dumps(summary, allow_nan=False, default=str))


def _uninterrupted(args: list[str], tmp: Path) -> tuple[population.PopulationSpec,
                                                         pd.DataFrame]:
    """The same trial computed directly: every infant of each arm in one batch, in this
    process, written and read through the same part files."""
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    spec = population_from_args(parser.parse_args(args))
    ref = tmp / "direct"
    for batch in population.plan(spec, set(), spec.patients):
        results.write_part(ref, population.run_population_batch(batch), spec.parameter_names,
                           population._types())
    return spec, results.read_results(ref)


def test_ctrl_c_then_rerun_with_a_killed_worker_equals_an_uninterrupted_run(
        tmp_path: Path) -> None:
    cohort = tmp_path / "pop.yaml"
    cohort.write_text(POPULATION)
    out = tmp_path / "trial"
    args = ["--cohort", str(cohort), "--policy", "none", "--references", "threshold",
            "--out", str(out)]
    cli = [str(CLI), "trial", *args, "--workers", "2", "--batch-size", "1", "--no-progress"]
    pipes = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, "text": True}

    # 1. Ctrl-C mid-trial.
    with ProcessGroup(env=dict(os.environ)) as pg:
        proc = pg.start(cli, **pipes)
        _wait_for(lambda: len(_parts(out)) >= 3, proc, "three finished infants")
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
    kept = len(_raw_ids(out))
    assert 3 <= kept < ROWS, f"{kept} rows: interrupt earlier (a bigger population?)"
    assert (f"trial: interrupted: {kept} of {ROWS} rows saved in {out / 'results'} (no report "
            "written); rerun the same command to resume") in err.splitlines(), err
    assert sorted(_raw_ids(out)) == sorted(set(_raw_ids(out)))  # complete, readable parts
    assert not (out / "report.html").exists() and not (out / "results.parquet").exists()

    # 2. Rerun: it resumes; SIGKILL one of its workers while the trial runs.
    before = set(_parts(out))
    with ProcessGroup(env=dict(os.environ)) as pg:
        proc = pg.start(cli, **pipes)
        _wait_for(lambda: bool(set(_parts(out)) - before), proc, "a first infant of the rerun")
        first_new = sorted(set(_parts(out)) - before)[0]
        victim = int(pq.read_table(first_new, columns=["worker"])["worker"][0].as_py()
                     .rpartition(":")[2])
        assert os.getpgid(victim) == proc.pid, "the worker must be the rerun's own process"
        assert len(_raw_ids(out)) <= ROWS - 4, "too late to kill a worker mid-trial"
        os.kill(victim, signal.SIGKILL)
        stdout, err = proc.communicate(timeout=TIMEOUT_S)
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    assert f"trial: resuming: {kept} of {ROWS} rows already in {out / 'results'}" in err
    ids = _raw_ids(out)
    assert sorted(ids) == list(range(ROWS)), "every (infant, arm) row exactly once"
    rows = pd.read_parquet(out / "results.parquet")
    assert (rows["status"] == "ok").all()

    # 3. Equal to the uninterrupted trial: rows (values and types) and every endpoint.
    spec, direct = _uninterrupted(args, tmp_path)
    assert direct["failed"].any() and direct["censored"].any()  # both kinds are scored
    pd.testing.assert_frame_equal(rows.drop(columns=MACHINE), direct.drop(columns=MACHINE))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] and summary["reference"] == "threshold"
    assert {k: summary[k] for k in ("arms", "versus_reference")} == {
        k: v for k, v in _endpoints(direct, spec).items() if k in ("arms", "versus_reference")}
    assert "report:" in stdout
