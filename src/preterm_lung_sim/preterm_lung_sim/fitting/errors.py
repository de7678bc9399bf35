"""The fitting package's one user-facing error."""

from __future__ import annotations


class FitError(ValueError):
    """A recording cannot be fitted (bad input, nothing to fit): one line, exit 2 in the CLI."""
