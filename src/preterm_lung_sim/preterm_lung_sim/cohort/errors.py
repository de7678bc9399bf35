"""The cohort package's errors (reported by the CLI as one line, exit 2)."""

from __future__ import annotations


class CohortError(RuntimeError):
    """A cohort cannot run: no Dask scheduler at the address, workers that cannot load
    the model, a missing optional package.  Bad cohort *files* are ParameterErrors."""
