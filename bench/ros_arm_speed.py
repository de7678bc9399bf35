"""ROS arms of a population trial: the real-time factor per bed in lockstep, and the
decision period N (issue 16).

    scripts/with_ros_env .venv/bin/python bench/ros_arm_speed.py [--patients 4]
        [--hours 0.5] [--periods 1,2,4] [--controller threshold_controller]
        [--score-patients 16] [--score-hours 2] [--domain 205]

Infants: the first ``--patients`` of config/cohorts/high_cw_population.yaml, each
as one bed (patient + ``ros2 run preterm_lung_sim CONTROLLER``, lockstep, breaths
mode, recorded and scored as in a trial: trial.bed.Bed).  Per bed: simulated
seconds / wall seconds from the patient's first breath to its end (its log, as
bench/trial_speed.py; process start-up excluded).  Builds, alternated per infant
so both see the same load:

* ``baseline``: as before (``PRETERM_EXECUTOR=single``: rclpy's
  SingleThreadedExecutor in the patient and the controller; the patient's own
  asynchronous publication mode), N = 1;
* ``events``: rclpy's EventsExecutor and the bed's synchronous publication for
  the patient (the defaults now), N = 1;
* ``events_nN``: EventsExecutor with ``decision_every_breaths`` N for each further
  N of ``--periods``.

Every bed's TTF and CPAP onset are checked against the same infant in process
(control.loop.run_policy with the same N): equal to the breath
(``ttf_mismatches`` lists any difference).  Then the scores:
``--score-patients`` infants in process, horizon ``--score-hours``, arms threshold
and pi, for every N: failures, RMST (mean min(TTF, horizon)), median TTF, CPAP
onset, and the per-infant TTF change against N = 1.  Target (issue 16): ROS arms
>= 1,000x per bed in lockstep.  Last line: JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
GOAL_RTF = 1000.0


def infants(n: int, hours: float) -> list[tuple[int, Any]]:
    """(sample index, TrialScenario) of the population's first ``n`` infants."""
    import dataclasses

    from preterm_lung_sim.cohort.spec import load_cohort
    from preterm_lung_sim.trial.population import (
        ArmSpec,
        make_population,
        plan,
        ros_scenario,
    )

    cohort = load_cohort(REPO / "config/cohorts/high_cw_population.yaml")
    cohort = dataclasses.replace(cohort, patients=n, requested_patients=n)
    spec = make_population(cohort, [ArmSpec("threshold", "threshold", (), "truth")], hours)
    out = []
    for batch in plan(spec, set(), n):
        for sample, values in zip(batch.sample_indices, batch.values, strict=True):
            sampled = dict(zip(batch.parameter_names, values, strict=True))
            out.append((sample, ros_scenario(cohort.arms[0], sampled, spec.horizon_s,
                                             f"infant_{sample}")))
    return out


def in_process(scenario: Any, policy: str, every: int) -> tuple[float | None, Any]:
    """TTF (None: censored) and the loop result of ``policy`` in process, period ``every``."""
    from preterm_lung_sim.control import load_controller
    from preterm_lung_sim.control.loop import run_policy, ttf_s

    result = run_policy(load_controller(policy), scenario.resolved(), "truth",
                        horizon_s=scenario.horizon_s, decision_every_breaths=every)
    return ttf_s(result), result


def run_bed(scenario: Any, controller: str, domain: int, every: int, executor: str,
            out: Path) -> dict[str, Any]:
    """One lockstep bed; its per-bed real-time factor and TTF."""
    from trial_speed import bed_rtf

    from preterm_lung_sim.trial.bed import PACKAGE, Bed, BedConfig, ControllerSpec
    from preterm_lung_sim.trial.bed import package_executable as exe
    from preterm_lung_sim.trial.suite_run import score_result

    shutil.rmtree(out, ignore_errors=True)
    env = {**os.environ, "PRETERM_EXECUTOR": executor}
    config = BedConfig(env=env, decision_every_breaths=every)
    bed = Bed(scenario, ControllerSpec.from_command(controller, str(exe(PACKAGE, controller))),
              out, domain, config, exe(PACKAGE, "patient_node"), threading.Event())
    if executor == "single":  # before: the patient's own publication mode (asynchronous)
        bed.patient_env = dict  # type: ignore[method-assign]
    load = os.getloadavg()[0]
    result = bed.run()
    entry, _ = score_result(result, scenario, config)
    timing = bed_rtf(out / "patient.log")
    sim, wall = timing if timing else (float("nan"), float("nan"))
    return {"status": entry["status"], "ttf_s": entry.get("ttf_s"),
            "cpap_onset_s": entry.get("cpap_onset_s"), "sim_s": sim,
            "wall_s": round(wall, 3), "rtf": round(sim / wall, 1) if wall == wall else None,
            "lockstep": result.lockstep, "load": round(load, 2),
            "fault": (result.fault.to_dict() if result.fault else None)}


