"""Virtual cohorts: sampled patients run to failure on Dask, with a summary.

No ROS import anywhere here: the cohort path runs on the same core as the
node and the CLI (``preterm_lung_sim.model``).

* :mod:`spec` -- cohort files (ROS 2 parameter-file style), validated at load;
* :mod:`distributions`, :mod:`sampling` -- bounded distributions, Sobol /
  Latin hypercube (scipy.stats.qmc) and Saltelli (SALib) designs;
* :mod:`runner` -- one batch of patients on a worker (rows, never exceptions);
* :mod:`engine` -- Dask LocalCluster or an existing scheduler, batches,
  Parquet parts as batches finish, resume;
* :mod:`results` -- the output directory; :mod:`summary`, :mod:`report` --
  survival with censoring, quantiles, Sobol indices, plots, report.md.

``run_cohort`` and ``write_report`` are imported lazily (they need dask and
matplotlib); ``load_cohort`` only needs the model.
"""

from __future__ import annotations

from typing import Any

from .spec import CohortSpec, load_cohort

__all__ = ["CohortSpec", "load_cohort", "run_cohort", "write_report"]


def __getattr__(name: str) -> Any:
    if name == "run_cohort":
        from .engine import run_cohort

        return run_cohort
    if name == "write_report":
        from .report import write_report

        return write_report
    raise AttributeError(name)
