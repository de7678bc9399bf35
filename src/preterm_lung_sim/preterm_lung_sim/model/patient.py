"""The virtual patient: one object owning the state and the breath-to-breath loop.

Used by the batch CLI, the ROS node and the tests alike. Time only moves
through :meth:`Patient.advance`, which calls the compiled loop
(:func:`breath_loop.advance`). Commands (CPAP pressure, larynx resistance)
can change between any two calls, i.e. at any instant mid-breath.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import breath_loop as bl
from . import equations as eq
from . import integrator as ig
from .params import ParameterError, PatientParams
from .static_curves import resting_point
from .volume_loss import CLOSURE_BASES, DRIVES, RULES

#: Column names of a sample row: time, breath index, then the outputs.
SAMPLE_COLUMNS = ("t_s", "breath_index", *eq.OUTPUT_NAMES)

#: Accepted command ranges (physiological): name -> (low, high, unit). CPAP is a
#: non-negative airway-opening pressure; the larynx command is the expiratory R_u,m.
COMMAND_RANGES: dict[str, tuple[float, float, str]] = {
    "cpap_pressure": (0.0, 30.0, "cmH2O"),
    "larynx_resistance": (1.0, 5000.0, "cmH2O s/L"),
}


def check_command(name: str, value: float) -> float:
    """Validate a command value; raise ParameterError naming it and the accepted range."""
    lo, hi, unit = COMMAND_RANGES[name]
    if not (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value) and lo <= value <= hi):
        raise ParameterError(f"{name} = {value!r} {unit} is outside the accepted range "
                             f"[{lo:g}, {hi:g}]")
    return float(value)


class SolverError(RuntimeError):
    """The integrator could not advance (step too small or left the domain)."""


@dataclass
class Chunk:
    """Output of one :meth:`Patient.advance` call."""

    samples: np.ndarray  # (n, len(SAMPLE_COLUMNS))
    breaths: np.ndarray  # (m, bl.N_MET)


def scenario_vector(p: PatientParams) -> np.ndarray:
    """Breath-loop constants from the parameters."""
    sc = np.zeros(bl.N_SC)
    b, iv, vl, so = p.breathing, p.interventions, p.volume_loss, p.solver
    sc[bl.SC_RATE_VARIABLE] = 1.0 if b.rate_mode == "variable" else 0.0
    sc[bl.SC_VE_TARGET] = b.target_minute_ventilation_ml_min
    sc[bl.SC_WINDOW] = b.rate_window_breaths
    sc[bl.SC_APNEA] = 1.0 if b.apnea else 0.0
    sc[bl.SC_APNEA_START] = b.apnea_start_s
    sc[bl.SC_APNEA_DUR] = b.apnea_duration_s
    sc[bl.SC_CPAP_TRIGGER] = iv.cpap_trigger_f_rec
    sc[bl.SC_CPAP_P] = iv.cpap_pressure_cmh2o
    sc[bl.SC_LOSS_ON] = 1.0 if vl.enabled else 0.0
    sc[bl.SC_LOSS_RULE] = RULES[vl.rule]
    sc[bl.SC_LOSS_DRIVE] = DRIVES[vl.drive]
    sc[bl.SC_BROWN_RATIO] = vl.brown_volume_ratio
    sc[bl.SC_GAIN] = vl.gain
    sc[bl.SC_PERMANENT] = vl.permanent_closure_fraction
    sc[bl.SC_CLOSURE_BASIS] = CLOSURE_BASES[vl.closed_fraction]
    sc[bl.SC_FAIL_LOSS] = vl.failure_volume_loss
    sc[bl.SC_AMUS] = b.a_mus_cmh2o
    sc[bl.SC_PERIOD0] = 60.0 / b.rate_br_min
    sc[bl.SC_RTOL] = so.rtol
    sc[bl.SC_ATOL] = so.atol
    sc[bl.SC_HMAX] = so.max_step_s
    sc[bl.SC_PERIOD_MIN] = 0.2
    sc[bl.SC_PERIOD_MAX] = 10.0
    return sc


def initial_state(p: PatientParams) -> np.ndarray:
    """Table 6: V_dot(0), V_c(0), P_el(0) = P_el at FRC, P_ve(0)."""
    p_el0 = resting_point(p).p_el_cmh2o if p.initial.p_el_from_frc else p.initial.p_el_cmh2o
    return np.array([p.initial.flow_ml_s, p.initial.v_c_ml, p_el0, p.initial.p_ve_cmh2o])


class Patient:
    """A simulated preterm infant (~1 kg) breathing spontaneously."""

    def __init__(self, params: PatientParams) -> None:
        self.params = params
        self.reset()

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        """Back to the initial conditions and nominal parameters, t = 0."""
        self.y = initial_state(self.params)
        self.p = eq.pack(self.params)
        self.sc = scenario_vector(self.params)
        self.ls = np.zeros(bl.N_LS)
        self.ls[bl.LS_PREV_FREC] = -1.0  # no previous breath
        self.acc = ig.new_accumulator()
        self.vt_buf = np.zeros(self.params.breathing.rate_window_breaths)
        self.stats = np.zeros(ig.N_STATS)

    @property
    def t_s(self) -> float:
        """Simulated time (s)."""
        return float(self.ls[bl.LS_T0] + self.ls[bl.LS_TAU])

    @property
    def breath_index(self) -> int:
        return int(self.ls[bl.LS_BREATH])

    @property
    def failed(self) -> bool:
        return bool(self.ls[bl.LS_FAILED])

    @property
    def failure_time_s(self) -> float | None:
        return float(self.ls[bl.LS_FAIL_TIME]) if self.failed else None

    @property
    def cpap_triggered(self) -> bool:
        return bool(self.ls[bl.LS_CPAP_ON])

    @property
    def p_ao_cmh2o(self) -> float:
        return float(self.p[eq.PAO])

    @property
    def larynx_resistance_cmh2o_s_l(self) -> float:
        return float(self.p[eq.RUM_E] * 1000.0)

    # --------------------------------------------------------------- commands
    def set_airway_opening_pressure(self, p_ao_cmh2o: float) -> None:
        """CPAP: airway-opening pressure P_ao (cmH2O), from the next instant on."""
        self.p[eq.PAO] = check_command("cpap_pressure", p_ao_cmh2o)

    def set_larynx_resistance(self, r_u_m_cmh2o_s_l: float) -> None:
        """Expiratory laminar upper-airway resistance R_u,m (cmH2O s/L); 200 = braking."""
        eq.set_larynx(self.p, check_command("larynx_resistance", r_u_m_cmh2o_s_l))

    # ------------------------------------------------------------ integration
    def advance(self, duration_s: float, sample_period_s: float = 0.0,
                stop_on_failure: bool = False) -> Chunk:
        """Integrate ``duration_s`` of simulated time; return samples and breaths."""
        t_target = self.t_s + duration_s
        n_samples = int(math.ceil(duration_s / sample_period_s)) + 2 if sample_period_s > 0 else 0
        n_breaths = int(math.ceil(duration_s / self.sc[bl.SC_PERIOD_MIN])) + 2
        samples = np.empty((n_samples, len(SAMPLE_COLUMNS)))
        metrics = np.empty((n_breaths, bl.N_MET))
        n_s, n_b = bl.advance(t_target, self.y, self.p, self.sc, self.ls, self.acc,
                              self.vt_buf, self.stats, sample_period_s, samples, metrics,
                              stop_on_failure)
        self._check_status()
        return Chunk(samples=samples[:n_s], breaths=metrics[:n_b])

    def run_breaths(self, max_breaths: int, stop_on_failure: bool = True,
                    max_time_s: float = math.inf) -> np.ndarray:
        """Integrate up to ``max_breaths`` whole breaths (no samples); return metrics."""
        metrics = np.empty((max_breaths, bl.N_MET))
        samples = np.empty((0, len(SAMPLE_COLUMNS)))
        _, n_b = bl.advance(max_time_s, self.y, self.p, self.sc, self.ls, self.acc,
                            self.vt_buf, self.stats, 0.0, samples, metrics, stop_on_failure)
        self._check_status()
        return metrics[:n_b]

    def run(self, max_hours: float, chunk_breaths: int = 5000,
            progress: Callable[[float], None] | None = None) -> np.ndarray:
        """Run until failure or ``max_hours``; return every breath's metrics."""
        max_time = max_hours * 3600.0
        parts = []
        while not self.failed and self.t_s < max_time - 1e-6:
            t_before = self.t_s
            parts.append(self.run_breaths(chunk_breaths, True, max_time))
            if progress is not None:
                progress(self.t_s)
            if self.t_s <= t_before:  # cannot happen; never spin
                raise SolverError(f"no progress at t = {self.t_s:.6f} s")
        return np.concatenate(parts) if parts else np.empty((0, bl.N_MET))

    def _check_status(self) -> None:
        status = int(self.ls[bl.LS_STATUS])
        if status != ig.OK:
            self.ls[bl.LS_STATUS] = 0.0
            what = ("step size underflow" if status == ig.STEP_TOO_SMALL
                    else "state left the model's domain")
            raise SolverError(f"integrator stopped at t = {self.t_s:.3f} s: {what}")


def breath_dicts(metrics: np.ndarray) -> list[dict[str, float]]:
    """Metric rows as dicts keyed by BreathMetrics field names."""
    return [dict(zip(bl.METRIC_NAMES, map(float, row), strict=True)) for row in metrics]
