"""Calibration of the volume-loss reading against Table 5, with honest bookkeeping.

The paper does not state its breath-to-breath rule as a formula (docs/model.md,
"Volume-loss rule"). A *candidate* is one reading: fixed ``volume_loss.*``
(and initial ``lung.*``) options. Its one or two free parameters (``gain``,
optionally ``d_f_rate``) are fitted on the *fit cells* only; the candidate is
then scored on *score cells* it never saw. Every cell is one (simulation,
rate variant) of Table 5 and its error is log(TTF/paper); a cell without
failure within ``cap`` x the paper's time counts as log(cap).

Leave-one-condition-out cross-validation (:func:`loco_cv`): for each
simulation (condition) among the given cells, refit on the cells of all other
conditions and predict that condition's cells.

``preterm-lung calibrate`` drives this module; docs/model.md records the runs.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Executor, ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import brentq, minimize

from preterm_lung_sim.model.params import ParameterError, PatientParams, check_value
from preterm_lung_sim.model.scenarios import TABLE5, VARIANTS

from .table5 import run_cell

Cell = tuple[str, str]  # (simulation "s3", variant "constant")

#: Parameters a calibration may fit, with the search bounds (log-space fit).
FREE_PARAMETERS: dict[str, tuple[float, float]] = {
    "gain": (1e-4, 10.0),
    "d_f_rate": (1e-3, 10.0),
}

#: The paper's two printed starting points of the recruitment curve (docs/model.md, "d_F").
TABLE2_CURVE = {"c_f_cmh2o": 0.1, "d_f_cmh2o": 0.4}
TABLE4_CURVE = {"c_f_cmh2o": 0.125, "d_f_cmh2o": 0.5}

#: Named candidate readings (fixed options); the free parameters are fitted.
CANDIDATES: dict[str, dict[str, Any]] = {
    # Round 1 default: breath-averaged drive, newly-closed gamma, Table 2 curve.
    "round1_mid": {"volume_loss": {"rule": "brown_ratio", "drive": "mid",
                                   "open_fraction": "f_rec", "gamma_update": "newly_closed"},
                   "lung": TABLE2_CURVE},
    # The literal text: Brown's proportion at EI on c_F and d_F, gamma follows the
    # closed fraction, Table 4's curve (c_F/d_F = 0.125/0.5).
    "literal_ei": {"volume_loss": {"rule": "brown_ratio", "drive": "ei",
                                   "open_fraction": "f_rec", "gamma_update": "follows_closed"},
                   "lung": TABLE4_CURVE},
    "literal_ei_table2": {"volume_loss": {"rule": "brown_ratio", "drive": "ei",
                                          "open_fraction": "f_rec",
                                          "gamma_update": "follows_closed"},
                          "lung": TABLE2_CURVE},
    "literal_ei_over_gamma": {"volume_loss": {"rule": "brown_ratio", "drive": "ei",
                                              "open_fraction": "f_rec_over_gamma",
                                              "gamma_update": "follows_closed"},
                              "lung": TABLE4_CURVE},
    "literal_ei_newly_closed": {"volume_loss": {"rule": "brown_ratio", "drive": "ei",
                                                "open_fraction": "f_rec",
                                                "gamma_update": "newly_closed"},
                                "lung": TABLE4_CURVE},
    "literal_ei_all_closed": {"volume_loss": {"rule": "brown_ratio", "drive": "ei",
                                              "open_fraction": "f_rec",
                                              "gamma_update": "all_closed"},
                              "lung": TABLE4_CURVE},
    "mid_follows": {"volume_loss": {"rule": "brown_ratio", "drive": "mid",
                                    "open_fraction": "f_rec", "gamma_update": "follows_closed"},
                    "lung": TABLE4_CURVE},
    "ee_follows": {"volume_loss": {"rule": "brown_ratio", "drive": "ee",
                                   "open_fraction": "f_rec", "gamma_update": "follows_closed"},
                   "lung": TABLE4_CURVE},
    "pip_mid": {"volume_loss": {"rule": "brown_pip", "drive": "mid", "open_fraction": "f_rec",
                                "gamma_update": "follows_closed"},
                "lung": TABLE4_CURVE},
    "pip_ei": {"volume_loss": {"rule": "brown_pip", "drive": "ei", "open_fraction": "f_rec",
                               "gamma_update": "follows_closed"},
               "lung": TABLE4_CURVE},
    "cf_ei": {"volume_loss": {"rule": "brown_cf", "drive": "ei", "open_fraction": "f_rec",
                              "gamma_update": "follows_closed"},
              "lung": TABLE4_CURVE},
}


# ------------------------------------------------------------ bookkeeping
#: The default reading (params.VolumeLoss, params.Lung): candidate name, free
#: parameter and the cells it was fitted on. The candidates were compared on
#: SELECTION_CELLS; every other Table 5 cell is held out.
DEFAULT_CANDIDATE = "literal_ei"
DEFAULT_FREE = ("gain",)
DEFAULT_FIT_CELLS = ("s3",)
SELECTION_CELLS = ("constant",)

#: Declared two-parameter alternative (not the default): gain and d_f_rate fitted
#: on these cells (``preterm-lung calibrate --candidates literal_ei --fit s3 s13
#: --free gain,d_f_rate``), values recorded here.
TWO_PARAMETER_FIT_CELLS = ("s3", "s13")
TWO_PARAMETER_VALUES = {"gain": 0.2146, "d_f_rate": 0.3038}


def cell_tags(fit_cells: Sequence[str] = DEFAULT_FIT_CELLS,
              selection: Sequence[str] = SELECTION_CELLS) -> dict[Cell, str]:
    """'fit' / 'selection' / 'held-out' for every Table 5 cell."""
    fitted, selected = parse_cells(fit_cells), parse_cells(selection)
    return {c: "fit" if c in fitted else "selection" if c in selected else "held-out"
            for c in parse_cells(["all"])}


def two_parameter_overrides() -> dict[str, Any]:
    """Overrides of the declared two-parameter alternative (on top of the defaults)."""
    return {"volume_loss": dict(TWO_PARAMETER_VALUES)}


def describe_default() -> str:
    """One line: the default reading's options and its fitted parameter."""

    vl, lung = PatientParams().volume_loss, PatientParams().lung
    return (f"rule {vl.rule}, drive {vl.drive}, open fraction {vl.open_fraction}, gamma update "
            f"{vl.gamma_update}, d_f_rate {vl.d_f_rate:g}, c_F/d_F {lung.c_f_cmh2o:g}/"
            f"{lung.d_f_cmh2o:g} cmH2O; gain {vl.gain:.4g} fitted")


