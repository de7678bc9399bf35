"""``preterm-lung``: the batch command line.

Each command module exposes ``add_parsers(subparsers)``; every subparser sets
``func(args) -> int``. Expected failures (bad scenario, unreadable YAML, bad
value, bad recording) raise :class:`CliError` or a domain error listed in
:data:`USER_ERRORS`; they print one line on stderr and exit 2, no traceback.
"""

from __future__ import annotations

import argparse
import signal
import sys

from .errors import CliError, user_errors

__all__ = ["CliError", "build_parser", "main", "user_errors"]


def build_parser() -> argparse.ArgumentParser:
    from . import cohort_cmds, fit_cmds, model_cmds, monitor_cmds, recording_cmds, trial_cmds

    parser = argparse.ArgumentParser(
        prog="preterm-lung",
        description="Virtual extremely preterm infant: batch simulations, paper "
        "reproduction, recordings.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    model_cmds.add_parsers(sub)
    recording_cmds.add_parsers(sub)
    cohort_cmds.add_parsers(sub)
    trial_cmds.add_parsers(sub)
    monitor_cmds.add_parsers(sub)
    fit_cmds.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    # Ctrl-C / SIGINT must finalise recordings even when started from a shell
    # that ignores SIGINT for background jobs (Python keeps an inherited SIG_IGN).
    signal.signal(signal.SIGINT, signal.default_int_handler)
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except user_errors() as exc:
        print(f"preterm-lung {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"preterm-lung {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
