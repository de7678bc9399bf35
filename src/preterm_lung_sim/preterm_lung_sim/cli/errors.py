"""The command line's errors: what is printed as one line with exit code 2.

Every ``cli/*_cmds.py`` module raises :class:`CliError` (or a domain error of
:data:`USER_ERRORS`) for bad input; :func:`preterm_lung_sim.cli.main.main`
prints it as ``preterm-lung COMMAND: error: ...`` and returns 2, no traceback.
"""

from __future__ import annotations

from preterm_lung_sim.cohort.errors import CohortError
from preterm_lung_sim.fitting.errors import FitError
from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.model.patient import SolverError
from preterm_lung_sim.recording.bag_reader import BagError
from preterm_lung_sim.recording.bag_writer import RecordingError


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


#: Exception types reported as one line (exit 2).
USER_ERRORS: tuple[type[BaseException], ...] = (
    CliError, ParameterError, SolverError, BagError, RecordingError, CohortError, FitError)


def user_errors() -> tuple[type[BaseException], ...]:
    """:data:`USER_ERRORS` (a function: the node executables share it)."""
    return USER_ERRORS
