"""The virtual patient: one object owning the state and the breath-to-breath loop.

Used by the batch CLI, the ROS node and the tests alike. Time only moves
through :meth:`Patient.advance`, which calls the compiled loop
(:func:`breath_loop.advance`). Commands (CPAP pressure, larynx resistance)
can change between any two calls, i.e. at any instant mid-breath.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from . import breath_loop as bl
from . import equations as eq
from . import integrator as ig
from . import state as st
from . import units
from .params import ParameterError, PatientParams, check_value, flatten, params_from_mapping
from .ranges import APNEA, APNEA_DURATION, COMMANDS

#: Column names of a sample row: time, breath index, then the outputs.
SAMPLE_COLUMNS = ("t_s", "breath_index", *eq.OUTPUT_NAMES)

#: The samples of a call without sampling (never written into: zero rows).
_NO_SAMPLES = np.empty((0, len(SAMPLE_COLUMNS)))

#: Command ranges as (low, high, unit), a view of :data:`.ranges.COMMANDS` (the one
#: definition; check through :func:`check_command`).
COMMAND_RANGES: dict[str, tuple[float, float, str]] = {
    name: (allowed.low, allowed.high, allowed.unit) for name, allowed in COMMANDS.items()
}


def check_command(name: str, value: float) -> float:
    """Validate a command value; raise ParameterError naming it and the allowed range."""
    return float(COMMANDS[name].check(name, value))


#: Apnea length accepted by :meth:`Patient.start_apnea` (s): (low, high], exclusive low;
#: a view of :data:`.ranges.APNEA_DURATION`.
APNEA_DURATION_RANGE_S = (APNEA_DURATION.low, APNEA_DURATION.high)

#: Parameters that :meth:`Patient.update_parameters` may change mid-run: group ->
#: allowed fields (None = every field of the group). Everything else is part of the
#: initial conditions or of the state the breath loop owns and is refused by name.
MID_RUN_PARAMETERS: dict[str, frozenset[str] | None] = {
    "breathing": frozenset({
        "a_mus_cmh2o", "rate_br_min", "rate_mode", "target_minute_ventilation_ml_min",
        "apnea", "apnea_start_s", "apnea_duration_s",
    }),
    "chest_wall": None,
    "upper_airway": None,
    "collapsible_airway": None,
    "small_airways": None,
    "viscoelastic": None,
    "lung": frozenset({"k_per_cmh2o"}),
    "interventions": frozenset({"cpap_trigger_f_rec", "cpap_trigger_pressure_cmh2o"}),
    "volume_loss": None,
    "solver": None,
}

#: Why a parameter cannot change mid-run (the ParameterError says it).
_MID_RUN_REFUSALS: dict[str, str] = {
    "volumes": "lung volumes fix the state's domain (a_w = RV)",
    "initial": "initial conditions only act at t = 0",
    "lung": "beta, gamma, c_F and d_F start the volume-loss state the breath loop updates",
    "interventions.p_ao_cmh2o": "it is the CPAP command; use set_cpap_pressure",
    "breathing.rate_window_breaths": "the V_T window of variable f is sized at start",
}


def check_mid_run(name: str) -> None:
    """Raise ParameterError if parameter ``group.field`` cannot change mid-run."""
    group, _, key = name.partition(".")
    allowed = MID_RUN_PARAMETERS.get(group, frozenset())
    if allowed is None or key in allowed:
        return
    why = _MID_RUN_REFUSALS.get(name) or _MID_RUN_REFUSALS.get(group, "not a mid-run parameter")
    raise ParameterError(f"parameter '{name}' cannot change mid-run: {why}")


def check_apnea_duration(duration_s: float) -> float:
    """Validate an apnea length (s); ParameterError naming it and the allowed range."""
    return float(APNEA_DURATION.check(APNEA, duration_s))


class SolverError(RuntimeError):
    """The integrator could not advance (step too small or left the domain)."""


@dataclass(slots=True)
class Chunk:
    """Output of one :meth:`Patient.advance` call."""

    samples: np.ndarray  # (n, len(SAMPLE_COLUMNS))
    breaths: np.ndarray  # (m, bl.N_MET)


#: Table 6 initial state y(0) (re-exported: the one definition is :func:`.state.initial_y`).
initial_state = st.initial_y


class Patient:
    """A simulated preterm infant (~1 kg) breathing spontaneously."""

    def __init__(self, params: PatientParams) -> None:
        self.params = params
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial conditions and nominal parameters, t = 0."""
        self.constants = st.constants(self.params)
        self.state = st.initial(self.params, self.constants)
        self.vt_buf = np.zeros(self.params.breathing.rate_window_breaths)
        # One-element views of the state's fields: ``view.item()`` reads a field as a
        # Python number ~10x faster than ``state[0][name]`` (the loop reads a few per
        # breath). Views into self.state: valid while the array is (update_parameters
        # writes into it in place; only reset makes a new one).
        self._fields = {name: self.state[name] for name in st.STATE.names or ()}
        f = self._fields
        self._t0, self._tau, self._status = f["t0_s"], f["tau_s"], f["status"]

    @property
    def y(self) -> np.ndarray:
        """The ODE state [V_dot, V_c, P_el, P_ve] (a view into :attr:`state`)."""
        return self.state[0]["y"]

    def _get(self, name: str) -> Any:
        """A scalar field of the state as a Python number (bool, int or float)."""
        return self._fields[name].item()

    @property
    def t_s(self) -> float:
        """Simulated time (s)."""
        return self._t0.item() + self._tau.item()

    @property
    def breath_index(self) -> int:
        return self._get("breath")

    @property
    def failed(self) -> bool:
        return self._get("failed")

    @property
    def failure_time_s(self) -> float | None:
        return self._get("failure_time_s") if self.failed else None

    @property
    def cpap_triggered(self) -> bool:
        return self._get("cpap_on")

    @property
    def p_ao_cmh2o(self) -> float:
        return self._get("p_ao_cmh2o")

    @property
    def larynx_resistance_cmh2o_s_l(self) -> float:
        return self._get("r_u_m_e_cmh2o_s_ml") * units.PER_ML_TO_PER_L

    # --------------------------------------------------------------- commands
    def set_cpap_pressure(self, cpap_pressure_cmh2o: float) -> None:
        """The ``cpap_pressure`` command (cmH2O): it sets P_ao, the pressure at the
        airway opening (state field ``p_ao_cmh2o``), from the next instant on."""
        self.state[0]["p_ao_cmh2o"] = check_command("cpap_pressure", cpap_pressure_cmh2o)

    def set_larynx_resistance(self, r_u_m_cmh2o_s_l: float) -> None:
        """Expiratory laminar upper-airway resistance R_u,m (cmH2O s/L); 200 = braking."""
        st.set_larynx(self.constants[0], self.state[0],
                      check_command("larynx_resistance", r_u_m_cmh2o_s_l))

    # ------------------------------------------------------ mid-run changes
    def update_parameters(self, overrides: Mapping[str, Any]) -> None:
        """Change parameters mid-run, keeping the state and the run's history.

        ``overrides`` is flat (``{'breathing.a_mus_cmh2o': 1.5}``) or nested
        (``{'breathing': {'a_mus_cmh2o': 1.5}}``) and validated like a parameter
        file (ParameterError naming the parameter on bad input; nothing changes
        then). Allowed: :data:`MID_RUN_PARAMETERS` (breathing pattern, chest wall,
        upper/collapsible/small airways, viscoelastic tissue, lung k, CPAP trigger
        settings, volume-loss options, solver tolerances); volumes, initial
        conditions, the recruitment curve (beta, gamma, c_F, d_F, which the volume
        loss updates), the P_ao command and the V_T window are refused.

        Kept: the state y, time, breath index, the volume-loss state (c_F, d_F,
        gamma, alpha, previous F_rec|EI), the commands in force (P_ao, larynx
        resistance, unless ``upper_airway.expiratory_r_u_m_cmh2o_s_l`` is given),
        the CPAP-trigger and failure flags, the variable-f window and the
        integrator's step size. Mechanical parameters act from the next instant;
        the breathing pattern (A_mus, rate) from the next breath, so Eq (13)
        stays continuous within a breath; at a breath boundary (e.g. after
        :meth:`run_breaths`) that is the breath about to start.
        ``self.params`` reflects the new values. Only model parameters are
        accepted (a node parameter is an unknown parameter here).
        """
        flat = flatten(dict(overrides))
        for name, value in flat.items():
            check_value(name, value)  # unknown names and bad values first
            check_mid_run(name)
        new = params_from_mapping(flat, self.params)
        c_new = st.constants(new)
        state = self.state.copy()  # the per-breath state is kept whole
        s, c, c_old = state[0], c_new[0], self.constants[0]
        if "upper_airway.expiratory_r_u_m_cmh2o_s_l" in flat:
            st.set_larynx(c, s, new.upper_airway.expiratory_r_u_m_cmh2o_s_l)
        elif (c["r_u_m_cmh2o_s_ml"], c["k_u_cmh2o_s2_ml2"]) != (
                c_old["r_u_m_cmh2o_s_ml"], c_old["k_u_cmh2o_s2_ml2"]):
            # keep the larynx command (expiratory R_u,m); K_u scales with it
            st.set_larynx(c, s, s["r_u_m_e_cmh2o_s_ml"] * units.PER_ML_TO_PER_L)
        if not ig.in_domain(s["y"], c, s):
            raise ParameterError(f"parameters {', '.join(sorted(flat))}: the current state "
                                 "lies outside the new model's domain (e.g. V_c >= V_c,max)")
        at_boundary = s["tau_s"] == 0.0 and not s["in_apnea"]
        if at_boundary:  # the breath about to start takes the new pattern
            s["a_mus_cmh2o"] = c["a_mus_cmh2o"]
            if not c["rate_variable"] or s["vt_count"] == 0:
                s["period_s"] = c["period_s"]
        self.constants[:] = c_new
        self.state[:] = state
        self.params = new

    def start_apnea(self, duration_s: float) -> None:
        """An apnea (A_mus = 0) of ``duration_s`` s in (0, 600], from the next breath boundary.

        Uses the model's apnea mechanism (docs/model.md, "Apnea"): the apnea
        replaces one breath, is flagged ``apnea`` in the breath metrics, and is
        not a breath for the failure check, the CPAP trigger, the volume loss
        or the V_T average. At a breath boundary (``t_s`` at the start of a
        breath, e.g. after :meth:`run_breaths`) it starts now; mid-breath the
        current breath finishes first. A later request before it starts
        replaces the duration; a scheduled ``breathing.apnea`` due at the same
        boundary follows it (at a boundary where the scheduled apnea has just
        begun, that apnea takes the new length).
        """
        duration = check_apnea_duration(duration_s)
        s = self.state[0]
        if s["tau_s"] == 0.0:
            s["in_apnea"] = True
            s["a_mus_cmh2o"] = 0.0
            s["period_s"] = duration
            s["apnea_request_s"] = 0.0
        else:
            s["apnea_request_s"] = duration

    # ------------------------------------------------------------ integration
    def advance(self, duration_s: float, sample_period_s: float = 0.0,
                stop_on_failure: bool = False, max_breaths: int | None = None) -> Chunk:
        """Integrate ``duration_s`` of simulated time; return samples and breaths.

        With ``max_breaths`` the call also stops at the end of that many
        completed breaths (``max_breaths=1``: exactly at the next breath
        boundary, or at ``duration_s`` if that comes first).
        """
        t_target = self._t0.item() + self._tau.item() + duration_s  # = self.t_s + duration_s
        n_breaths = int(math.ceil(duration_s / bl.PERIOD_MIN_S)) + 2
        if max_breaths is not None:
            n_breaths = min(n_breaths, max(1, int(max_breaths)))
        metrics = np.empty((n_breaths, bl.N_MET))  # new arrays each call: a Chunk is kept
        if sample_period_s > 0:
            n_samples = int(math.ceil(duration_s / sample_period_s)) + 2
            samples = np.empty((n_samples, len(SAMPLE_COLUMNS)))
        else:  # nothing is written into it: one shared empty array
            n_samples, samples = 0, _NO_SAMPLES
        n_s, n_b = bl.advance(t_target, self.constants, self.state, self.vt_buf,
                              sample_period_s, samples, metrics, stop_on_failure)
        if self._status.item() != ig.OK:
            self._check_status()
        return Chunk(samples if n_s == n_samples else samples[:n_s],
                     metrics if n_b == n_breaths else metrics[:n_b])

    def run_breaths(self, max_breaths: int, stop_on_failure: bool = True,
                    max_time_s: float = math.inf) -> np.ndarray:
        """Integrate up to ``max_breaths`` whole breaths (no samples); return metrics."""
        metrics = np.empty((max_breaths, bl.N_MET))
        _, n_b = bl.advance(max_time_s, self.constants, self.state, self.vt_buf, 0.0,
                            _NO_SAMPLES, metrics, stop_on_failure)
        self._check_status()
        return metrics[:n_b]

    def _check_status(self) -> None:
        status = self._status.item()
        if status != ig.OK:
            self.state[0]["status"] = ig.OK
            what = ("step size underflow" if status == ig.STEP_TOO_SMALL
                    else "state left the model's domain")
            raise SolverError(f"integrator stopped at t = {self.t_s:.3f} s: {what}")
