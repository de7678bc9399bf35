"""Wall time of a controller trial (default: the table5 suite against threshold_controller).

    scripts/with_ros_env .venv/bin/python bench/trial_speed.py [--suite table5]
        [--ros-run preterm_lung_sim threshold_controller] [--scenarios s11 s13] [--jobs 2]

Runs ``preterm-lung trial`` (lockstep, publish_mode breaths, no reference
controllers), then the same scenarios in-process with the core's own CPAP
trigger (what ``preterm-lung simulate`` does) as the baseline measured in the
same run.  Prints the trial's wall time against the issue's goal (table5 in
< 10 min on 2 cores), the simulated hours, the real-time factor per bed (from
the patient's own log: first breath to the end, i.e. without process start-up)
and, for rows whose controller replaces the paper's rule exactly (s9-s14 with
the threshold / cpap_controller reference), the TTF difference to the batch
run.  Last line: JSON.

``--baseline-tree REV`` runs the same trial with the whole package (CLI, trial,
patient node, controllers, model) and its ``config/`` as committed at REV and as
committed at ``--current-rev`` (default HEAD), each extracted with ``git archive``
(bench/baseline_tree.py) and imported first by every process of the trial, in
alternation for ``--rounds`` rounds after one unmeasured trial of each (a fresh tree
compiles its numba kernels on its first run): a before/after under the same load.  It
prints the wall time and the per-bed real-time factor of both and their ratio.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from baseline_tree import check_imports, extract, python_env

REPO = Path(__file__).resolve().parent.parent
CLI = REPO / ".venv" / "bin" / "preterm-lung"
GOAL_WALL_S = 600.0
LOG_TIME = re.compile(r"^\[\w+\] \[(\d+\.\d+)\]")
#: What every process of a baseline-tree trial must import from the extracted package.
TRIAL_MODULES = ("preterm_lung_sim.cli.main", "preterm_lung_sim.nodes.patient_node",
                 "preterm_lung_sim.nodes.reference_controllers")


def bed_rtf(log: Path) -> tuple[float, float] | None:
    """(simulated s, wall s) from 'running at' to the last line of a patient log."""
    lines = log.read_text(errors="replace").splitlines()
    start = next((ln for ln in lines if "running at sim_time_s" in ln), None)
    end = next((ln for ln in reversed(lines) if "stopping at t =" in ln), None)
    if start is None or end is None:
        return None
    m0, m1 = LOG_TIME.match(start), LOG_TIME.match(end)
    sim = re.search(r"stopping at t = ([0-9.]+) s", end)
    if not (m0 and m1 and sim):
        return None
    return float(sim.group(1)), float(m1.group(1)) - float(m0.group(1))


def run_trial(args: argparse.Namespace, out: Path, env: Mapping[str, str]) -> dict[str, Any]:
    """One ``preterm-lung trial`` under ``env``: its wall time and per-scenario rows."""
    cmd = [str(CLI), "trial", "--ros-run", *args.ros_run, "--suite", args.suite,
           "--references", "", "--out", str(out), "--force", "--no-progress",
           "--jobs", str(args.jobs), "--base-domain-id", str(args.base_domain_id)]
    if args.scenarios:
        cmd += ["--scenarios", *args.scenarios]
    if args.domain_span:
        cmd += ["--domain-span", str(args.domain_span)]
    print("running:", " ".join(cmd), flush=True)
    load = os.getloadavg()[0]
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=dict(env))
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise SystemExit(f"trial failed (exit {proc.returncode}):\n{proc.stderr}")
    card = json.loads((out / "scorecard.json").read_text())
    label = card["controller"]["label"]
    rows, sim_total = [], 0.0
    for row in card["scenarios"]:
        r = row["results"][label]
        sim_total += r.get("scored_span_s") or 0.0
        log = out / "beds" / row["name"] / label / "patient.log"
        measured = bed_rtf(log) if log.is_file() else None
        rows.append({"scenario": row["name"], "status": r["status"], "ttf_s": r["ttf_s"],
                     "horizon_h": row["horizon_h"],
                     "bed_rtf": round(measured[0] / measured[1], 1) if measured else None})
    rtfs = sorted(e["bed_rtf"] for e in rows if e["bed_rtf"])
    return {"controller": label, "wall_s": round(wall, 1), "simulated_s": sim_total,
            "bed_rtf_median": rtfs[len(rtfs) // 2] if rtfs else None,
            "bed_rtf_min": rtfs[0] if rtfs else None, "rows": rows,
            "load_average_1min_start": round(load, 2)}


def batch_reference(rows: list[dict[str, Any]]) -> tuple[dict[str, float | None], float]:
    """The TTF of the rows with the paper's own CPAP rule (s9-s14) run in process as
    ``simulate`` runs them (the one loop, no ROS), and the wall time spent."""
    from preterm_lung_sim.interface.scenario import load_scenario
    from preterm_lung_sim.model.scenarios import TABLE5
    from preterm_lung_sim.runner.engine import run_batch

    ttf: dict[str, float | None] = {}
    t0 = time.monotonic()
    for entry in rows:
        cell = TABLE5.get(entry["scenario"])
        if cell is not None and cell.cpap_trigger_f_rec > 0:
            outcome, _ = run_batch(load_scenario(entry["scenario"], variant="constant"),
                                   max_hours=entry["horizon_h"])
            ttf[entry["scenario"]] = outcome.ttf_s
    return ttf, time.monotonic() - t0


def compare_to_batch(rows: list[dict[str, Any]], batch: dict[str, float | None]) -> None:
    """``batch_ttf_s`` and ``ttf_vs_batch_pct`` (%) on the rows the batch run has."""
    for entry in rows:
        if entry["scenario"] in batch:
            entry["batch_ttf_s"] = ref = batch[entry["scenario"]]
            if ref and entry["ttf_s"]:
                entry["ttf_vs_batch_pct"] = round((entry["ttf_s"] / ref - 1.0) * 100.0, 3)


def print_rows(build: str, rows: list[dict[str, Any]]) -> None:
    for e in rows:
        print(f"[{build}] {e['scenario']:>6}  {e['status']:>9}  TTF {e['ttf_s']}  "
              f"batch {e.get('batch_ttf_s')}  diff {e.get('ttf_vs_batch_pct')}%  "
              f"bed {e['bed_rtf']}x", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="table5")
    ap.add_argument("--ros-run", nargs=2, default=["preterm_lung_sim", "threshold_controller"])
    ap.add_argument("--scenarios", nargs="+")
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--base-domain-id", type=int, default=170)
    ap.add_argument("--domain-span", type=int, default=0, help="(0: the trial's default)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--baseline-tree", default=None,
                    help="also run the whole package and config/ of this git revision "
                    "(e.g. the last main before a change), in alternation")
    ap.add_argument("--current-rev", default="HEAD",
                    help="with --baseline-tree: the revision measured as current")
    ap.add_argument("--rounds", type=int, default=1,
                    help="with --baseline-tree: trials of each build (alternating order)")
    args = ap.parse_args()
    if args.rounds < 1:
        ap.error("--rounds must be >= 1")
    scratch = Path(tempfile.mkdtemp(prefix="trial_speed_"))
    out_root = args.out or scratch
    builds: dict[str, dict[str, str]] = {"installed": dict(os.environ)}
    try:
        if args.baseline_tree:
            builds = {}
            for name, rev in (("current", args.current_rev), ("baseline", args.baseline_tree)):
                try:
                    pkg = extract(rev, scratch / "tree" / name, config=True)
                except subprocess.CalledProcessError as exc:
                    ap.error(f"git archive {rev}: "
                             f"{exc.stderr.decode(errors='replace').strip()}")
                builds[name] = python_env(pkg)
                check_imports(pkg, builds[name], *TRIAL_MODULES)
            for name, env in builds.items():  # compiles and caches the tree's numba kernels
                print(f"--- warm-up (not measured): {name}", flush=True)
                run_trial(args, scratch / f"warmup-{name}", env)
        runs: dict[str, list[dict[str, Any]]] = {name: [] for name in builds}
        for r in range(args.rounds if args.baseline_tree else 1):
            order = list(builds) if r % 2 == 0 else list(reversed(builds))
            for name in order:
                print(f"--- round {r + 1}: {name}", flush=True)
                runs[name].append(run_trial(args, out_root / f"{name}-{r + 1}", builds[name]))
        first = next(iter(runs.values()))[0]
        batch, batch_wall = batch_reference(first["rows"])
        for name, results in runs.items():
            for res in results:
                compare_to_batch(res["rows"], batch)
                print_rows(name, res["rows"])
    finally:
        if args.out is None:
            shutil.rmtree(scratch, ignore_errors=True)
    result: dict[str, Any] = {"suite": args.suite, "scenarios": args.scenarios,
                              "jobs": args.jobs, "controller": first["controller"],
                              "beds": len(first["rows"]), "goal_wall_s": GOAL_WALL_S,
                              "simulated_h": round(first["simulated_s"] / 3600.0, 2),
                              "baseline_batch_wall_s_s9_s14": round(batch_wall, 1)}
    if args.baseline_tree:
        result["revisions"] = {"current": args.current_rev, "baseline": args.baseline_tree}
        result["rounds"] = args.rounds
    for name, results in runs.items():
        walls = [res["wall_s"] for res in results]
        prefix = "" if name == "installed" else f"{name}_"
        result.update({
            f"{prefix}wall_s": walls if len(walls) > 1 or prefix else walls[0],
            f"{prefix}bed_rtf_median": [res["bed_rtf_median"] for res in results],
            f"{prefix}suite_real_time_factor": round(
                sum(res["simulated_s"] for res in results) / sum(walls), 1),
            f"{prefix}ttf_s": {e["scenario"]: e["ttf_s"] for e in results[0]["rows"]},
            f"{prefix}max_abs_ttf_vs_batch_pct": max(
                (abs(e["ttf_vs_batch_pct"]) for res in results for e in res["rows"]
                 if "ttf_vs_batch_pct" in e), default=None),
            f"{prefix}load_average_1min_start": [res["load_average_1min_start"]
                                                 for res in results]})
        print(f"[{name}] trial wall {', '.join(f'{w:.1f}' for w in walls)} s for "
              f"{result['simulated_h']} simulated h each "
              f"({result[f'{prefix}suite_real_time_factor']}x overall; bed median "
              f"{result[f'{prefix}bed_rtf_median']}x); goal {GOAL_WALL_S:.0f} s")
    if args.baseline_tree:
        cur, base = sum(result["current_wall_s"]), sum(result["baseline_wall_s"])
        result["wall_current_over_baseline"] = round(cur / base, 3)
        rtf_cur = [x for x in result["current_bed_rtf_median"] if x]
        rtf_base = [x for x in result["baseline_bed_rtf_median"] if x]
        if rtf_cur and rtf_base:
            result["bed_rtf_current_over_baseline"] = round(
                (sum(rtf_cur) / len(rtf_cur)) / (sum(rtf_base) / len(rtf_base)), 3)
        print(f"current / baseline: wall {result['wall_current_over_baseline']}, bed "
              f"real-time factor {result.get('bed_rtf_current_over_baseline')}")
    else:
        result["wall_vs_goal"] = round(result["wall_s"] / GOAL_WALL_S, 3)
        result["rows"] = first["rows"]
    result["load_average_1min_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
