"""Model subcommands: steady-state, simulate, table5, stability, calibrate, reproduce."""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from preterm_lung_sim.model import stability as stab
from preterm_lung_sim.model.params import PatientParams
from preterm_lung_sim.model.patient import Patient
from preterm_lung_sim.model.scenarios import (
    TABLE5,
    VARIANTS,
    resolve,
    run_to_failure,
    scenario_params,
)
from preterm_lung_sim.model.steady_state import KEYS, steady_state

from .main import CliError

#: Hours after which a Table 5 cell is reported as "no failure" (paper max: 24.7 h).
TABLE5_MAX_HOURS = 60.0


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
    p.add_argument("--max-hours", type=float, default=TABLE5_MAX_HOURS,
                   help=f"stop after this many simulated hours (default {TABLE5_MAX_HOURS:g})")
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
    """A preset (high_cw), a Table 5 row, or a scenario / parameter YAML path.

    One resolver for the node and the CLI (``interface.scenario``): a ``ros2 param
    dump`` of a running patient is accepted (its node parameters are not the model's).
    """
    from preterm_lung_sim.interface.scenario import load_scenario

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
def simulation_params(name: str, rate: str | None, apnea: bool) -> tuple[str, PatientParams]:
    """Parameters of ``simulate``'s SCENARIO with the rate/apnea options applied."""
    key, row = resolve(name)
    params = scenario_params(row) if row is not None else _params_for(key)
    if row is not None and apnea and rate is None:
        rate = "variable"  # Table 5's apnea column is "variable f including a 20 s apnea"
    changes: dict[str, Any] = {}
    if rate is not None:
        changes["rate_mode"] = rate
    if apnea:
        changes["apnea"] = True
    return key, params.replace(breathing=changes) if changes else params


def run_simulation(name: str, rate: str | None, apnea: bool, max_hours: float,
                   record: str | None = None, progress: bool = False) -> dict[str, Any]:
    """One simulation to failure; the ``simulate --json`` object."""
    if not (max_hours > 0 and math.isfinite(max_hours)):
        raise CliError(f"--max-hours = {max_hours!r} must be a positive number of hours")
    key, params = simulation_params(name, rate, apnea)
    patient = Patient(params)
    bar = _progress_bar(max_hours * 3600.0, f"simulate {key}") if progress else None
    update = (lambda t_s: bar.update(t_s - bar.n)) if bar is not None else None
    start = time.perf_counter()
    try:
        if record:
            breaths = _record(patient, record, _scenario_metadata(key, params), max_hours,
                              update)
        else:
            breaths = len(patient.run(max_hours, progress=update))
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - start
    ttf = patient.failure_time_s
    return {
        "scenario": key,
        "rate": params.breathing.rate_mode,
        "apnea": params.breathing.apnea,
        "ttf_hours": None if ttf is None else ttf / 3600.0,
        "breaths": breaths,
        "simulated_hours": patient.t_s / 3600.0,
        "wall_s": wall,
    }


def _scenario_metadata(key: str, params: PatientParams) -> dict[str, Any]:
    """What a recording needs to say which run it is (MCAP metadata)."""
    row = TABLE5.get(key)
    return {
        "scenario": {
            "name": key,
            "rate": params.breathing.rate_mode,
            "apnea": params.breathing.apnea,
            "description": row.describe() if row else f"scenario file {key}",
        },
        "command": shlex.join(["preterm-lung", *sys.argv[1:]]),
    }


def _record(patient: Patient, path: str, metadata: dict[str, Any], max_hours: float,
            progress: Any) -> int:
    try:
        from preterm_lung_sim.recording.batch import record_run
    except ImportError as exc:
        raise CliError(f"--record needs the recording extras (mcap): {exc}") from None
    result = record_run(patient, path, max_hours=max_hours, metadata=metadata,
                        progress=progress)
    return int(result.breaths)


