"""``analyze`` and ``replay`` subcommands (recordings)."""

from __future__ import annotations

import argparse


def add_parsers(sub: argparse._SubParsersAction) -> None:  # noqa: ARG001
    """Placeholder until the recording commands land."""