# ------------------------------------------------------------------ cells
def parse_cells(tokens: Iterable[str]) -> list[Cell]:
    """Cells from tokens: ``s3`` (constant f), ``s3:variable``, ``s3:*`` (three
    variants), a column name (``constant``, ``variable``, ``variable_apnea``:
    all 14 rows), or ``all`` (42 cells). Commas separate tokens too."""
    cells: list[Cell] = []
    for token in (t for raw in tokens for t in raw.replace(",", " ").split()):
        key = token.lower()
        if key == "all":
            new = [(s, v) for s in TABLE5 for v in VARIANTS]
        elif key in VARIANTS:
            new = [(s, key) for s in TABLE5]
        else:
            name, _, variant = key.partition(":")
            if name.isdigit():
                name = f"s{name}"
            if name not in TABLE5:
                raise ParameterError(f"cell '{token}': unknown simulation (use s1..s14, "
                                     "optionally :constant, :variable, :variable_apnea or :*)")
            if variant in ("", "constant"):
                new = [(name, "constant")]
            elif variant == "*":
                new = [(name, v) for v in VARIANTS]
            elif variant in VARIANTS:
                new = [(name, variant)]
            else:
                raise ParameterError(f"cell '{token}': unknown variant '{variant}' (allowed: "
                                     f"{', '.join(VARIANTS)}, *)")
        cells += [c for c in new if c not in cells]
    return cells


def paper_hours(cell: Cell) -> float:
    return TABLE5[cell[0]].paper_ttf_hours[VARIANTS.index(cell[1])]


def cell_name(cell: Cell) -> str:
    return f"{cell[0]}:{cell[1]}"


# ------------------------------------------------------------- simulations
def merge(*mappings: dict[str, Any]) -> dict[str, Any]:
    """Deep-merge nested override mappings (later ones win)."""
    out: dict[str, Any] = {}
    for m in mappings:
        for key, value in m.items():
            if isinstance(value, dict) and isinstance(out.get(key), dict):
                out[key] = merge(out[key], value)
            else:
                out[key] = dict(value) if isinstance(value, dict) else value
    return out


