"""``preterm-lung cohort``: virtual cohorts on Dask (local cluster or an existing one)."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import yaml

from .errors import CliError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "cohort", help="run a virtual cohort to failure on Dask; survival, quantiles, Sobol",
        description="Run every sampled patient of a cohort file in every arm (resuming what "
        "--out already holds), then write results.parquet, summary.json, report.md and PNGs.")
    p.add_argument("cohort_file", help="cohort YAML, e.g. config/cohorts/high_cw_variability.yaml")
    p.add_argument("--out", default=None,
                   help="output directory (default: cohorts/<cohort name>); rerun to resume")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="existing Dask scheduler, e.g. tcp://head:8786 (default: a local "
                   "cluster on 127.0.0.1)")
    p.add_argument("--workers", type=int, default=None,
                   help="local worker processes (default: one per core)")
    p.add_argument("--dashboard", action="store_true",
                   help="serve the Dask dashboard on 127.0.0.1:8787 (local cluster)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="patients per task (default: the file's, else automatic)")
    p.add_argument("--report-only", action="store_true",
                   help="only (re)write the summary and report from the rows on disk")
    p.add_argument("--export-patient", type=int, default=None, metavar="ID",
                   help="print one patient's full parameters as a scenario YAML (for "
                   "`preterm-lung simulate`) and exit")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_cohort)


def export_patient(spec: Any, patient_id: int) -> str:
    """Scenario YAML with every parameter of one row (``preterm-lung simulate FILE``)."""
    from preterm_lung_sim.cohort.sampling import design
    from preterm_lung_sim.model.params import to_flat_dict

    if not 0 <= patient_id < spec.n_rows:
        raise CliError(f"--export-patient = {patient_id}: must be in [0, {spec.n_rows - 1}]")
    arm = spec.arms[patient_id // spec.patients]
    sample = patient_id % spec.patients
    values = spec.arm_values(patient_id // spec.patients, design(spec))[sample]
    sampled = {n: float(v) for n, v in zip(spec.parameter_names, values, strict=True)}
    params = arm.params(sampled)  # ParameterError (one line) if inadmissible
    nested: dict[str, dict[str, Any]] = {}
    for name, value in to_flat_dict(params).items():
        group, _, key = name.partition(".")
        nested.setdefault(group, {})[key] = value
    header = (f"# cohort {spec.name}, patient {patient_id}: arm {arm.name} "
              f"({arm.describe()}), sample {sample}\n"
              "# run: preterm-lung simulate THIS_FILE (the horizon is the arm's)\n")
    document: dict[str, Any] = {"name": f"{spec.name}_{patient_id}",
                                "horizon_h": arm.max_hours, "parameters": nested}
    if arm.events:
        document["events"] = [e.to_mapping() for e in arm.events]
    return header + yaml.safe_dump(document, sort_keys=False)


def _print_summary(summary: dict[str, Any], out: Path) -> None:
    for name, arm in summary["arms"].items():
        q = arm["ttf_quantiles"]

        def h(key: str, arm: dict[str, Any] = arm, q: dict[str, Any] = q) -> str:
            v = q[key]["ttf_hours"]
            return f"> {arm['horizon_hours']:g}" if v is None else f"{v:.3g}"

        not_ok = sum(arm["not_ok"].values())
        print(f"{name}: {arm['ok']} ok ({arm['failed']} failed, {arm['censored']} censored), "
              f"{not_ok} not ok; TTF h median {h('q50')} [q05 {h('q05')}, q95 {h('q95')}]")
    for name, c in summary.get("paired", {}).items():
        ratio = "" if c["ttf_ratio_median"] is None else (
            f", median TTF ratio {c['ttf_ratio_median']:.3g} ({c['both_failed']} failed in both)")
        print(f"{name}: {c['longer']} of {c['pairs']} infants last longer, {c['shorter']} "
              f"shorter, {c['undecided']} undecided (censored){ratio}")
    for name, entry in summary.get("sobol", {}).items():
        if "parameters" in entry:
            ranked = sorted(entry["parameters"].items(), key=lambda kv: -kv[1]["ST"])
            print(f"{name} Sobol S_T: " + ", ".join(f"{k} {v['ST']:.2f}" for k, v in ranked))
        else:
            print(f"{name} Sobol: not computed: {entry['error']}")
    print(f"report: {out / 'report.md'}")


def cmd_cohort(args: argparse.Namespace) -> int:
    from preterm_lung_sim.cohort import results
    from preterm_lung_sim.cohort.spec import load_cohort

    spec = load_cohort(args.cohort_file)
    if args.export_patient is not None:
        sys.stdout.write(export_patient(spec, args.export_patient))
        return 0
    if args.workers is not None and args.workers < 1:
        raise CliError(f"--workers = {args.workers}: must be at least 1")
    if args.batch_size is not None and args.batch_size < 1:
        raise CliError(f"--batch-size = {args.batch_size}: must be at least 1")
    if args.scheduler is not None and args.workers is not None:
        raise CliError("--workers applies to the local cluster; not with --scheduler")
    out = Path(args.out) if args.out else Path("cohorts") / spec.name
    run_info: dict[str, Any] = {}
    if not args.report_only:
        from preterm_lung_sim.cohort.engine import run_cohort

        progress = not args.json and sys.stderr.isatty()
        try:
            stats = run_cohort(spec, out, scheduler=args.scheduler, n_workers=args.workers,
                               dashboard=args.dashboard, batch_size=args.batch_size,
                               progress=progress)
        except KeyboardInterrupt:
            found = len(results.done_ids(out))
            print(f"preterm-lung cohort: interrupted: {found} of {spec.n_rows} rows saved in "
                  f"{out / results.PARTS} (rerun the same command to resume)", file=sys.stderr)
            return 130
        rate = stats.rows_written / stats.wall_s if stats.wall_s > 0 else math.nan
        run_info = {
            "rows_before_this_run": stats.done_before, "rows_this_run": stats.rows_written,
            "wall_s": round(stats.wall_s, 2), "worker_threads": stats.workers,
            "batch_size": stats.batch_size,
            "patients_per_s": None if math.isnan(rate) else round(rate, 2),
            "scheduler": args.scheduler or "local (127.0.0.1)",
            "finished_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime()),
        }
        for problem in stats.failed_batches:
            print(f"preterm-lung cohort: warning: batch lost: {problem}", file=sys.stderr)
    elif not (out / "cohort.json").exists():
        raise CliError(f"--report-only: {out} holds no cohort (no cohort.json)")
    else:
        results.prepare_output(out, spec)  # same cohort?
    rows = results.read_results(out)
    if len(rows):
        results.write_combined(out, rows)
    from preterm_lung_sim.cohort.report import write_report

    summary = write_report(spec, rows, out, run_info or None)
    if args.json:
        print(json.dumps({"out": str(out), **summary}, indent=2, allow_nan=False))
    else:
        _print_summary(summary, out)
    if not summary["complete"]:
        print(f"preterm-lung cohort: {summary['rows_found']} of {summary['rows_expected']} rows; "
              "rerun the same command to finish", file=sys.stderr)
        return 1
    return 0
