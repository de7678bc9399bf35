"""Decision logic of the reference CPAP controllers, without ROS.

Each policy sees one completed breath (the fields of ``BreathMetrics`` as a
mapping) and returns the CPAP command to publish after it, or ``None`` for
"no new command".  The ROS nodes in
:mod:`preterm_lung_sim.nodes.reference_controllers` wrap these classes, and
:func:`run_in_process` runs them against an in-process :class:`Patient`
breath by breath (the same loop the lockstep trial closes over DDS: the
command applies from the end of the breath that caused it).

* :class:`NonePolicy` -- never commands CPAP (the untreated infant).
* :class:`FixedPolicy` -- a constant CPAP from the first breath on.
* :class:`ThresholdPolicy` -- the paper's rule (Table 5, simulations 9-14):
  ``cpap_cmh2o`` (5 cmH2O) once F_rec,EI falls below ``trigger_frec``.
* :class:`PiPolicy` -- **beyond the paper**: a bounded, slew-limited PI
  controller on F_rec,EI (see its docstring).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from preterm_lung_sim.model.patient import COMMAND_RANGES

CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, _ = COMMAND_RANGES["cpap_pressure"]


class PolicyParameterError(ValueError):
    """A policy parameter outside its allowed range."""


def check_range(name: str, value: Any, lo: float, hi: float, open_lo: bool = False) -> float:
    """A finite number in [lo, hi] (or (lo, hi]); else PolicyParameterError naming it."""
    ok = (isinstance(value, (int, float)) and not isinstance(value, bool)
          and math.isfinite(value) and lo <= value <= hi and not (open_lo and value == lo))
    if not ok:
        raise PolicyParameterError(f"parameter '{name}' = {value!r} is outside the allowed "
                                   f"range {'(' if open_lo else '['}{lo:g}, {hi:g}]")
    return float(value)


class Policy:
    """Base class: ``decide(breath) -> CPAP (cmH2O) or None``."""

    #: parameter name -> (default, low, high, low bound open)
    PARAMETERS: dict[str, tuple[float, float, float, bool]] = {}

    def __init__(self, **params: Any) -> None:
        unknown = set(params) - set(self.PARAMETERS)
        if unknown:
            raise PolicyParameterError(f"unknown parameter(s) {', '.join(sorted(unknown))}")
        self.params: dict[str, float] = {}
        for name, (default, lo, hi, open_lo) in self.PARAMETERS.items():
            self.params[name] = check_range(name, params.get(name, default), lo, hi, open_lo)

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        raise NotImplementedError


class NonePolicy(Policy):
    """No CPAP ever."""

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        return None


class FixedPolicy(Policy):
    """``cpap_cmh2o`` from the end of the first breath on (one command)."""

    PARAMETERS = {"cpap_cmh2o": (5.0, CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, False)}

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.sent = False

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        if self.sent:
            return None
        self.sent = True
        return self.params["cpap_cmh2o"]


class ThresholdPolicy(Policy):
    """The paper's rule: ``cpap_cmh2o`` once F_rec,EI < ``trigger_frec`` (then held)."""

    PARAMETERS = {"trigger_frec": (0.9, 0.0, 1.0, True),
                  "cpap_cmh2o": (5.0, CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, False)}

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        self.sent = False

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        if self.sent or not float(breath["f_rec_ei"]) < self.params["trigger_frec"]:
            return None
        self.sent = True
        return self.params["cpap_cmh2o"]


@dataclass
class _PiState:
    reference: float | None = None  # first F_rec,EI seen (the infant's own baseline)
    engaged: bool = False
    integral: float = 0.0  # cmH2O (ki * integral of the error over simulated s)
    command: float = 0.0
    history: list[float] = field(default_factory=list)


