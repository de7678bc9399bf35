"""A population trial in process: wall time, real-time factor per core per arm.

    scripts/with_ros_env .venv/bin/python bench/population_trial.py [--patients 200]
        [--hours 4] [--workers 2] [--arms threshold,none,fixed,pi] [--observation truth]

The population is config/cohorts/high_cw_population.yaml (its first --patients
infants, horizon --hours), every infant in every arm on the embedded Dask
LocalCluster.  Per arm: simulated hours / CPU seconds of its rows (the real-time
factor per core, unaffected by other load on the machine).  Baseline measured in
the same run: one infant without a controller on the batch loop (BATCH cut), per
core.  Targets (issue 16): 200 x 4 arms at 4 h in < 15 min on 2 cores; in-process
arms >= 5,000x real time per core.  Last line: JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=200)
    ap.add_argument("--hours", type=float, default=4.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--arms", default="threshold,none,fixed,pi")
    ap.add_argument("--observation", default="truth", choices=("truth", "device"))
    args = ap.parse_args()

    from preterm_lung_sim.cohort import results
    from preterm_lung_sim.cohort.spec import load_cohort
    from preterm_lung_sim.interface.scenario import load_scenario
    from preterm_lung_sim.runner.engine import run_scenario
    from preterm_lung_sim.trial.population import ArmSpec, make_population, run_population

    cohort = load_cohort(REPO / "config/cohorts/high_cw_population.yaml")
    cohort = dataclasses.replace(cohort, patients=args.patients,
                                 requested_patients=args.patients)
    names = [a.strip() for a in args.arms.split(",") if a.strip()]
    arms = [ArmSpec(n, n, (), args.observation, reference=i > 0) for i, n in enumerate(names)]
    spec = make_population(cohort, arms, args.hours)

    scen = load_scenario({"table5": "s3", "parameters": {"interventions.cpap_trigger_f_rec": 0.0}})
    run_scenario(scen, max_hours=0.01)
    t = time.process_time()
    base = run_scenario(scen, max_hours=1.0)
    baseline = base.simulated_s / (time.process_time() - t)

    load = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        stats = run_population(spec, Path(tmp) / "out", n_workers=args.workers, progress=True)
        wall = time.perf_counter() - t0
        rows = results.read_results(Path(tmp) / "out")
    out: dict[str, object] = {
        "patients": args.patients, "arms": names, "hours": args.hours,
        "workers": args.workers, "observation": args.observation,
        "wall_s": round(wall, 1), "rows": int(len(rows)),
        "failed_batches": len(stats.failed_batches),
        "load_average_1min_start": round(load, 2),
        "load_average_1min_end": round(os.getloadavg()[0], 2),
        "baseline_batch_rtf_per_core": round(baseline, 1),
    }
    for name in names:
        part = rows[rows["arm"] == name]
        sim = float(part["observed_s"].sum())
        cpu = float(part["cpu_s"].sum())
        rtf = sim / cpu if cpu > 0 else float("nan")
        out[f"{name}_rtf_per_core"] = round(rtf, 1)
        out[f"{name}_sim_h"] = round(sim / 3600.0, 1)
        print(f"{name:>10}: {sim / 3600:8.1f} sim h in {cpu:7.1f} CPU s = {rtf:7,.0f}x per core "
              f"({rtf / baseline:.2f} of the batch loop)")
    print(f"wall {wall:.1f} s for {len(rows)} rows on {args.workers} workers (load "
          f"{load:.1f} -> {os.getloadavg()[0]:.1f}); batch loop {baseline:,.0f}x per core")
    print(json.dumps(out))


if __name__ == "__main__":
    main()