def free_overrides(values: dict[str, float]) -> dict[str, Any]:
    return {"volume_loss": dict(values)}


def time_to_failure_hours(scenario: str, variant: str = "constant",
                          overrides: dict[str, Any] | None = None,
                          max_hours: float = 60.0) -> float | None:
    """TTF of one Table 5 cell (None if no failure within ``max_hours``)."""
    return run_cell(scenario, variant, overrides, max_hours).ttf_hours


def _run_cell(args: tuple[Cell, dict[str, Any], float]) -> float | None:
    cell, overrides, cap = args
    return time_to_failure_hours(cell[0], cell[1], overrides, cap * paper_hours(cell))


def run_cells(cells: Sequence[Cell], overrides: dict[str, Any], cap: float,
              pool: Executor | None) -> dict[Cell, float | None]:
    """TTF (hours) of every cell with the given overrides, in parallel if ``pool``."""
    jobs = [(c, overrides, cap) for c in cells]
    order = sorted(range(len(jobs)), key=lambda i: -paper_hours(cells[i]))  # long first
    if pool is None:
        results = [_run_cell(jobs[i]) for i in order]
    else:
        results = list(pool.map(_run_cell, [jobs[i] for i in order]))
    by_cell = {cells[i]: r for i, r in zip(order, results, strict=True)}
    return {c: by_cell[c] for c in cells}


def log_error(ttf: float | None, cell: Cell, cap: float) -> float:
    """log(TTF/paper); no failure within the cap counts as log(cap)."""
    return math.log(ttf / paper_hours(cell)) if ttf else math.log(cap)


# -------------------------------------------------------------------- fit
@dataclass
class Fit:
    """Fitted free parameters of one candidate on some cells."""

    values: dict[str, float]
    fit_cells: list[Cell]
    fit_ttf: dict[Cell, float | None]
    evaluations: int


def fit(candidate: dict[str, Any], fit_cells: Sequence[Cell], free: Sequence[str] = ("gain",),
        start: dict[str, float] | None = None, cap: float = 3.0,
        pool: Executor | None = None) -> Fit:
    """Fit the free parameters to log(TTF/paper) = 0 over ``fit_cells`` (log space).

    One free parameter: secant root of the mean log error (TTF falls
    monotonically with the gain). Two: damped Gauss-Newton least squares.
    """
    for name in free:
        if name not in FREE_PARAMETERS:
            raise ParameterError(f"cannot fit '{name}' (allowed: {', '.join(FREE_PARAMETERS)})")
    if not fit_cells:
        raise ParameterError("no fit cells given")
    if len(free) > len(fit_cells):
        raise ParameterError(f"{len(free)} free parameters need at least as many fit cells "
                             f"(got {len(fit_cells)})")
    x0 = {"gain": 0.1, "d_f_rate": 1.0, **(start or {})}
    fixed = candidate.get("volume_loss", {})
    for name in free:
        x0.setdefault(name, float(fixed.get(name, 1.0)))
    evaluations = 0

    def residuals(logs: Sequence[float]) -> list[float]:
        nonlocal evaluations
        evaluations += 1
        values = {n: math.exp(v) for n, v in zip(free, logs, strict=True)}
        ttf = run_cells(fit_cells, merge(candidate, free_overrides(values)), cap, pool)
        return [log_error(ttf[c], c, cap) for c in fit_cells]

    if len(free) == 1:
        # One cell: the exact root. Several: zero mean log error (geometric-mean ratio
        # 1), the least-squares optimum when every log TTF has the same slope in
        # log gain (TTF ~ 1/gain), found in a few secant steps.
        log_x = _secant_root(lambda v: sum(residuals([v])) / len(fit_cells),
                             math.log(x0[free[0]]), *map(math.log, FREE_PARAMETERS[free[0]]))
        logs = [log_x]
    else:
        lo = [math.log(FREE_PARAMETERS[n][0]) for n in free]
        hi = [math.log(FREE_PARAMETERS[n][1]) for n in free]
        start_logs = [min(max(math.log(x0[n]), a), b) for n, a, b in zip(free, lo, hi,
                                                                         strict=True)]
        logs = _gauss_newton(residuals, start_logs, lo, hi)
    values = {n: float(math.exp(v)) for n, v in zip(free, logs, strict=True)}
    ttf = run_cells(fit_cells, merge(candidate, free_overrides(values)), cap, pool)
    return Fit(values, list(fit_cells), ttf, evaluations + 1)


