"""Ctrl-C during a node's start-up: a quiet exit, not a KeyboardInterrupt traceback.

Imported first by the node executables (standard library only, so it is in
place before the ~2 s of numpy / rclpy / model imports).  When the process is
one of the node executables (``sys.argv[0]``), SIGINT ends the start-up with
exit code 0, as SIGINT ends a running node; each node's ``main`` installs its
own handler once it runs.  Importing this module anywhere else (tests, other
programs) changes nothing.
"""

from __future__ import annotations

import os
import signal
import sys
from typing import Any

#: The executables that import this module first (setup.py console_scripts).
NODE_EXECUTABLES = frozenset({"patient_node", "cpap_controller_node"})


def _stop_starting(_signum: int, _frame: Any) -> None:
    raise SystemExit(0)


def install(argv0: str | None = None) -> bool:
    """Quiet SIGINT for a node executable's start-up; True if installed."""
    name = os.path.splitext(os.path.basename(argv0 if argv0 is not None
                                             else (sys.argv[0] if sys.argv else "")))[0]
    if name not in NODE_EXECUTABLES:
        return False
    signal.signal(signal.SIGINT, _stop_starting)
    return True


install()