class PiPolicy(Policy):
    """Bounded, slew-limited PI on F_rec,EI (beyond the paper).

    The controller takes the first breath's F_rec,EI as the infant's own
    baseline, stays off until F_rec,EI falls ``engage_drop`` below it (an early
    version of the paper's trigger), then regulates F_rec,EI to
    ``target_frec`` (0 = that baseline):

    ``e = target_frec - F_rec,EI`` (> 0 when alveoli are lost),
    ``I += ki * e * T`` (T = breath duration, s; clamped to [0, cpap_max]:
    anti-windup), ``u = base_cmh2o + kp * e + I``, then ``u`` is limited to
    ``[cpap_min, cpap_max]``, moved at most ``slew_cmh2o_per_breath`` from the
    last command, and rounded to ``step_cmh2o`` so the command does not
    chatter.  Once engaged it never goes below ``cpap_min`` (CPAP is not
    withdrawn from a derecruiting infant).  A command is published only when
    the rounded value changes.  Defaults were chosen on Table 5 s11/s13/s14 in
    the in-process loop (:func:`run_in_process`).
    """

    PARAMETERS = {
        "engage_drop": (0.001, 0.0, 1.0, False),  # engage below (first F_rec,EI - drop)
        "target_frec": (0.0, 0.0, 1.0, False),  # 0 = the first breath's F_rec,EI
        "base_cmh2o": (3.0, CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, False),
        "kp": (200.0, 0.0, 1e5, False),  # cmH2O per unit F_rec
        "ki": (0.05, 0.0, 1e3, False),  # cmH2O per unit F_rec per s
        "cpap_min": (3.0, CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, False),
        "cpap_max": (8.0, CPAP_MIN_CMH2O, CPAP_MAX_CMH2O, False),
        "slew_cmh2o_per_breath": (0.5, 0.0, 30.0, True),
        "step_cmh2o": (0.1, 0.0, 5.0, True),
    }

    def __init__(self, **params: Any) -> None:
        super().__init__(**params)
        p = self.params
        if p["cpap_min"] > p["cpap_max"]:
            raise PolicyParameterError(f"parameter 'cpap_min' = {p['cpap_min']:g} must not "
                                       f"exceed 'cpap_max' = {p['cpap_max']:g}")
        self.state = _PiState()

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        p, s = self.params, self.state
        if bool(breath.get("apnea", False)):
            return None  # no muscle effort this cycle: its F_rec,EI says little; hold
        f_rec = float(breath["f_rec_ei"])
        if s.reference is None:
            s.reference = f_rec
        target = p["target_frec"] or s.reference
        if not s.engaged:
            if not f_rec < s.reference - p["engage_drop"]:
                return None
            s.engaged = True
        e = target - f_rec
        s.integral = min(max(s.integral + p["ki"] * e * float(breath["duration_s"]), 0.0),
                         p["cpap_max"])
        u = min(max(p["base_cmh2o"] + p["kp"] * e + s.integral, p["cpap_min"]), p["cpap_max"])
        slew = p["slew_cmh2o_per_breath"]
        u = min(max(u, s.command - slew), s.command + slew) if s.history else u
        u = round(u / p["step_cmh2o"]) * p["step_cmh2o"]
        u = min(max(u, p["cpap_min"]), p["cpap_max"])
        if s.history and abs(u - s.command) < 1e-9:
            return None
        s.command = round(u, 6)
        s.history.append(s.command)
        return s.command


POLICIES: dict[str, type[Policy]] = {
    "none": NonePolicy, "fixed": FixedPolicy, "threshold": ThresholdPolicy, "pi": PiPolicy,
}


def make_policy(name: str, **params: Any) -> Policy:
    """A policy by name (``none``, ``fixed``, ``threshold``, ``pi``)."""
    if name not in POLICIES:
        raise PolicyParameterError(f"unknown policy '{name}' (allowed: {', '.join(POLICIES)})")
    return POLICIES[name](**params)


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
        value = policy.decide(breath)
        if value is not None:
            patient.set_airway_opening_pressure(value)
            commands.append((patient.t_s, value))
    return patient, commands