def _gauss_newton(residuals: Callable[[Sequence[float]], list[float]], x: list[float],
                  lo: Sequence[float], hi: Sequence[float], step: float = 0.05,
                  iterations: int = 12) -> list[float]:
    """Damped Gauss-Newton in log-parameter space with forward differences.

    The step (0.05 in log, 5%) is large enough that breath-quantised TTFs
    (a change of one breath in ~1000) do not look flat.
    """

    r = np.array(residuals(x))
    for _ in range(iterations):
        if float(np.max(np.abs(r))) < 0.002:
            break
        jac = np.empty((len(r), len(x)))
        for j in range(len(x)):
            xj = list(x)
            xj[j] += step if xj[j] + step <= hi[j] else -step
            jac[:, j] = (np.array(residuals(xj)) - r) / (xj[j] - x[j])
        dx = np.linalg.lstsq(jac, -r, rcond=None)[0]
        dx *= min(1.0, 1.0 / max(float(np.max(np.abs(dx))), 1e-12))  # at most e^1 per step
        for _ in range(4):
            trial = [min(max(xi + di, a), b) for xi, di, a, b in zip(x, dx, lo, hi,
                                                                     strict=True)]
            r_trial = np.array(residuals(trial))
            if float(np.sum(r_trial ** 2)) < float(np.sum(r ** 2)):
                x, r = trial, r_trial
                break
            dx *= 0.5
        else:
            break
        if float(np.max(np.abs(dx))) < 1e-3:
            break
    return x


def _secant_root(f: Callable[[float], float], x1: float, lo: float, hi: float) -> float:
    """Root of a decreasing f in [lo, hi]: bracket by steps of ln 10, then secant."""
    x0 = x1 - math.log(2.0)
    f0, f1 = f(x0), f(x1)
    for _ in range(8):
        if f0 * f1 <= 0.0:
            break
        step = math.log(10.0) if f1 > 0.0 else -math.log(10.0)
        x0, f0 = x1, f1
        x1 = min(max(x1 + step, lo), hi)
        f1 = f(x1)
    for _ in range(14):
        if abs(f1) < 0.002 or f1 == f0:
            break
        x = x1 - f1 * (x1 - x0) / (f1 - f0)
        x = min(max(x, x1 - 3.0, lo), x1 + 3.0, hi)
        x0, f0 = x1, f1
        x1, f1 = x, f(x)
    return x1


# ------------------------------------------------------------------ score
@dataclass
class Score:
    """How a set of cells matches the paper."""

    ttf: dict[Cell, float | None]
    cap: float
    tolerance: float = 0.15

    def ratio(self, cell: Cell) -> float | None:
        t = self.ttf[cell]
        return None if t is None else t / paper_hours(cell)

    @property
    def within(self) -> int:
        return sum(1 for c in self.ttf if (r := self.ratio(c)) is not None
                   and abs(r - 1.0) <= self.tolerance)

    @property
    def rms_log_error(self) -> float:
        errs = [log_error(t, c, self.cap) for c, t in self.ttf.items()]
        return math.sqrt(sum(e * e for e in errs) / len(errs)) if errs else math.nan

    def summary(self) -> str:
        return f"{self.within}/{len(self.ttf)} within {self.tolerance:.0%}, " \
               f"RMS log error {self.rms_log_error:.3f}"


