"""Reproducible calibration of the volume-loss rule against Table 5.

The paper does not state the breath-to-breath rule precisely (docs/model.md,
"Volume-loss rule"). For each candidate reading (rule x driving point) this
fits the single free ``gain`` so that simulation 3 (high C_w, constant f)
fails at the paper's 0.30 h, then runs the other check simulations with that
gain and scores the candidate by the RMS of log(TTF/paper). Run with
``preterm-lung calibrate``; the result is written into docs/model.md by hand
and the chosen values are the defaults in params.py.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

from . import volume_loss
from .scenarios import TABLE5, run_to_failure

RULES = tuple(volume_loss.RULES)
DRIVES = tuple(volume_loss.DRIVES)
FIT_SCENARIO = "s3"
CHECK_SCENARIOS = ("s1", "s5", "s7", "s11", "s13")


def time_to_failure_hours(scenario: str, variant: str = "constant",
                          overrides: dict[str, Any] | None = None,
                          max_hours: float = 60.0) -> float | None:
    """TTF of one Table 5 cell (None if no failure within ``max_hours``)."""
    patient = run_to_failure(scenario, variant, overrides, max_hours)
    return patient.failure_time_s / 3600.0 if patient.failed else None


def _loss(rule: str, drive: str, gain: float) -> dict[str, Any]:
    return {"volume_loss": {"rule": rule, "drive": drive, "gain": gain}}


def fit_gain(rule: str, drive: str, target_hours: float | None = None) -> float:
    """Secant iteration in log space on gain so that TTF(s3) = the paper's value.

    Starts from a bracket found by stepping the gain x10 until TTF crosses
    the target (TTF falls monotonically with the gain).
    """
    target = target_hours or TABLE5[FIT_SCENARIO].paper_ttf_hours[0]
    g0, g1 = 0.01, 0.02
    f0 = _log_ratio(rule, drive, g0, target)
    f1 = _log_ratio(rule, drive, g1, target)
    for _ in range(6):
        if f0 * f1 <= 0.0:
            break
        step = 10.0 if f1 > 0.0 else 0.1
        g0, f0 = g1, f1
        g1 = g1 * step
        f1 = _log_ratio(rule, drive, g1, target)
    for _ in range(12):
        if abs(f1) < 0.002 or f1 == f0:
            break
        lg = math.log(g1) - f1 * (math.log(g1) - math.log(g0)) / (f1 - f0)
        lg = min(max(lg, math.log(g1) - 3.0), math.log(g1) + 3.0)
        g0, f0 = g1, f1
        g1 = math.exp(lg)
        f1 = _log_ratio(rule, drive, g1, target)
    return g1


def _log_ratio(rule: str, drive: str, gain: float, target: float) -> float:
    ttf = time_to_failure_hours(FIT_SCENARIO, overrides=_loss(rule, drive, gain), max_hours=10.0)
    return math.log((ttf or 10.0) / target)


@dataclass
class CandidateResult:
    rule: str
    drive: str
    gain: float
    ttf_hours: dict[str, float | None]

    @property
    def rms_log_error(self) -> float:
        errs = [math.log(v / TABLE5[k].paper_ttf_hours[0]) if v else math.log(4.0)
                for k, v in self.ttf_hours.items()]
        return math.sqrt(sum(e * e for e in errs) / len(errs))


def evaluate_candidate(rule: str, drive: str) -> CandidateResult:
    """Fit the gain on s3, then run the check scenarios."""
    gain = fit_gain(rule, drive)
    ttf = {FIT_SCENARIO: time_to_failure_hours(FIT_SCENARIO, overrides=_loss(rule, drive, gain))}
    for name in CHECK_SCENARIOS:
        cap = 4.0 * TABLE5[name].paper_ttf_hours[0]
        ttf[name] = time_to_failure_hours(name, overrides=_loss(rule, drive, gain), max_hours=cap)
    return CandidateResult(rule, drive, gain, ttf)


def calibrate(candidates: Iterable[tuple[str, str]] | None = None,
              jobs: int = 2) -> list[CandidateResult]:
    """Evaluate every candidate reading; best (lowest RMS log error) first."""
    pairs = list(candidates or [(r, d) for r in RULES for d in DRIVES])
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        results = list(pool.map(evaluate_candidate, *zip(*pairs, strict=True)))
    return sorted(results, key=lambda r: r.rms_log_error)


def format_results(results: list[CandidateResult]) -> str:
    """Markdown table of the calibration."""
    names = [FIT_SCENARIO, *CHECK_SCENARIOS]
    head = "| rule | drive | gain | " + " | ".join(
        f"{n} ({TABLE5[n].paper_ttf_hours[0]:g} h)" for n in names) + " | RMS log err |"
    lines = [head, "|" + "---|" * (len(names) + 4)]
    for r in results:
        cells = [f"{r.ttf_hours[n]:.3g}" if r.ttf_hours[n] else "> 4x" for n in names]
        lines.append(f"| {r.rule} | {r.drive} | {r.gain:.4g} | " + " | ".join(cells)
                     + f" | {r.rms_log_error:.3f} |")
    return "\n".join(lines)
