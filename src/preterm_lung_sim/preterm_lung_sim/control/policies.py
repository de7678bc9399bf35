"""The reference CPAP controllers: examples of the controller protocol.

Each sees one completed breath (a mapping of its observation) and returns the
CPAP command to apply after it, or ``None`` for "no new command".  The ROS
nodes in :mod:`preterm_lung_sim.nodes.reference_controllers` and the generic
``policy_node`` wrap these classes; :func:`preterm_lung_sim.control.loop.run_policy`
runs them in process on the one simulation loop.

* :class:`NonePolicy` -- never commands CPAP (the untreated infant).
* :class:`FixedPolicy` -- a constant CPAP from the first breath on.
* :class:`ThresholdPolicy` -- the paper's rule (Table 5, simulations 9-14):
  ``cpap_pressure_cmh2o`` (5 cmH2O) once F_rec,EI falls below ``trigger_frec``
  (reads ``truth``: F_rec,EI is not measurable at a cot side).
* :class:`PiPolicy` -- **beyond the paper**: a bounded, slew-limited PI
  controller on F_rec,EI (see its docstring; reads ``truth``).
* :class:`VtDropPolicy` -- **beyond the paper**, reads ``device``: CPAP once
  the measured tidal volume has fallen below a fraction of the infant's own
  baseline (what a device can see of derecruitment).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from preterm_lung_sim.interface.contract import CPAP_LEVEL, TRIGGER_FREC

from .protocol import (
    CPAP_MAX_CMH2O,
    CPAP_MIN_CMH2O,
    OBSERVATION_MODES,
    Policy,
    PolicyParameterError,
    parameter,
)


class NonePolicy(Policy):
    """No CPAP ever."""

    OBSERVATIONS = OBSERVATION_MODES

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        return None


class FixedPolicy(Policy):
    """``cpap_pressure_cmh2o`` from the end of the first breath on (one command)."""

    PARAMETERS = {"cpap_pressure_cmh2o": parameter(CPAP_LEVEL)}
    OBSERVATIONS = OBSERVATION_MODES

    def start(self) -> None:
        self.sent = False

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        if self.sent:
            return None
        self.sent = True
        return self.params["cpap_pressure_cmh2o"]


class ThresholdPolicy(Policy):
    """The paper's rule: ``cpap_pressure_cmh2o`` once F_rec,EI < ``trigger_frec`` (then held)."""

    PARAMETERS = {"trigger_frec": parameter(TRIGGER_FREC),
                  "cpap_pressure_cmh2o": parameter(CPAP_LEVEL)}

    def start(self) -> None:
        self.sent = False

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        if self.sent or not float(breath["f_rec_ei"]) < self.params["trigger_frec"]:
            return None
        self.sent = True
        return self.params["cpap_pressure_cmh2o"]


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
    the in-process loop.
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

    def start(self) -> None:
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


class VtDropPolicy(Policy):
    """CPAP once the measured V_T falls below ``fraction`` of the infant's baseline.

    Reads ``device`` observations (``tidal_volume_ml``: the leak-compensated,
    noisy estimate).  Baseline = median of the first ``baseline_breaths``
    breaths; the trigger compares the median of the last ``window_breaths``
    (robust to noise and mouth-open episodes) with ``fraction`` x baseline,
    then commands ``cpap_pressure_cmh2o`` once and holds it.  Also reads ``truth``
    (the model's alveolar V_T), so the same rule can be compared both ways.
    """

    PARAMETERS = {
        "fraction": (0.85, 0.0, 1.0, True),
        "baseline_breaths": (60.0, 1.0, 10_000.0, False),
        "window_breaths": (30.0, 1.0, 10_000.0, False),
        "cpap_pressure_cmh2o": parameter(CPAP_LEVEL),
    }
    OBSERVATIONS = OBSERVATION_MODES

    def start(self) -> None:
        self.first: list[float] = []
        self.recent: list[float] = []
        self.baseline: float | None = None
        self.sent = False

    def decide(self, breath: Mapping[str, Any]) -> float | None:
        if self.sent or bool(breath.get("apnea", False)):
            return None
        vt = float(breath["tidal_volume_ml"])
        if vt != vt:  # NaN: nothing measured this breath
            return None
        p = self.params
        if self.baseline is None:
            self.first.append(vt)
            if len(self.first) >= int(p["baseline_breaths"]):
                self.baseline = _median(self.first)
            return None
        self.recent.append(vt)
        window = int(p["window_breaths"])
        if len(self.recent) > window:
            del self.recent[0]
        if len(self.recent) == window and _median(self.recent) < p["fraction"] * self.baseline:
            self.sent = True
            return p["cpap_pressure_cmh2o"]
        return None


def _median(values: list[float]) -> float:
    s = sorted(values)
    n = len(s)
    return s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])


POLICIES: dict[str, type[Policy]] = {
    "none": NonePolicy, "fixed": FixedPolicy, "threshold": ThresholdPolicy, "pi": PiPolicy,
    "vt_drop": VtDropPolicy,
}


def make_policy(name: str, **params: Any) -> Policy:
    """A reference policy by name (``none``, ``fixed``, ``threshold``, ``pi``, ``vt_drop``)."""
    if name not in POLICIES:
        raise PolicyParameterError(f"unknown policy '{name}' (allowed: {', '.join(POLICIES)})")
    return POLICIES[name](**params)
