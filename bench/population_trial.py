"""A population trial in process: wall time, real-time factor per core per arm.

    .venv/bin/python bench/population_trial.py [--patients 200] [--hours 4]
        [--workers 2] [--arms threshold,none,fixed,pi] [--observation truth]
        [--baseline-rev REV [--rounds N]]

The population is config/cohorts/high_cw_population.yaml (its first --patients
infants, horizon --hours), every infant in every arm on the embedded Dask
LocalCluster.  Per arm: simulated hours / CPU seconds of its rows (the real-time
factor per core: CPU time, so less sensitive to other load on the machine than
wall time, though a loaded machine still slows every core).  Also measured in
the same run: one infant without a controller on the batch loop (BATCH cut,
5000 breaths per step), per core.  Targets (issue 16): 200 x 4 arms at 4 h in
< 15 min on 2 cores; in-process arms >= 5,000x real time per core.

``--baseline-rev REV``: the same trial with the package (and its config/) as
committed at REV (``git archive`` into a temporary directory), in alternation
with the working tree's package, ``--rounds`` times each (a child process per
run, its Dask workers import that package first), so a before/after of a speed
change is measured under the same load; the figures of each build are summed
over its rounds and the current/baseline ratio printed per arm.

``--ros-beds N`` (in the ROS environment): also N lockstep beds of a ROS arm
(threshold_controller, 0.5 h each): the per-bed real-time factor before (rclpy's
SingleThreadedExecutor) and after (EventsExecutor, decision period 1 and 4) in
alternation, as ``ros_arm_*`` keys (bench/ros_arm_speed.py; goal 1,000x per bed).

Last line: JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))  # ros_arm_speed, baseline_tree
PACKAGE_PARENT = REPO / "src" / "preterm_lung_sim"  # holds the preterm_lung_sim package

from baseline_tree import extract, python_env  # noqa: E402


def run_trial(args: argparse.Namespace) -> dict[str, object]:
    """One trial with the importable package; the figures as a dict (also printed)."""
    import preterm_lung_sim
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
        "package": str(Path(preterm_lung_sim.__file__).parent),
        "patients": args.patients, "arms": names, "hours": args.hours,
        "workers": args.workers, "observation": args.observation,
        "wall_s": round(wall, 1), "rows": int(len(rows)),
        "failed_batches": len(stats.failed_batches),
        "load_average_1min_start": round(load, 2),
        "load_average_1min_end": round(os.getloadavg()[0], 2),
        "batch_loop_rtf_per_core": round(baseline, 1),
    }
    for name in names:
        part = rows[rows["arm"] == name]
        sim = float(part["observed_s"].sum())
        cpu = float(part["cpu_s"].sum())
        rtf = sim / cpu if cpu > 0 else float("nan")
        out[f"{name}_rtf_per_core"] = round(rtf, 1)
        out[f"{name}_sim_h"] = round(sim / 3600.0, 2)
        out[f"{name}_cpu_s"] = round(cpu, 2)
        print(f"{name:>10}: {sim / 3600:8.1f} sim h in {cpu:7.1f} CPU s = {rtf:7,.0f}x per core "
              f"({rtf / baseline:.2f} of the batch loop)")
    print(f"wall {wall:.1f} s for {len(rows)} rows on {args.workers} workers (load "
          f"{load:.1f} -> {os.getloadavg()[0]:.1f}); batch loop {baseline:,.0f}x per core")
    return out


def child(package_parent: Path, args: argparse.Namespace) -> dict[str, object]:
    """One trial in a child process importing the package under ``package_parent``."""
    env = python_env(package_parent)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child",
           "--patients", str(args.patients), "--hours", str(args.hours),
           "--workers", str(args.workers), "--arms", args.arms,
           "--observation", args.observation]
    proc = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, text=True, check=True)
    print(proc.stdout.rstrip(), flush=True)
    result: dict[str, object] = json.loads(proc.stdout.strip().splitlines()[-1])
    if Path(str(result["package"])).parent.resolve() != package_parent.resolve():
        raise SystemExit(f"the child imported {result['package']}, not {package_parent}")
    return result


def compare(args: argparse.Namespace) -> dict[str, object]:
    """Baseline (REV) and current (working tree) in alternation; the summed figures."""
    names = [a.strip() for a in args.arms.split(",") if a.strip()]
    runs: dict[str, list[dict[str, object]]] = {"baseline": [], "current": []}
    with tempfile.TemporaryDirectory() as tmp:
        builds = {"baseline": extract(args.baseline_rev, Path(tmp) / "baseline", config=True),
                  "current": PACKAGE_PARENT}
        for r in range(args.rounds):
            order = ("baseline", "current") if r % 2 == 0 else ("current", "baseline")
            for build in order:
                print(f"--- round {r + 1}/{args.rounds}: {build}", flush=True)
                runs[build].append(child(builds[build], args))
    out: dict[str, object] = {
        "patients": args.patients, "arms": names, "hours": args.hours,
        "workers": args.workers, "observation": args.observation,
        "baseline_rev": args.baseline_rev, "rounds": args.rounds,
        "load_average_1min": [r["load_average_1min_start"] for b in runs.values() for r in b],
    }
    for build, results in runs.items():
        out[f"{build}_wall_s"] = [r["wall_s"] for r in results]
        out[f"{build}_batch_loop_rtf_per_core"] = round(
            sum(float(str(r["batch_loop_rtf_per_core"])) for r in results) / len(results), 1)
    print(f"{'arm':>10}  {'baseline':>9}  {'current':>9}  current/baseline  (x real time "
          "per core, summed over rounds)")
    for name in names:
        rtf = {}
        for build, results in runs.items():
            sim = sum(float(str(r[f"{name}_sim_h"])) for r in results) * 3600.0
            cpu = sum(float(str(r[f"{name}_cpu_s"])) for r in results)
            rtf[build] = sim / cpu if cpu > 0 else float("nan")
            out[f"{build}_{name}_rtf_per_core"] = round(rtf[build], 1)
        ratio = rtf["current"] / rtf["baseline"]
        out[f"{name}_speedup"] = round(ratio, 3)
        print(f"{name:>10}  {rtf['baseline']:9,.0f}  {rtf['current']:9,.0f}  {ratio:16.2f}")
    return out


def ros_arm(args: argparse.Namespace) -> dict[str, object]:
    """``--ros-beds N``: the per-bed real-time factor of a ROS arm in lockstep (N beds of
    threshold_controller, 0.5 h each), before (SingleThreadedExecutor) and after
    (EventsExecutor; decision period 1 and 4) in alternation: bench/ros_arm_speed.py."""
    import ros_arm_speed

    ns = argparse.Namespace(patients=args.ros_beds, hours=0.5, periods="1,4",
                            controller="threshold_controller", domain=args.ros_domain)
    with tempfile.TemporaryDirectory(prefix="ros_arm_") as tmp:
        res = ros_arm_speed.speed(ns, Path(tmp))
    res.pop("beds")
    return {f"ros_arm_{k}": v for k, v in res.items()}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--patients", type=int, default=200)
    ap.add_argument("--hours", type=float, default=4.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--arms", default="threshold,none,fixed,pi")
    ap.add_argument("--observation", default="truth", choices=("truth", "device"))
    ap.add_argument("--ros-beds", type=int, default=0,
                    help="also this many lockstep beds of a ROS arm: per-bed real-time "
                         "factor before/after (bench/ros_arm_speed.py; needs the ROS env)")
    ap.add_argument("--ros-domain", type=int, default=205)
    ap.add_argument("--baseline-rev", default=None,
                    help="also run the package as committed at REV, in alternation")
    ap.add_argument("--rounds", type=int, default=1,
                    help="with --baseline-rev: runs of each build (alternating order)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    out = compare(args) if args.baseline_rev and not args.child else run_trial(args)
    if args.ros_beds:
        out.update(ros_arm(args))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
