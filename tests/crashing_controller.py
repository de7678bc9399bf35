"""A controller that kills its own process on one infant (tests of a worker that dies).

Used by tests/test_cohort_dask.py as ``crashing_controller:CrashOnInfant`` (the
workers of the test's LocalCluster import it from tests/, as they inherit the
test process's sys.path).
"""

from __future__ import annotations

import os
import signal
from typing import Any


class CrashOnInfant:
    """SIGKILLs its process (as a segfault or the OOM killer would) when it is reset for
    the infant with sample index ``sample``; otherwise never commands anything."""

    PARAMETERS = {"sample": (0.0, 0.0, 1e6, False)}
    OBSERVATIONS = ("truth",)

    def __init__(self, sample: float = 0.0) -> None:
        self.sample = int(sample)

    def reset(self, context: Any) -> None:
        if context.infant.rpartition("-")[2] == str(self.sample):
            os.kill(os.getpid(), signal.SIGKILL)

    def decide(self, observation: Any) -> None:
        return None