def _progress_bar(total: float, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="sim-s", unit_scale=True, file=sys.stderr,
                disable=not sys.stderr.isatty(), leave=False)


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
def table5_cell(name: str, variant: str, max_hours: float = TABLE5_MAX_HOURS,
                overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """TTF of one Table 5 cell beside the paper's value."""
    start = time.perf_counter()
    patient = run_to_failure(name, variant, overrides, max_hours=max_hours)
    ttf_s = patient.failure_time_s
    ttf = None if ttf_s is None else ttf_s / 3600.0
    paper = TABLE5[name].paper_ttf_hours[VARIANTS.index(variant)]
    return {"scenario": name, "variant": variant, "ttf_hours": ttf, "paper_hours": paper,
            "ratio": None if ttf is None else ttf / paper, "breaths": patient.breath_index,
            "wall_s": time.perf_counter() - start}


def run_table5(jobs: int = 2, scenarios: list[str] | None = None,
               progress: bool = True,
               overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Every requested cell, in table order, run on ``jobs`` processes."""
    from tqdm import tqdm

    if jobs < 1:
        raise CliError(f"--jobs = {jobs} must be at least 1")
    names = [resolve(s)[0] for s in scenarios] if scenarios else list(TABLE5)
    for name in names:
        if name not in TABLE5:
            raise CliError(f"'{name}' is not a Table 5 row (s1..s14)")
    # Longest cells (braking) first so both workers stay busy to the end.
    cells = sorted(((n, v) for n in names for v in VARIANTS),
                   key=lambda c: -TABLE5[c[0]].paper_ttf_hours[0])
    results: dict[tuple[str, str], dict[str, Any]] = {}
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        futures = [pool.submit(table5_cell, n, v, TABLE5_MAX_HOURS, overrides) for n, v in cells]
        with tqdm(total=len(futures), desc="table5", unit="cell", file=sys.stderr,
                  disable=not progress) as bar:
            for fut in as_completed(futures):
                cell = fut.result()
                results[(cell["scenario"], cell["variant"])] = cell
                bar.update(1)
    return [results[(n, v)] for n in names for v in VARIANTS]


def table5_markdown(cells: list[dict[str, Any]], tags: dict[tuple[str, str], str] | None = None,
                    ) -> str:
    """Table 5 as Markdown: ours | paper | ratio per variant (ratio tagged F/S/H if given)."""
    by_key = {(c["scenario"], c["variant"]): c for c in cells}
    names = list(dict.fromkeys(c["scenario"] for c in cells))
    head = ["Sim", "Condition"]
    for v in ("constant f", "variable f", "variable f + AE"):
        head += [f"{v}: ours (h)", "paper (h)", "ratio"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for n in names:
        row = [n, TABLE5[n].describe()]
        for v in VARIANTS:
            c = by_key[(n, v)]
            ratio = "-" if c["ratio"] is None else f"{c['ratio']:.2f}"
            if tags is not None:
                ratio += f" {TAG_LETTERS[tags[(n, v)]]}"
            row += [_fmt(c["ttf_hours"]), f"{c['paper_hours']:g}", ratio]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


#: Cell tags of the calibration bookkeeping (docs/model.md, "Volume-loss rule").
TAG_LETTERS = {"fit": "F", "selection": "S", "held-out": "H"}


def _within(cells: list[dict[str, Any]], tolerance: float) -> list[dict[str, Any]]:
    return [c for c in cells if c["ratio"] is not None and abs(c["ratio"] - 1.0) <= tolerance]


def table5_summary(cells: list[dict[str, Any]], tolerance: float = 0.15,
                   tags: dict[tuple[str, str], str] | None = None) -> str:
    """Which cells are within ``tolerance`` of the paper (per tag), and the others."""
    ok = _within(cells, tolerance)
    off = sorted((c for c in cells if c not in ok),
                 key=lambda c: -abs(math.log(c["ratio"])) if c["ratio"] else -math.inf)
    head = f"**{len(ok)} of {len(cells)} cells within {tolerance:.0%} of the paper"
    if tags is not None:
        parts = []
        for tag in TAG_LETTERS:
            mine = [c for c in cells if tags[(c["scenario"], c["variant"])] == tag]
            if mine:
                parts.append(f"{tag} ({TAG_LETTERS[tag]}): {len(_within(mine, tolerance))} of "
                             f"{len(mine)}")
        head += "; " + ", ".join(parts)
    lines = [head + ".**"]
    if off:
        lines.append("Outside: " + ", ".join(
            f"{c['scenario']} {c['variant']} (x{c['ratio']:.2f})" if c["ratio"] else
            f"{c['scenario']} {c['variant']} (no failure)" for c in off) + ".")
        cpap = [c for c in off if TABLE5[c["scenario"]].cpap_trigger_f_rec > 0.0]
        lines.append(f"{len(cpap)} of the {len(off)} cells outside are CPAP rows; "
                     "docs/model.md, 'Volume-loss rule', discusses the departures.")
    return "\n".join(lines)


def table5_effects(cells: list[dict[str, Any]]) -> str:
    """The paper's effects as ratios per column: closure factor, s12/s11, orderings."""
    from preterm_lung_sim.model.scenarios import CLOSURE_PAIRS, PAPER_ORDERINGS

    ttf = {(c["scenario"], c["variant"]): c["ttf_hours"] for c in cells}
    lines = ["| effect | paper | " + " | ".join(f"{v}: ours" for v in VARIANTS) + " |",
             "|---|---|" + "---|" * len(VARIANTS)]

    def ratio(a: str, b: str, v: str) -> str:
        x, y = ttf.get((a, v)), ttf.get((b, v))
        return "-" if not x or not y else f"{x / y:.3f}"

    for plain, closed in (*CLOSURE_PAIRS, ("s11", "s12")):
        paper = TABLE5[closed].paper_ttf_hours[0] / TABLE5[plain].paper_ttf_hours[0]
        lines.append(f"| {closed}/{plain} | {paper:.3f} | "
                     + " | ".join(ratio(closed, plain, v) for v in VARIANTS) + " |")
    held = []
    for v in VARIANTS:
        bad = [f"{a} < {b}" for a, b in PAPER_ORDERINGS
               if ttf.get((a, v)) is None or ttf.get((b, v)) is None
               or not ttf[(a, v)] < ttf[(b, v)]]  # type: ignore[operator]
        held.append(f"{v}: {len(PAPER_ORDERINGS) - len(bad)} of {len(PAPER_ORDERINGS)}"
                    + (f" (broken: {', '.join(bad)})" if bad else ""))
    lines += ["", "Orderings of the paper (each 'a < b' in TTF) that hold: " + "; ".join(held)
              + "."]
    return "\n".join(lines)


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


def stability_markdown(results: list[stab.StabilityResult]) -> str:
    lines = ["| parameter | factor | P_el eq (cmH2O) | V_c eq (ml) | max Re(lambda) (1/s) "
             "| stable |",
             "|---|---|---|---|---|---|"]
    for r in results:
        max_re = max((e.real for e in r.eigenvalues), default=float("nan"))
        stable = {True: "yes", False: "NO", None: r.note or "-"}[r.stable]
        lines.append(f"| {r.parameter} | x{r.factor:g} | {_fmt(r.p_el_cmh2o, 4)} | "
                     f"{_fmt(r.v_c_ml, 4)} | {max_re:.4g} | {stable} |")
    return "\n".join(lines)


# ----------------------------------------------------------------- calibrate
def cmd_calibrate(args: argparse.Namespace) -> int:
    from concurrent.futures import ProcessPoolExecutor

    from tqdm import tqdm

    from preterm_lung_sim.model import calibration as cal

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
PRESETS = ("high_cw", "low_cw", "high_cw_braking", "low_cw_braking")


def table4_markdown() -> str:
    """Table 4: every steady-state output beside the paper's value."""
    from preterm_lung_sim.model.steady_state import TABLE4, paper_value

    lines = ["| output | " + " | ".join(f"{p}: ours | paper" for p in PRESETS) + " |",
             "|---|" + "---|---|" * len(PRESETS)]
    ours = {p: steady_state(_params_for(p)) for p in PRESETS}
    for key in KEYS:
        row = [key]
        for p in PRESETS:
            ref = paper_value(TABLE4[p], key)
            row += [f"{ours[p][key]:.4g}", "-" if ref is None else f"{ref:g}"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def cmd_reproduce(args: argparse.Namespace) -> int:
    from preterm_lung_sim import __version__
    from preterm_lung_sim.model import calibration as cal

    start = time.perf_counter()
    cells = run_table5(args.jobs)
    tags = cal.cell_tags()
    alt_tags = cal.cell_tags(cal.TWO_PARAMETER_FIT_CELLS)
    alt = run_table5(args.jobs, overrides=cal.two_parameter_overrides())
    fitted = ", ".join(f"{k} = {v:.4g}" for k, v in cal.TWO_PARAMETER_VALUES.items())
    parts = [
        "# Reproduction of the paper's tables",
        "",
        f"Generated by `make reproduce` (`preterm-lung reproduce`), preterm_lung_sim "
        f"{__version__}, in {{wall}} s. Do not edit by hand; docs/model.md explains every "
        "departure.",
        "",
        "## Table 4: steady state without volume loss",
        "",
        "Paper values as printed. Table 4's 'P_el' row is compared with `p_ldyn` = P_el + "
        "P_ve and its 'V_A dot' row with airway-opening flow (docs/model.md, 'Table 4 rows'); "
        "`p_el` (static recoil) and alveolar flow have no paper row. Tolerance in "
        "tests/test_model_steady_state.py: 10%, or 0.3 cmH2O / 2 ml/s for range ends.",
        "",
        table4_markdown(),
        "",
        "## Table 5: time to failure (hours to 90% volume loss)",
        "",
        f"Volume-loss rule: the default reading ({cal.describe_default()}; docs/model.md, "
        "'Volume-loss rule'). Every ratio is tagged: **F** = fitted on (the gain is fitted "
        f"on {', '.join(cal.DEFAULT_FIT_CELLS)} constant f), **S** = used for selection (the "
        "readings were compared on the constant-f column), **H** = held out (never looked "
        "at while fitting or choosing).",
        "",
        table5_markdown(cells, tags),
        "",
        table5_summary(cells, tags=tags),
        "",
        "### The paper's effects (default reading)",
        "",
        table5_effects(cells),
        "",
        "## Table 5 with the declared two-parameter fit",
        "",
        f"Not the default: the same reading with d_F growing at `volume_loss.d_f_rate` times "
        f"c_F's relative rate, {fitted}, both fitted on "
        f"{', '.join(cal.TWO_PARAMETER_FIT_CELLS)} (constant f). The rate has no textual "
        "basis (the paper applies 'this proportion' to c_F and d_F alike); it is offered as "
        "a fit, with its own held-out score. Tags as above (F = its two fit cells).",
        "",
        table5_markdown(alt, alt_tags),
        "",
        table5_summary(alt, tags=alt_tags),
        "",
        table5_effects(alt),
        "",
        "## Appendix: stability (high C_w, P_mus,C = -A_mus)",
        "",
        stability_markdown(stab.analyse(_params_for("high_cw"))),
        "",
    ]
    text = "\n".join(parts).replace("{wall}", f"{time.perf_counter() - start:.0f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return 0
