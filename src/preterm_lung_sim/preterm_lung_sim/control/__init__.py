"""CPAP controllers without ROS: the protocol, the reference policies, the in-process loop.

Floors: imports :mod:`~preterm_lung_sim.model`, :mod:`~preterm_lung_sim.interface`,
:mod:`~preterm_lung_sim.runner` and :mod:`~preterm_lung_sim.sensors`; never
nodes, trial, cohort or cli (they import this).

* :mod:`.protocol` -- ``reset(context)`` / ``decide(observation)``, :class:`Command`,
  ``module:Class`` loading with validated parameters;
* :mod:`.policies` -- none, fixed, threshold (the paper's rule), PI, vt_drop;
* :mod:`.loop` -- :func:`run_policy`: a controller on ``runner.engine.Engine``,
  observing ``truth`` or ``device``.
"""

from __future__ import annotations

from .policies import POLICIES, make_policy
from .protocol import (
    Command,
    Context,
    Controller,
    Policy,
    PolicyParameterError,
    check_range,
    load_controller,
)

__all__ = ["POLICIES", "Command", "Context", "Controller", "Policy", "PolicyParameterError",
           "check_range", "load_controller", "make_policy"]
