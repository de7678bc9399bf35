"""Cohort engine scaling: 2 Dask workers vs 1, scheduling overhead, 1,000 patients.

Run: ``scripts/with_ros_env .venv/bin/python bench/cohort_scaling.py [--patients 1000]``.
Everything is measured in this run, on this machine, with the distributions
of ``config/cohorts/high_cw_variability.yaml`` (arm ``no_cpap`` = Table 5 s3,
high C_w, to failure):

1. **baseline**: the same patients run serially in this process with
   :func:`worker.run_patient` (no Dask, no Parquet);
2. **1 worker / 2 workers**: a LocalCluster with that many single-threaded
   worker processes (started and warmed up before the clock starts), the same
   patients through :func:`engine.run_cohort` (batches, Parquet parts);
   throughput ratio 2 vs 1 (goal >= 1.8x). Serial, 1 and 2 workers alternate
   for ``--rounds`` rounds and the best of each counts (see :func:`scaling`);
3. **scheduling overhead per patient**: (1-worker wall - serial wall) / patients,
   i.e. everything Dask, pickling and Parquet add to a patient on one core;
4. **1,000 patients to failure on 2 workers** (goal < 3 min), cluster start
   included, as a user of ``preterm-lung cohort`` would see it;
5. **on paper**: 1,000,000 patients on 100 workers from the measured CPU time per
   patient (process time: what a dedicated core would spend) and the measured
   worker idle time per patient.

The machine may be shared: the 1-minute load average is printed before and
after each part. The last line is one JSON object.

``--baseline-tree REV``: instead, the same ``--ab-patients`` run serially and on 2
workers with the package (and its ``config/``) as committed at REV and at
``--current-rev`` (default HEAD), each extracted with ``git archive``
(bench/baseline_tree.py) and imported by a child process of this script, in
alternation for ``--ab-rounds`` rounds; the best of each and the ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml
from baseline_tree import check_imports, extract, python_env

from preterm_lung_sim.cohort import results
from preterm_lung_sim.cohort.engine import open_client, run_cohort
from preterm_lung_sim.cohort.sampling import design
from preterm_lung_sim.cohort.spec import CohortSpec, spec_from_mapping

try:
    from preterm_lung_sim.cohort.worker import run_patient
except ImportError:  # a --baseline-tree child of a revision before cohort/runner.py's rename
    from preterm_lung_sim.cohort.runner import run_patient  # type: ignore[no-redef]

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "config" / "cohorts" / "high_cw_variability.yaml"


def load() -> float:
    return os.getloadavg()[0]


def high_cw_spec(patients: int, seed: int = 1) -> CohortSpec:
    body = yaml.safe_load(EXAMPLE.read_text())["/**"]["ros__parameters"]
    body["cohort"].update(patients=patients, seed=seed, batch_size=0)
    body["arms"] = {"no_cpap": body["arms"]["no_cpap"]}
    return spec_from_mapping(body, source=str(EXAMPLE), default_name="bench")


def serial_wall(spec: CohortSpec) -> tuple[float, float]:
    """(wall s, summed per-patient s) of every patient run in this process."""
    values = spec.arm_values(0, design(spec))
    arm = spec.arms[0]
    run_patient(arm.base, {}, 0.001)  # load the compiled kernels first
    start = time.perf_counter()
    cpu = 0.0
    for row in values:
        out = run_patient(arm.base, dict(zip(spec.parameter_names, map(float, row),
                                             strict=True)), arm.max_hours)
        assert out["status"] == "ok", out["message"]
        cpu += out["cpu_s"]
    return time.perf_counter() - start, cpu


def dask_run(client: Any, spec: CohortSpec, workers: int, tmp: Path,
             batch_size: int | None = None) -> dict[str, Any]:
    """One timed run of ``spec`` on an open (warmed-up) client of ``workers`` processes."""
    out = tmp / f"run-{time.monotonic_ns()}"
    stats = run_cohort(spec, out, client=client, batch_size=batch_size)
    rows = results.read_results(out)
    shutil.rmtree(out, ignore_errors=True)
    assert stats.complete and (rows["status"] == "ok").all()
    busy = float(rows["wall_s"].sum())
    cpu = float(rows["cpu_s"].sum())
    return {"wall_s": stats.wall_s, "batch_size": stats.batch_size,
            "patients_per_s": spec.n_rows / stats.wall_s,
            "wall_s_per_patient": float(rows["wall_s"].mean()),
            "cpu_s_per_patient": float(rows["cpu_s"].mean()),
            # worker time not spent inside a patient: scheduling, transfer, the
            # tail where one worker is idle
            "idle_ms_per_patient": (stats.wall_s * workers - busy) / spec.n_rows * 1e3,
            # CPU the patients actually got per wall second: < workers when the
            # machine is shared (the other load takes the rest)
            "cores_obtained": cpu / stats.wall_s,
            "load_avg_1min": load()}


def scaling(spec: CohortSpec, rounds: int) -> dict[str, Any]:
    """Serial, 1 worker and 2 workers, alternated ``rounds`` times; the best of each.

    Alternating (serial, 1, 2, serial, 1, 2, ...) with both clusters kept up and
    keeping each configuration's fastest round means a burst of other load on the
    shared machine does not decide the comparison.
    """
    tmp = Path(tempfile.mkdtemp(prefix="cohort-bench-"))
    runs: dict[str, list[dict[str, Any]]] = {"serial": [], "1": [], "2": []}
    try:
        with open_client(None, 1) as c1, open_client(None, 2) as c2:
            for client, workers in ((c1, 1), (c2, 2)):
                warm = dataclasses.replace(spec, patients=workers, name=f"warm{workers}")
                run_cohort(warm, tmp / f"warm{workers}", client=client, batch_size=1)
            for i in range(rounds):
                wall, cpu = serial_wall(spec)
                runs["serial"].append({"wall_s": wall, "cpu_s_per_patient": cpu / spec.n_rows,
                                       "load_avg_1min": load()})
                runs["1"].append(dask_run(c1, spec, 1, tmp, batch_size=4))
                runs["2"].append(dask_run(c2, spec, 2, tmp, batch_size=4))
                print(f"  round {i + 1}: serial {wall:.2f} s, 1 worker "
                      f"{runs['1'][-1]['wall_s']:.2f} s, 2 workers {runs['2'][-1]['wall_s']:.2f} s"
                      f"  [load {load():.2f}]")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    best = {k: min(v, key=lambda r: r["wall_s"]) for k, v in runs.items()}
    return {"best": best, "rounds": runs}


def cold_1000(spec: CohortSpec, workers: int) -> dict[str, Any]:
    """The CLI's path: start the cluster, run, all included."""
    tmp = Path(tempfile.mkdtemp(prefix="cohort-bench-"))
    try:
        start = time.perf_counter()
        stats = run_cohort(spec, tmp / "run", n_workers=workers, progress=sys.stderr.isatty())
        wall = time.perf_counter() - start
        rows = results.read_results(tmp / "run")
        return {"wall_s": wall, "engine_wall_s": stats.wall_s, "rows": len(rows),
                "cores_obtained": float(rows["cpu_s"].sum()) / wall,
                "failed": int(rows["failed"].sum()), "batch_size": stats.batch_size,
                "ttf_median_h": float(rows["ttf_s"].median() / 3600.0),
                "wall_s_per_patient": float(rows["wall_s"].mean()),
                "cpu_s_per_patient": float(rows["cpu_s"].mean())}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def ab_child(patients: int) -> dict[str, Any]:
    """One round of a --baseline-tree comparison, in the package this process imports."""
    import preterm_lung_sim

    spec = high_cw_spec(patients, seed=2)
    wall, cpu = serial_wall(spec)
    tmp = Path(tempfile.mkdtemp(prefix="cohort-bench-"))
    try:
        with open_client(None, 2) as client:
            warm = dataclasses.replace(spec, patients=2, name="warm2")
            run_cohort(warm, tmp / "warm2", client=client, batch_size=1)
            two = dask_run(client, spec, 2, tmp, batch_size=4)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"package": preterm_lung_sim.__file__, "serial_wall_s": wall,
            "serial_ms_per_patient": wall / spec.n_rows * 1e3,
            "serial_cpu_ms_per_patient": cpu / spec.n_rows * 1e3,
            "two_workers_wall_s": two["wall_s"], "two_workers_patients_per_s":
            two["patients_per_s"], "load_avg_1min": load()}