@dataclass
class CandidateResult:
    """A candidate fitted on the fit cells and scored on the score cells."""

    name: str
    candidate: dict[str, Any]
    fitted: Fit
    score: Score
    cv: list[dict[str, Any]] = field(default_factory=list)
    cv_score: Score | None = None

    @property
    def overrides(self) -> dict[str, Any]:
        return merge(self.candidate, free_overrides(self.fitted.values))

    def as_dict(self) -> dict[str, Any]:
        return {
            "candidate": self.name, "options": self.candidate,
            "fitted": self.fitted.values,
            "fit_cells": {cell_name(c): _ratio_or_none(t, c)
                          for c, t in self.fitted.fit_ttf.items()},
            "score_cells": {cell_name(c): _ratio_or_none(t, c) for c, t in self.score.ttf.items()},
            "score_within_15_percent": self.score.within, "score_n": len(self.score.ttf),
            "score_rms_log_error": self.score.rms_log_error if self.score.ttf else None,
            "cv": self.cv,
            "cv_within_15_percent": None if self.cv_score is None else self.cv_score.within,
            "cv_n": None if self.cv_score is None else len(self.cv_score.ttf),
            "cv_rms_log_error": (self.cv_score.rms_log_error if self.cv_score is not None
                                 and self.cv_score.ttf else None),
        }


def _ratio_or_none(ttf: float | None, cell: Cell) -> float | None:
    return None if ttf is None else ttf / paper_hours(cell)


def evaluate(name: str, candidate: dict[str, Any], fit_cells: Sequence[Cell],
             score_cells: Sequence[Cell], free: Sequence[str] = ("gain",),
             cap: float = 3.0, pool: Executor | None = None,
             start: dict[str, float] | None = None) -> CandidateResult:
    """Fit ``free`` on ``fit_cells``, then score on ``score_cells`` minus the fit cells."""
    _validate_candidate(candidate)
    fitted = fit(candidate, fit_cells, free, start, cap, pool)
    held = [c for c in score_cells if c not in fitted.fit_cells]
    ttf = run_cells(held, merge(candidate, free_overrides(fitted.values)), cap, pool)
    return CandidateResult(name, candidate, fitted, Score(ttf, cap))


def loco_cv(candidate: dict[str, Any], cells: Sequence[Cell], free: Sequence[str] = ("gain",),
            cap: float = 3.0, pool: Executor | None = None,
            start: dict[str, float] | None = None,
            progress: Callable[[str], None] | None = None) -> tuple[list[dict[str, Any]], Score]:
    """Leave-one-condition-out: refit without each simulation, predict its cells.

    Every cell is first simulated on a grid around ``start`` (3 values per
    free parameter, x exp(-0.15), x1, x exp(0.15)); each fold's fit (as
    :func:`fit`: zero mean log error for one parameter, least squares for
    two) is solved on the cells' quadratic interpolants of log error in log
    parameters, and the left-out cells are then simulated at the fold's
    values. A fold whose optimum leaves the interpolated range is refitted
    by simulation.
    """
    conditions = list(dict.fromkeys(c[0] for c in cells))
    folds: list[dict[str, Any]] = []
    predicted: dict[Cell, float | None] = {}
    fold_fit = _interpolated_fold_fit(candidate, cells, free, start, cap, pool)
    for cond in conditions:
        train = [c for c in cells if c[0] != cond]
        test = [c for c in cells if c[0] == cond]
        if len(train) < len(free):
            raise ParameterError(f"cross-validation: leaving out {cond} leaves {len(train)} "
                                 f"cells for {len(free)} parameters")
        values = fold_fit(train)
        fitted = (Fit(values, train, {}, 0) if values is not None
                  else fit(candidate, train, free, start, cap, pool))
        ttf = run_cells(test, merge(candidate, free_overrides(fitted.values)), cap, pool)
        predicted.update(ttf)
        folds.append({"left_out": cond, "fitted": fitted.values,
                      "ratios": {cell_name(c): _ratio_or_none(t, c) for c, t in ttf.items()}})
        if progress is not None:
            progress(cond)
    return folds, Score(predicted, cap)


CV_LOG_STEP = 0.15


