"""The reference controllers' logic now lives in :mod:`preterm_lung_sim.control`.

This module re-exports the policy classes (old import paths keep working) and
keeps :func:`run_in_process`, the lead's in-process loop (to move onto the
engine; :func:`preterm_lung_sim.control.loop.run_policy` is the engine-based
closed loop with observation modes).
"""

from __future__ import annotations

from typing import Any

from preterm_lung_sim.control.policies import (
    POLICIES,
    FixedPolicy,
    NonePolicy,
    PiPolicy,
    ThresholdPolicy,
    VtDropPolicy,
    make_policy,
)
from preterm_lung_sim.control.protocol import (
    CPAP_MAX_CMH2O,
    CPAP_MIN_CMH2O,
    Policy,
    PolicyParameterError,
    as_command,
    check_range,
)

__all__ = ["CPAP_MAX_CMH2O", "CPAP_MIN_CMH2O", "POLICIES", "FixedPolicy", "NonePolicy",
           "PiPolicy", "Policy", "PolicyParameterError", "ThresholdPolicy", "VtDropPolicy",
           "check_range", "make_policy", "run_in_process"]


def run_in_process(policy: Policy, params: Any, horizon_s: float,
                   max_breaths: int = 10_000_000) -> tuple[Any, list[tuple[float, float]]]:
    """Close ``policy`` around an in-process Patient, breath by breath.

    Returns ``(patient, commands)`` with commands as ``(time_s, cpap_cmh2o)``.
    A command decided on a breath applies from that breath's end, as in the
    lockstep trial.  No ROS; used to tune and cross-check the reference nodes.
    """
    from preterm_lung_sim.model import breath_loop as bl
    from preterm_lung_sim.model.patient import Patient

    patient = Patient(params)
    commands: list[tuple[float, float]] = []
    for _ in range(max_breaths):
        if patient.failed or patient.t_s >= horizon_s - 1e-9:
            break
        rows = patient.run_breaths(1, stop_on_failure=True, max_time_s=horizon_s)
        if len(rows) == 0:
            break
        breath = dict(zip(bl.METRIC_NAMES, rows[-1].tolist(), strict=True))
        command = as_command(policy.decide(breath))
        value = None if command is None else command.cpap_cmh2o
        if value is not None:
            patient.set_airway_opening_pressure(value)
            commands.append((patient.t_s, value))
    return patient, commands