def speed(args: argparse.Namespace, tmp: Path) -> dict[str, Any]:
    periods = [int(p) for p in args.periods.split(",")]
    builds = [("baseline", "single", 1)] + [
        ("events" if n == 1 else f"events_n{n}", "events", n) for n in periods]
    rows: dict[str, list[dict[str, Any]]] = {b: [] for b, _, _ in builds}
    policy = args.controller.removesuffix("_controller")
    mismatches = []
    for k, (sample, scen) in enumerate(infants(args.patients, args.hours)):
        order = builds if k % 2 == 0 else builds[::-1]
        for name, executor, every in order:
            row = run_bed(scen, args.controller, args.domain, every, executor,
                          tmp / f"{name}_{sample}")
            ref, loop = in_process(scen, policy, every)
            onset = next((t for t, v in loop.cpap_commands if v > 0), None)
            row.update(ttf_in_process_s=ref, cpap_onset_in_process_s=onset, sample=sample)
            if row["ttf_s"] != ref or row["cpap_onset_s"] != onset:
                mismatches.append((name, sample, row["ttf_s"], ref, row["cpap_onset_s"], onset))
            rows[name].append(row)
            print(f"infant {sample} {name:>10}: {row['status']:>8} TTF {row['ttf_s']} "
                  f"(in process {ref}), CPAP from {row['cpap_onset_s']} s (in process "
                  f"{onset}), {row['sim_s']:.0f} sim s in {row['wall_s']:.2f} s "
                  f"= {row['rtf']}x per bed (load {row['load']})", flush=True)
    out: dict[str, Any] = {"patients": args.patients, "hours": args.hours,
                           "controller": args.controller, "ttf_mismatches": mismatches}
    base = sum(r["sim_s"] for r in rows["baseline"]) / sum(r["wall_s"] for r in rows["baseline"])
    for name, _, _ in builds:
        sim = sum(r["sim_s"] for r in rows[name])
        wall = sum(r["wall_s"] for r in rows[name])
        rtf = sim / wall
        out[f"{name}_rtf_per_bed"] = round(rtf, 1)
        out[f"{name}_rtf_per_bed_median"] = round(
            statistics.median(r["rtf"] for r in rows[name]), 1)
        out[f"{name}_vs_baseline"] = round(rtf / base, 2)
        print(f"{name:>10}: {sim:8.0f} sim s in {wall:7.2f} wall s = {rtf:6,.0f}x per bed "
              f"({rtf / base:.2f} of the baseline; goal {GOAL_RTF:,.0f}x)")
    out["beds"] = rows
    return out


def scores(args: argparse.Namespace) -> dict[str, Any]:
    periods = sorted({1, *(int(p) for p in args.periods.split(","))})
    pop = infants(args.score_patients, args.score_hours)
    horizon = args.score_hours * 3600.0
    out: dict[str, Any] = {"score_patients": args.score_patients,
                           "score_hours": args.score_hours}
    print(f"scores in process: {len(pop)} infants, horizon {args.score_hours:g} h")
    print(f"{'arm':>9} {'N':>3} {'failed':>6} {'RMST h':>7} {'median TTF h':>12} "
          f"{'CPAP onset s':>12} {'dTTF vs N=1 (s): mean, max':>27}")
    for policy in ("threshold", "pi"):
        ttf: dict[int, list[float]] = {}
        for n in periods:
            values, onsets, failed = [], [], 0
            for _, scen in pop:
                t, result = in_process(scen, policy, n)
                failed += t is not None
                values.append(min(t, horizon) if t is not None else horizon)
                cpap = [tc for tc, v in result.cpap_commands if v > 0]
                if cpap:
                    onsets.append(cpap[0])
            ttf[n] = values
            diffs = [a - b for a, b in zip(values, ttf[1], strict=True)]
            fails = sorted(v for v in values if v < horizon)
            median = fails[len(fails) // 2] / 3600.0 if len(fails) > len(values) / 2 else None
            key = f"{policy}_n{n}"
            out[key] = {"failed": failed, "rmst_h": round(statistics.mean(values) / 3600, 4),
                        "median_ttf_h": None if median is None else round(median, 4),
                        "cpap_onset_mean_s": round(statistics.mean(onsets), 1) if onsets
                        else None,
                        "dttf_mean_s": round(statistics.mean(diffs), 1),
                        "dttf_max_abs_s": round(max(abs(d) for d in diffs), 1)}
            r = out[key]
            print(f"{policy:>9} {n:3d} {failed:6d} {r['rmst_h']:7.3f} "
                  f"{'-' if median is None else f'{median:.3f}':>12} "
                  f"{r['cpap_onset_mean_s'] or float('nan'):12.1f} "
                  f"{r['dttf_mean_s']:13.1f}, {r['dttf_max_abs_s']:.1f}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patients", type=int, default=4)
    ap.add_argument("--hours", type=float, default=0.5)
    ap.add_argument("--periods", default="1,2,4")
    ap.add_argument("--controller", default="threshold_controller")
    ap.add_argument("--domain", type=int, default=205)
    ap.add_argument("--score-patients", type=int, default=16)
    ap.add_argument("--score-hours", type=float, default=2.0)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--no-scores", action="store_true")
    args = ap.parse_args()
    out: dict[str, Any] = {"load_average_1min_start": round(os.getloadavg()[0], 2)}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="ros_arm_speed_") as tmp:
        if not args.no_speed:
            out.update(speed(args, Path(tmp)))
    if not args.no_scores:
        out.update(scores(args))
    out["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    out["wall_s"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
