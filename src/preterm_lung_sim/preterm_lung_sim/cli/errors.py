"""The command line's errors: what is printed as one line with exit code 2.

Every ``cli/*_cmds.py`` module raises :class:`CliError` (or a domain error of
:data:`USER_ERRORS`) for bad input; :func:`preterm_lung_sim.cli.main.main`
prints it as ``preterm-lung COMMAND: error: ...`` and returns 2, no traceback.
"""

from __future__ import annotations

from preterm_lung_sim.cohort.errors import CohortError
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.model.patient import SolverError
from preterm_lung_sim.recording.bag_reader import BagError
from preterm_lung_sim.recording.bag_writer import RecordingError


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


#: Exception types reported as one line (exit 2).
USER_ERRORS: tuple[type[BaseException], ...] = (
    CliError, ParameterError, SolverError, BagError, RecordingError, CohortError)


def user_errors() -> tuple[type[BaseException], ...]:
    """:data:`USER_ERRORS` plus the errors of packages that define their own."""
    return USER_ERRORS + tuple(_EXTRA)


#: Further one-line error types registered by command modules (e.g. a fit's FitError).
_EXTRA: list[type[BaseException]] = []


def register(*errors: type[BaseException]) -> None:
    """Report these exception types as one line too (called by a command module)."""
    _EXTRA.extend(e for e in errors if e not in _EXTRA)
