"""Sampling designs: unit hypercube points -> sampled parameter values.

* ``sobol``: scrambled Sobol' sequence (``scipy.stats.qmc.Sobol``), the best
  space filling for a given number of patients (balanced for powers of two);
* ``lhs``: Latin hypercube (``scipy.stats.qmc.LatinHypercube``);
* ``saltelli``: the Saltelli/Sobol' design of SALib (``SALib.sample.sobol``,
  first and total order only: N (D + 2) points), needed for Sobol indices.

The design depends only on the cohort file (sampler, seed, patients,
distributions), never on the number of workers or on batches, so a resumed
run regenerates exactly the same patients.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
from scipy.stats import qmc

from .spec import CohortSpec


def salib_problem(spec: CohortSpec) -> dict[str, Any]:
    """The SALib problem: every input on the unit interval (mapped through its ppf)."""
    names = spec.parameter_names
    return {"num_vars": len(names), "names": names, "bounds": [[0.0, 1.0]] * len(names)}


def unit_design(spec: CohortSpec) -> np.ndarray:
    """(patients, D) points in [0, 1]^D."""
    d = len(spec.distributions)
    if spec.sampler == "saltelli":
        from SALib.sample import sobol as saltelli

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # N not a power of two: still valid, less balanced
            unit = saltelli.sample(salib_problem(spec), spec.saltelli_base_samples,
                                   calc_second_order=False, scramble=True, seed=spec.seed)
    else:
        if spec.sampler == "sobol":
            engine: qmc.QMCEngine = qmc.Sobol(d, scramble=True, seed=spec.seed)
        else:
            engine = qmc.LatinHypercube(d, seed=spec.seed)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Sobol balance warning for n != 2^k
            unit = engine.random(spec.patients)
    unit = np.asarray(unit, dtype=float)
    if unit.shape != (spec.patients, d):  # pragma: no cover - guards a library change
        raise RuntimeError(f"design has shape {unit.shape}, expected {(spec.patients, d)}")
    return unit


def design(spec: CohortSpec) -> np.ndarray:
    """(patients, D) sampled values: the parameter's units, or multipliers if relative.

    ``spec.arm_values(a, design(spec))`` gives arm ``a``'s values in units.
    """
    unit = unit_design(spec)
    cols = [dist.ppf(unit[:, j]) for j, dist in enumerate(spec.distributions.values())]
    return np.column_stack(cols) if cols else np.empty((spec.patients, 0))
