"""Table 5: the 14 simulations x 3 breathing variants beside the paper's values.

A cell is a Table 5 row and a variant (``model.scenarios``), run on the one
loop to failure or :data:`TABLE5_MAX_HOURS`.
"""

from __future__ import annotations

import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from tqdm import tqdm

from preterm_lung_sim.interface.scenario import load_scenario
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.model.scenarios import (
    CLOSURE_PAIRS,
    PAPER_ORDERINGS,
    TABLE5,
    VARIANTS,
    resolve,
)
from preterm_lung_sim.runner.engine import Outcome, run_scenario

#: Hours after which a Table 5 cell is reported as "no failure" (paper max: 24.7 h).
TABLE5_MAX_HOURS = 60.0


def run_cell(name: str, variant: str = "constant", overrides: dict[str, Any] | None = None,
             max_hours: float = TABLE5_MAX_HOURS) -> Outcome:
    """One Table 5 cell on the one loop, to failure or ``max_hours``."""
    return run_scenario(load_scenario(name, overrides, variant=variant), max_hours=max_hours)


def table5_cell(name: str, variant: str, max_hours: float = TABLE5_MAX_HOURS,
                overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """TTF of one Table 5 cell beside the paper's value."""
    start = time.perf_counter()
    outcome = run_cell(name, variant, overrides, max_hours)
    ttf = outcome.ttf_hours
    paper = TABLE5[name].paper_ttf_hours[VARIANTS.index(variant)]
    return {"scenario": name, "variant": variant, "ttf_hours": ttf, "paper_hours": paper,
            "ratio": None if ttf is None else ttf / paper, "breaths": outcome.breaths,
            "wall_s": time.perf_counter() - start}


def run_table5(jobs: int = 2, scenarios: list[str] | None = None,
               progress: bool = True,
               overrides: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Every requested cell, in table order, run on ``jobs`` processes."""
    if jobs < 1:
        raise ParameterError(f"--jobs = {jobs} must be at least 1")
    names = [resolve(s)[0] for s in scenarios] if scenarios else list(TABLE5)
    for name in names:
        if name not in TABLE5:
            raise ParameterError(f"'{name}' is not a Table 5 row (s1..s14)")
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
            row += [fmt(c["ttf_hours"]), f"{c['paper_hours']:g}", ratio]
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




def fmt(value: float | None, digits: int = 3) -> str:
    return "-" if value is None else f"{value:.{digits}g}"