def _interpolated_fold_fit(
    candidate: dict[str, Any], cells: Sequence[Cell], free: Sequence[str],
    start: dict[str, float] | None, cap: float, pool: Executor | None,
) -> Callable[[Sequence[Cell]], dict[str, float] | None]:
    """Fold fitter on interpolated cells (see :func:`loco_cv`).

    Every cell is simulated on a 3-point (one parameter) or 3 x 3 (two) grid
    in log parameter, +-CV_LOG_STEP around ``start``; a fold's fit minimises
    the squared interpolated log errors of its training cells (one parameter:
    the zero of their mean, as :func:`fit`). None if the optimum leaves the
    grid's range (then the caller refits by simulation).
    """


    centre = dict(start or {})
    missing = [n for n in free if n not in centre]
    if missing:
        centre.update(fit(candidate, cells, free, centre, cap, pool).values)
    axes = [[math.log(centre[n]) + d for d in (-CV_LOG_STEP, 0.0, CV_LOG_STEP)] for n in free]
    errors: dict[tuple[float, ...], dict[Cell, float]] = {}
    for node in itertools.product(*axes):
        values = {n: math.exp(u) for n, u in zip(free, node, strict=True)}
        ttf = run_cells(cells, merge(candidate, free_overrides(values)), cap, pool)
        errors[node] = {c: log_error(ttf[c], c, cap) for c in cells}

    def weights(axis: list[float], u: float) -> list[float]:  # Lagrange basis, 3 nodes
        out = []
        for i, ui in enumerate(axis):
            w = 1.0
            for j, uj in enumerate(axis):
                if j != i:
                    w *= (u - uj) / (ui - uj)
            out.append(w)
        return out

    def interpolated(train: Sequence[Cell], point: Sequence[float]) -> np.ndarray:
        basis = [weights(axis, u) for axis, u in zip(axes, point, strict=True)]
        total = np.zeros(len(train))
        for idx in itertools.product(*(range(3) for _ in axes)):
            w = math.prod(basis[k][i] for k, i in enumerate(idx))
            node = tuple(axes[k][i] for k, i in enumerate(idx))
            total += w * np.array([errors[node][c] for c in train])
        return total

    lo = [axis[0] - CV_LOG_STEP for axis in axes]
    hi = [axis[-1] + CV_LOG_STEP for axis in axes]

    def fold(train: Sequence[Cell]) -> dict[str, float] | None:
        if len(free) == 1:
            def mean(u: float) -> float:
                return float(interpolated(train, [u]).mean())

            if mean(lo[0]) * mean(hi[0]) > 0.0:
                return None
            point = [brentq(mean, lo[0], hi[0], xtol=1e-6)]
        else:
            res = minimize(lambda x: float(np.sum(interpolated(train, x) ** 2)),
                           [axis[1] for axis in axes], method="L-BFGS-B",
                           bounds=list(zip(lo, hi, strict=True)))
            point = list(res.x)
            if any(min(x - a, b - x) < 1e-4 for x, a, b in zip(point, lo, hi, strict=True)):
                return None  # at the edge of the interpolated range
        return {n: float(math.exp(u)) for n, u in zip(free, point, strict=True)}

    return fold


def _validate_candidate(candidate: dict[str, Any]) -> None:
    for group, values in candidate.items():
        for key, value in values.items():
            check_value(f"{group}.{key}", value)


def calibrate(names: Sequence[str], fit_cells: Sequence[Cell], score_cells: Sequence[Cell],
              free: Sequence[str] = ("gain",), cap: float = 3.0, jobs: int = 2,
              progress: Callable[[str], None] | None = None) -> list[CandidateResult]:
    """Evaluate named candidates; best (most score cells within 15%, then RMS) first."""
    unknown = [n for n in names if n not in CANDIDATES]
    if unknown:
        raise ParameterError(f"unknown candidate(s) {', '.join(unknown)} (allowed: "
                             f"{', '.join(CANDIDATES)})")
    results = []
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for name in names:
            results.append(evaluate(name, CANDIDATES[name], fit_cells, score_cells, free, cap,
                                    pool))
            if progress is not None:
                progress(name)
    return sorted(results, key=lambda r: (-r.score.within, r.score.rms_log_error))


def format_results(results: Sequence[CandidateResult]) -> str:
    """Markdown table: candidate, fitted values, score-cell ratios and score."""
    if not results:
        return "(no candidates)"
    cells = list(results[0].score.ttf)
    head = ["candidate", "fitted", *[cell_name(c) for c in cells], "within 15%", "RMS log"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in results:
        fitted = ", ".join(f"{k} {v:.4g}" for k, v in r.fitted.values.items())
        ratios = [f"{x:.2f}" if (x := r.score.ratio(c)) is not None else f"> {r.score.cap:g}x"
                  for c in cells]
        lines.append("| " + " | ".join([r.name, fitted, *ratios,
                                         f"{r.score.within}/{len(cells)}",
                                         f"{r.score.rms_log_error:.3f}"]) + " |")
    return "\n".join(lines)
