"""Model subcommands: steady-state, simulate, table5, stability, calibrate, reproduce.

Each command parses its arguments, calls the room that does the work (the one
loop for ``simulate``, :mod:`preterm_lung_sim.paper` for the paper's tables)
and prints.
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from tqdm import tqdm

from preterm_lung_sim.interface.scenario import DEFAULT_HORIZON_H, Scenario, load_scenario
from preterm_lung_sim.model import stability as stab
from preterm_lung_sim.model.params import PatientParams
from preterm_lung_sim.model.scenarios import TABLE5
from preterm_lung_sim.paper import calibration as cal
from preterm_lung_sim.paper.reproduce import reproduction_report, stability_markdown
from preterm_lung_sim.paper.steady_state import KEYS, steady_state
from preterm_lung_sim.paper.table5 import run_table5, table5_markdown
from preterm_lung_sim.recording.batch import record_run
from preterm_lung_sim.runner.engine import run_scenario

from .errors import CliError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("steady-state", help="periodic steady state without volume loss (Table 4)")
    p.add_argument("config", help="parameter YAML, e.g. config/high_cw.yaml")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_steady_state)

    p = sub.add_parser("simulate", help="run one scenario to failure (Table 5 row or YAML)")
    p.add_argument("scenario", help="s1..s14 (Table 5 rows) or a scenario YAML")
    p.add_argument("--rate", choices=("constant", "variable"), default=None,
                   help="breathing rate (default: constant for s1..s14, variable with "
                   "--apnea as in Table 5; the file's for YAML)")
    p.add_argument("--apnea", action="store_true", help="one 20 s apnea at 2 min")
    p.add_argument("--max-hours", type=float, default=None,
                   help="stop after this many simulated hours (default: the scenario's "
                   f"horizon_h, else {DEFAULT_HORIZON_H:g})")
    p.add_argument("--record", metavar="BAG", default=None,
                   help="also write a rosbag2 MCAP recording of every topic to BAG")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("table5", help="all 14 simulations x 3 variants beside the paper")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--scenarios", nargs="*", default=None, help="subset, e.g. s1 s3")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_table5)

    p = sub.add_parser("stability", help="Appendix: equilibrium and Jacobian eigenvalues")
    p.add_argument("config", nargs="?", default="high_cw", help="preset name or YAML")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_stability)

    p = sub.add_parser(
        "calibrate", help="fit volume-loss readings on some Table 5 cells, score on others (slow)",
        description="Fit the free parameter(s) of each candidate volume-loss reading on the fit "
        "cells, then score it on the score cells it was not fitted on (held out), optionally "
        "with a leave-one-condition-out cross-validation. CELLS: s3 (constant f), s3:variable, "
        "s3:variable_apnea, s3:* (all three), constant / variable / variable_apnea (a whole "
        "column), all (42 cells); comma- or space-separated.")
    p.add_argument("--candidates", nargs="+", default=None, metavar="NAME",
                   help="candidate readings (default: every named one; see --list)")
    p.add_argument("--list", action="store_true", help="list the candidate readings and exit")
    p.add_argument("--fit", nargs="+", default=["s3"], metavar="CELLS",
                   help="cells the free parameters are fitted on (default s3)")
    p.add_argument("--score", nargs="+", default=["all"], metavar="CELLS",
                   help="cells scored; fit cells are excluded (default all)")
    p.add_argument("--free", default="gain", metavar="P[,P]",
                   help="free parameters, one or two of gain, d_f_rate (default gain)")
    p.add_argument("--cv", action="store_true",
                   help="also run leave-one-condition-out cross-validation on --cv-cells")
    p.add_argument("--cv-cells", nargs="+", default=["constant"], metavar="CELLS",
                   help="cells of the cross-validation (default: the constant-f column)")
    p.add_argument("--cap", type=float, default=3.0,
                   help="a cell without failure within CAP x the paper's time counts as "
                   "log(CAP) (default 3)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("reproduce", help="write the paper-reproduction report (Tables 4, 5)")
    p.add_argument("--out", default="docs/reproduction.md", help="output Markdown file")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.set_defaults(func=cmd_reproduce)


# ------------------------------------------------------------------ helpers
def _params_for(config: str) -> PatientParams:
    """A preset, a Table 5 row, or a scenario / parameter YAML (``interface.scenario``)."""
    return load_scenario(config).params


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, allow_nan=False))


def _fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"


# -------------------------------------------------------------- steady-state
def cmd_steady_state(args: argparse.Namespace) -> int:
    result = steady_state(_params_for(args.config))
    if args.json:
        _print_json(result)
        return 0
    for key in KEYS:
        print(f"{key:28s} {result[key]:10.4g}")
    return 0


# ------------------------------------------------------------------ simulate
def simulation_scenario(name: str, rate: str | None, apnea: bool) -> Scenario:
    """``simulate``'s SCENARIO with the --rate / --apnea options on top.

    A Table 5 row with --apnea and no --rate runs Table 5's apnea column
    (variable f with one 20 s apnea at 2 min); everything else of the scenario
    (events, horizon, parameters) is kept.
    """
    key = name.lower()
    key = f"s{key}" if key.isdigit() else key
    if key in TABLE5:
        variant = ("variable_apnea" if apnea and rate in (None, "variable") else
                   "variable" if rate == "variable" else "constant")
        if apnea and rate == "constant":
            return load_scenario(key, {"breathing.apnea": True}, variant="constant")
        return load_scenario(key, variant=variant)
    changes: dict[str, Any] = {}
    if rate is not None:
        changes["breathing.rate_mode"] = rate
    if apnea:
        changes["breathing.apnea"] = True
    return load_scenario(name, changes)


def run_simulation(name: str, rate: str | None, apnea: bool, max_hours: float | None,
                   record: str | None = None, progress: bool = False) -> dict[str, Any]:
    """One simulation on the one loop; the ``simulate --json`` object."""
    if max_hours is not None and not (max_hours > 0 and math.isfinite(max_hours)):
        raise CliError(f"--max-hours = {max_hours!r} must be a positive number of hours")
    scenario = simulation_scenario(name, rate, apnea)
    if max_hours is None:
        max_hours = scenario.horizon_s / 3600.0 if scenario.horizon_s else DEFAULT_HORIZON_H
    bar = tqdm(total=max_hours * 3600.0, desc=f"simulate {scenario.name}", unit="sim-s",
               unit_scale=True, file=sys.stderr, leave=False,
               disable=not (progress and sys.stderr.isatty()))
    start = time.perf_counter()
    with bar:
        def update(t_s: float) -> None:
            bar.update(t_s - bar.n)

        if record:
            result = record_run(scenario, record, max_hours=max_hours, progress=update,
                                metadata=_scenario_metadata(scenario))
            ttf, breaths, simulated_s = (result.failure_time_s, result.breaths,
                                         result.simulated_s)
            events = sum(1 for c in result.commands if c["source"] == "scenario")
        else:
            outcome = run_scenario(scenario, max_hours=max_hours, progress=update)
            ttf, breaths, simulated_s = outcome.ttf_s, outcome.breaths, outcome.simulated_s
            events = sum(1 for c in outcome.history if c.source == "scenario")
    params = scenario.params
    return {
        "scenario": scenario.name,
        "rate": params.breathing.rate_mode,
        "apnea": params.breathing.apnea,
        "ttf_hours": None if ttf is None else ttf / 3600.0,
        "breaths": breaths,
        "simulated_hours": simulated_s / 3600.0,
        "horizon_hours": max_hours,
        "events_applied": events,
        "wall_s": time.perf_counter() - start,
    }


def _scenario_metadata(scenario: Scenario) -> dict[str, Any]:
    """What a recording needs to say which run it is (MCAP metadata)."""
    params = scenario.params
    return {
        "scenario": {
            "name": scenario.name,
            "rate": params.breathing.rate_mode,
            "apnea": params.breathing.apnea,
            "description": scenario.description or f"scenario {scenario.name}",
            "horizon_s": scenario.horizon_s,
            "events": [e.describe() for e in scenario.events],
        },
        "command": shlex.join(["preterm-lung", *sys.argv[1:]]),
    }


def cmd_simulate(args: argparse.Namespace) -> int:
    result = run_simulation(args.scenario, args.rate, args.apnea, args.max_hours, args.record,
                            progress=not args.json)
    if args.json:
        _print_json(result)
        return 0
    ttf = result["ttf_hours"]
    what = f"failure (90% volume loss) at {ttf:.3f} h" if ttf is not None else (
        f"no failure within {result['simulated_hours']:.2f} h")
    print(f"{result['scenario']} ({result['rate']} f{', apnea' if result['apnea'] else ''}): "
          f"{what}; {result['breaths']} breaths in {result['wall_s']:.1f} s wall")
    return 0


# -------------------------------------------------------------------- table5
def cmd_table5(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    cells = run_table5(args.jobs, args.scenarios, progress=not args.json)
    if args.json:
        _print_json({"cells": cells, "wall_s": time.perf_counter() - start})
        return 0
    print(table5_markdown(cells))
    print(f"\n{len(cells)} cells in {time.perf_counter() - start:.0f} s wall")
    return 0


# ----------------------------------------------------------------- stability
def cmd_stability(args: argparse.Namespace) -> int:
    results = stab.analyse(_params_for(args.config))
    if args.json:
        _print_json([{
            "parameter": r.parameter, "factor": r.factor, "p_el_cmh2o": r.p_el_cmh2o,
            "v_c_ml": r.v_c_ml, "stable": r.stable, "note": r.note,
            "eigenvalues": [[e.real, e.imag] for e in r.eigenvalues],
        } for r in results])
        return 0
    print(stability_markdown(results))
    return 0


# ----------------------------------------------------------------- calibrate
def cmd_calibrate(args: argparse.Namespace) -> int:
    if args.list:
        for name, options in cal.CANDIDATES.items():
            print(f"{name:26s} {json.dumps(options)}")
        return 0
    if args.jobs < 1:
        raise CliError(f"--jobs = {args.jobs} must be at least 1")
    if not (args.cap > 1.0 and math.isfinite(args.cap)):
        raise CliError(f"--cap = {args.cap!r} must be a number above 1")
    free = tuple(f for f in args.free.replace(" ", "").split(",") if f)
    if (not 1 <= len(free) <= 2 or len(set(free)) != len(free)
            or any(f not in cal.FREE_PARAMETERS for f in free)):
        raise CliError(f"--free = {args.free!r}: give one or two of "
                       f"{', '.join(cal.FREE_PARAMETERS)}")
    names = args.candidates or list(cal.CANDIDATES)
    unknown = [n for n in names if n not in cal.CANDIDATES]
    if unknown:
        raise CliError(f"--candidates: unknown {', '.join(unknown)} (see --list)")
    fit_cells = cal.parse_cells(args.fit)
    if len(free) > len(fit_cells):
        raise CliError(f"--free: {len(free)} free parameters need at least as many fit cells "
                       f"(--fit gives {len(fit_cells)})")
    score_cells = [c for c in cal.parse_cells(args.score) if c not in fit_cells]
    cv_cells = cal.parse_cells(args.cv_cells) if args.cv else []
    start = time.perf_counter()
    results = []
    with ProcessPoolExecutor(max_workers=args.jobs) as pool, tqdm(
            total=len(names) * (1 + (len(dict.fromkeys(c[0] for c in cv_cells)))),
            desc="calibrate", unit="fit", file=sys.stderr,
            disable=args.json or not sys.stderr.isatty()) as bar:
        for name in names:
            result = cal.evaluate(name, cal.CANDIDATES[name], fit_cells, score_cells, free,
                                  args.cap, pool)
            bar.update(1)
            if cv_cells:
                folds, cv_score = cal.loco_cv(cal.CANDIDATES[name], cv_cells, free, args.cap,
                                              pool, start=result.fitted.values,
                                              progress=lambda _c: bar.update(1))
                result.cv, result.cv_score = folds, cv_score
            results.append(result)
    results.sort(key=lambda r: (-r.score.within, r.score.rms_log_error))
    wall = time.perf_counter() - start
    if args.json:
        out = [r.as_dict() for r in results]
        _print_json({"fit": [cal.cell_name(c) for c in fit_cells], "free": list(free),
                     "held_out": [cal.cell_name(c) for c in score_cells], "cap": args.cap,
                     "results": out, "wall_s": wall})
        return 0
    print(f"fitted {', '.join(free)} on {', '.join(cal.cell_name(c) for c in fit_cells)}; "
          f"scored on {len(score_cells)} held-out cells\n")
    print(cal.format_results(results))
    for r in results:
        fitted = ", ".join(f"{k} = {v:.4g}" for k, v in r.fitted.values.items())
        line = f"\n{r.name}: {fitted}; held out: {r.score.summary()}"
        if r.cv_score is not None:
            line += f"; leave-one-condition-out CV: {r.cv_score.summary()}"
        print(line)
    print(f"\n{wall:.0f} s wall")
    return 0


# ----------------------------------------------------------------- reproduce
def cmd_reproduce(args: argparse.Namespace) -> int:
    if args.jobs < 1:
        raise CliError(f"--jobs = {args.jobs} must be at least 1")
    text = reproduction_report(args.jobs)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return 0