def ab_compare(args: argparse.Namespace) -> dict[str, Any]:
    """Current and baseline trees in alternation, each round in a child process."""
    scratch = Path(tempfile.mkdtemp(prefix="cohort-ab-"))
    try:
        envs = {}
        for name, rev in (("current", args.current_rev), ("baseline", args.baseline_tree)):
            pkg = extract(rev, scratch / name, config=True)
            envs[name] = python_env(pkg)
            check_imports(pkg, envs[name], "preterm_lung_sim.cohort.engine")
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in envs}
        cmd = [sys.executable, str(Path(__file__).resolve()), "--ab-child",
               "--ab-patients", str(args.ab_patients)]
        for r in range(args.ab_rounds):
            for name in (list(envs) if r % 2 == 0 else list(reversed(envs))):
                out = subprocess.run(cmd, env=envs[name], check=True, capture_output=True,
                                     text=True).stdout
                res = json.loads(out.strip().splitlines()[-1])
                runs[name].append(res)
                print(f"  round {r + 1} {name}: serial {res['serial_ms_per_patient']:.1f} "
                      f"ms/patient, 2 workers {res['two_workers_patients_per_s']:.2f} "
                      f"patients/s  [load {res['load_avg_1min']:.2f}]", flush=True)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    result: dict[str, Any] = {"revisions": {"current": args.current_rev,
                                            "baseline": args.baseline_tree},
                              "patients": args.ab_patients, "rounds": runs}
    for name, rs in runs.items():
        result[f"{name}_serial_ms_per_patient"] = min(x["serial_ms_per_patient"] for x in rs)
        result[f"{name}_serial_cpu_ms_per_patient"] = min(x["serial_cpu_ms_per_patient"]
                                                          for x in rs)
        result[f"{name}_two_workers_patients_per_s"] = max(x["two_workers_patients_per_s"]
                                                           for x in rs)
    result["serial_current_over_baseline"] = round(
        result["current_serial_ms_per_patient"] / result["baseline_serial_ms_per_patient"], 3)
    result["two_workers_throughput_current_over_baseline"] = round(
        result["current_two_workers_patients_per_s"]
        / result["baseline_two_workers_patients_per_s"], 3)
    print(f"best of {args.ab_rounds}: serial ms/patient current "
          f"{result['current_serial_ms_per_patient']:.1f} vs baseline "
          f"{result['baseline_serial_ms_per_patient']:.1f} "
          f"(x{result['serial_current_over_baseline']}); 2 workers patients/s current "
          f"{result['current_two_workers_patients_per_s']:.2f} vs baseline "
          f"{result['baseline_two_workers_patients_per_s']:.2f} "
          f"(x{result['two_workers_throughput_current_over_baseline']})")
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=1000, help="big run size (default 1000)")
    ap.add_argument("--scaling-patients", type=int, default=48,
                    help="patients for the 1-vs-2 worker comparison (default 48)")
    ap.add_argument("--rounds", type=int, default=3,
                    help="alternating rounds of serial / 1 / 2 workers (default 3)")
    ap.add_argument("--baseline-tree", default=None,
                    help="compare with the package of this git revision (see above)")
    ap.add_argument("--current-rev", default="HEAD")
    ap.add_argument("--ab-rounds", type=int, default=3)
    ap.add_argument("--ab-patients", type=int, default=48)
    ap.add_argument("--ab-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even if started with SIGINT ignored
    if args.ab_child or args.baseline_tree:
        print(f"load average (1 min) at start: {load():.2f}", flush=True)
        out = ab_child(args.ab_patients) if args.ab_child else ab_compare(args)
        print(json.dumps(out))
        return 0
    cores = os.cpu_count() or 1
    print(f"cores: {cores}; load average (1 min) at start: {load():.2f}")
    small = high_cw_spec(args.scaling_patients, seed=2)

    res = scaling(small, args.rounds)
    serial = res["best"]["serial"]
    one, two = res["best"]["1"], res["best"]["2"]
    serial_s = serial["wall_s"]
    print(f"serial, no Dask: {small.n_rows} patients in {serial_s:.2f} s "
          f"({serial_s / small.n_rows * 1e3:.1f} ms/patient; best of {args.rounds})")
    for name, r in (("1 worker", one), ("2 workers", two)):
        print(f"{name}: {r['wall_s']:.2f} s, {r['patients_per_s']:.2f} patients/s (batch "
              f"{r['batch_size']}, CPU obtained {r['cores_obtained']:.2f} cores, best of "
              f"{args.rounds})  [load {r['load_avg_1min']:.2f}]")
    ratio = two["patients_per_s"] / one["patients_per_s"]
    overhead_ms = (one["wall_s"] - serial_s) / small.n_rows * 1e3
    print(f"throughput 2 vs 1 workers: x{ratio:.2f} (goal >= 1.8)")
    print(f"scheduling overhead per patient (1-worker Dask - serial): {overhead_ms:.1f} ms "
          f"= {overhead_ms / (serial_s / small.n_rows * 1e3):.1%} of a patient; worker idle "
          f"time per patient (wall x workers - time in patients): 1 worker "
          f"{one['idle_ms_per_patient']:.1f} ms, 2 workers {two['idle_ms_per_patient']:.1f} ms")

    big = high_cw_spec(args.patients, seed=3)
    l0 = load()
    cold = cold_1000(big, 2)
    print(f"{big.n_rows} high-C_w patients to failure on 2 workers: {cold['wall_s']:.1f} s wall "
          f"incl. cluster start (goal < 180 s); {cold['failed']} failed, median TTF "
          f"{cold['ttf_median_h']:.3f} h, batch {cold['batch_size']}, CPU obtained "
          f"{cold['cores_obtained']:.2f} cores  "
          f"[load {l0:.2f} -> {load():.2f}]")

    # On paper: 1e6 patients on 100 dedicated workers, from the measured CPU time per
    # patient (process time, not inflated by other load) plus the measured worker idle
    # time per patient of the 2-worker run (scheduling, transfer, tail).
    cpu = cold["cpu_s_per_patient"]
    idle_s = max(two["idle_ms_per_patient"], 0.0) / 1e3
    ideal_s = 1e6 * cpu / 100
    paper_s = 1e6 * (cpu + idle_s) / 100
    print(f"on paper: 1,000,000 high-C_w patients on 100 workers: {paper_s / 60:.0f} min "
          f"({cpu * 1e3:.0f} ms CPU + {idle_s * 1e3:.0f} ms idle per patient; CPU alone "
          f"{ideal_s / 60:.0f} min); {1e6 / max(1, cold['batch_size']):.0f} tasks of "
          f"{cold['batch_size']}")
    result = {
        "cores": cores, "load_avg_1min_end": load(),
        "serial_ms_per_patient": serial_s / small.n_rows * 1e3,
        "serial_cpu_ms_per_patient": serial["cpu_s_per_patient"] * 1e3,
        "one_worker": one, "two_workers": two, "speedup_2_vs_1": ratio,
        "rounds": res["rounds"],
        "overhead_ms_per_patient": overhead_ms, "thousand": cold,
        "paper_1e6_on_100_workers_min": paper_s / 60.0,
        "paper_1e6_on_100_workers_cpu_only_min": ideal_s / 60.0,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
