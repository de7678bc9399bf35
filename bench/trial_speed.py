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
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
CLI = REPO / ".venv" / "bin" / "preterm-lung"
GOAL_WALL_S = 600.0
LOG_TIME = re.compile(r"^\[\w+\] \[(\d+\.\d+)\]")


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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default="table5")
    ap.add_argument("--ros-run", nargs=2, default=["preterm_lung_sim", "threshold_controller"])
    ap.add_argument("--scenarios", nargs="+")
    ap.add_argument("--jobs", type=int, default=0)
    ap.add_argument("--base-domain-id", type=int, default=170)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="trial_speed_")) / "trial"
    cmd = [str(CLI), "trial", "--ros-run", *args.ros_run, "--suite", args.suite,
           "--references", "", "--out", str(out), "--force", "--no-progress",
           "--jobs", str(args.jobs), "--base-domain-id", str(args.base_domain_id)]
    if args.scenarios:
        cmd += ["--scenarios", *args.scenarios]
    print("running:", " ".join(cmd), flush=True)
    t0 = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        print(proc.stderr, file=sys.stderr)
        return 1
    card = json.loads((out / "scorecard.json").read_text())
    label = card["controller"]["label"]

    from preterm_lung_sim.model.patient import Patient
    from preterm_lung_sim.model.scenarios import TABLE5, scenario_params

    rows = []
    sim_total = 0.0
    batch_wall = 0.0
    for row in card["scenarios"]:
        r = row["results"][label]
        sim_total += r.get("scored_span_s") or 0.0
        log = out / "beds" / row["name"] / label / "patient.log"
        measured = bed_rtf(log) if log.is_file() else None
        entry = {"scenario": row["name"], "status": r["status"], "ttf_s": r["ttf_s"],
                 "bed_rtf": round(measured[0] / measured[1], 1) if measured else None}
        cell = TABLE5.get(row["name"])
        if cell is not None and cell.cpap_trigger_f_rec > 0:
            tb = time.monotonic()
            patient = Patient(scenario_params(cell, "constant"))
            patient.run(row["horizon_h"])
            batch_wall += time.monotonic() - tb
            ref = patient.failure_time_s
            entry["batch_ttf_s"] = ref
            if ref and r["ttf_s"]:
                entry["ttf_vs_batch_pct"] = round((r["ttf_s"] / ref - 1.0) * 100.0, 3)
        rows.append(entry)
        print(f"{row['name']:>6}  {r['status']:>9}  TTF {r['ttf_s']}  "
              f"batch {entry.get('batch_ttf_s')}  diff {entry.get('ttf_vs_batch_pct')}%  "
              f"bed {entry['bed_rtf']}x", flush=True)
    rtfs = [e["bed_rtf"] for e in rows if e["bed_rtf"]]
    result = {
        "suite": args.suite, "controller": label, "beds": len(rows),
        "wall_s": round(wall, 1), "goal_wall_s": GOAL_WALL_S,
        "wall_vs_goal": round(wall / GOAL_WALL_S, 3),
        "simulated_h": round(sim_total / 3600.0, 2),
        "suite_real_time_factor": round(sim_total / wall, 1),
        "bed_rtf_median": sorted(rtfs)[len(rtfs) // 2] if rtfs else None,
        "bed_rtf_min": min(rtfs) if rtfs else None,
        "baseline_batch_wall_s_s9_s14": round(batch_wall, 1),
        "max_abs_ttf_vs_batch_pct": max((abs(e["ttf_vs_batch_pct"]) for e in rows
                                         if "ttf_vs_batch_pct" in e), default=None),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "rows": rows,
    }
    print(f"trial wall {wall:.1f} s for {result['simulated_h']} simulated h "
          f"({result['suite_real_time_factor']}x overall; bed median "
          f"{result['bed_rtf_median']}x); goal {GOAL_WALL_S:.0f} s -> "
          f"{result['wall_vs_goal']:.2f} of the goal; load {result['load_average_1min']}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
