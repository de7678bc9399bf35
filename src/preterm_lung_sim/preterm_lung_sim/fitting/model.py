"""The model side of a fit: parameters -> predicted flow (and P_pl) at the recording's times.

Every prediction is one run of the project's engine
(:class:`preterm_lung_sim.runner.engine.Engine`, sampled at the recording's
rate) of a scenario built from the prior parameters with the fitted ones
replaced: the recorded P_ao levels are the CPAP command (the first as
``interventions.p_ao_cmh2o``, later steps as scenario events), the model's
own CPAP trigger is off, the rate is constant (Eq 13 with the fitted period).
Volume loss stays **on** with the model's default rule: the fitted infant is
the same model the forecast runs, and the fitted recruitment parameters
(c_F, d_F) are their values at the model's t = 0 (one breath before the first
fitted sample). Within one minute the volume loss moves F_rec at EI by a few
per cent at most, so switching it off would change little, but it would make
the fitted infant a different model from the one that is forecast.

Model time = recording time (from the first fitted sample) + ``offset``; the
model output is interpolated at those times by a cubic spline (error 1e-5
ml/s RMS at 100 Hz against a 400 Hz run; linear interpolation: 5e-3). The offset (a
nuisance) is fitted with the parameters; its initial value comes from a
phase search over one breath, starting one breath into the model run (so
the model's initial transient is never compared).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline

from preterm_lung_sim.interface.scenario import Event, Scenario
from preterm_lung_sim.model.params import ParameterError, PatientParams, params_from_mapping
from preterm_lung_sim.model.patient import SAMPLE_COLUMNS, SolverError
from preterm_lung_sim.runner.engine import Engine, SampleCollector, sampled

from .data import Prepared
from .errors import FitError
from .parameters import OFFSET, FitParameter

#: Model output read for each fitted channel.
OUTPUT_OF = {"flow": "flow_ml_s", "p_es": "p_pl_cmh2o"}
_COL = {name: i for i, name in enumerate(SAMPLE_COLUMNS)}
#: Finite-difference step in x (log: relative 1e-3; linear: 1e-3 in the unit).
FD_STEP = 1e-3


def fit_base(prior: PatientParams, data: Prepared) -> PatientParams:
    """The prior with the recording's first CPAP level, no trigger, constant rate, no apnea."""
    return params_from_mapping({
        "interventions.p_ao_cmh2o": data.p_ao_levels[0][1],
        "interventions.cpap_trigger_f_rec": 0.0,
        "breathing.rate_mode": "constant",
        "breathing.apnea": False,
    }, prior)


@dataclass
class FitModel:
    """Predictions and weighted residuals for one recording."""

    data: Prepared
    base: PatientParams
    params: list[FitParameter]  # the fitted coordinates (the offset, if fitted, last)
    sigma: dict[str, float]  # noise scale per channel (weights 1/sigma)
    fixed: dict[str, float] = field(default_factory=dict)  # e.g. the offset when not fitted
    calls: int = 0
    failures: int = 0

    def __post_init__(self) -> None:
        self._cache_x: np.ndarray | None = None
        self._cache_y: np.ndarray | None = None
        d = self.data
        self._masks = {"flow": d.flow_ok}
        self._meas = {"flow": d.flow_ml_s}
        if d.p_es_cmh2o is not None and d.p_es_ok is not None:
            self._masks["p_es"] = d.p_es_ok
            self._meas["p_es"] = d.p_es_cmh2o

    # ----------------------------------------------------------- coordinates
    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    def x0(self) -> np.ndarray:
        return np.array([p.to_x(p.prior) for p in self.params])

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = zip(*(p.x_bounds for p in self.params), strict=True)
        return np.array(lo), np.array(hi)

    def values(self, x: np.ndarray) -> dict[str, float]:
        """Natural values of every fitted and fixed coordinate."""
        out = dict(self.fixed)
        out.update({p.name: p.from_x(float(v)) for p, v in zip(self.params, x, strict=True)})
        return out

    def patient_params(self, x: np.ndarray) -> PatientParams:
        vals = {k: v for k, v in self.values(x).items() if k != OFFSET}
        return params_from_mapping(vals, self.base)

    # ----------------------------------------------------------- prediction
    def simulate(self, params: PatientParams, offset_s: float) -> np.ndarray:
        """Sample rows of the model from t = 0 past the last recorded time (+ offset)."""
        d = self.data
        end = float(d.t_s[-1]) + offset_s + 2.0 / d.rate_hz
        events = tuple(Event(t0 + offset_s, "cpap_pressure_cmh2o", level)
                       for t0, level in d.p_ao_levels[1:])
        samples = SampleCollector()
        engine = Engine(Scenario("fit", params, horizon_s=end, events=events), [samples],
                        sampled(d.rate_hz, chunk_s=max(end, 1.0)), stop_on_failure=False)
        engine.run()
        self.calls += 1
        return samples.samples

    def predict_all(self, x: np.ndarray) -> dict[str, np.ndarray]:
        """Predicted channels at every recorded time (NaN where the run did not reach)."""
        vals = self.values(x)
        offset = float(vals.get(OFFSET, 0.0))
        rows = self.simulate(self.patient_params(x), offset)
        t_model = self.data.t_s + offset
        inside = (t_model >= rows[0, 0]) & (t_model <= rows[-1, 0])
        out = {}
        for ch in self._masks:
            spline = CubicSpline(rows[:, 0], rows[:, _COL[OUTPUT_OF[ch]]])
            out[ch] = np.where(inside, spline(t_model), np.nan)
        return out

    def predict(self, x: np.ndarray) -> np.ndarray | None:
        """Stacked predictions at the fitted samples (None: the model could not run there)."""
        x = np.asarray(x, dtype=float)
        if self._cache_x is not None and np.array_equal(x, self._cache_x):
            return self._cache_y
        try:
            pred = self.predict_all(x)
        except (SolverError, ParameterError, FloatingPointError):
            self.failures += 1
            y = None
        else:
            y = np.concatenate([pred[ch][m] for ch, m in self._masks.items()])
            if not np.all(np.isfinite(y)):
                self.failures += 1
                y = None
        self._cache_x, self._cache_y = x.copy(), y
        return y

    @property
    def measured(self) -> np.ndarray:
        return np.concatenate([self._meas[ch][m] for ch, m in self._masks.items()])

    @property
    def weights(self) -> np.ndarray:
        return np.concatenate([np.full(int(m.sum()), 1.0 / self.sigma[ch])
                               for ch, m in self._masks.items()])

    @property
    def channel_slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for ch, m in self._masks.items():
            n = int(m.sum())
            out[ch] = slice(start, start + n)
            start += n
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """Weighted residuals (measured - model) / sigma; a large constant where the model fails."""
        y = self.predict(x)
        if y is None:
            return np.full(len(self.measured), 1e3)
        return (self.measured - y) * self.weights

    def jacobian(self, x: np.ndarray, steps: np.ndarray | None = None) -> np.ndarray:
        """d(residuals)/dx by forward differences (steps FD_STEP, toward the interior)."""
        x = np.asarray(x, dtype=float)
        r0 = self.residuals(x)
        lo, hi = self.bounds()
        jac = np.empty((len(r0), len(x)))
        for j in range(len(x)):
            h = FD_STEP if steps is None else float(steps[j])
            if x[j] + h > hi[j]:
                h = -h
            xj = x.copy()
            xj[j] += h
            jac[:, j] = (self.residuals(xj) - r0) / h
        self._cache_x = None  # the last call was a perturbed point
        return jac

    def output_jacobian(self, x: np.ndarray) -> np.ndarray:
        """d(model outputs at the fitted samples)/dx (unweighted)."""
        return -self.jacobian(x) / self.weights[:, None]


def noise_sigma(values: np.ndarray, ok: np.ndarray) -> float:
    """White-noise scale from third differences (robust): sigma = 1.4826 MAD(d3) / sqrt(20).

    A smooth breathing signal contributes little to third differences at the
    recording's rate; a noise-free recording gives a small positive floor.
    """
    v = np.where(ok, values, np.nan)
    d3 = np.diff(v, 3)
    d3 = d3[np.isfinite(d3)]
    if len(d3) < 10:
        raise FitError("too few consecutive valid samples to estimate the noise")
    mad = float(np.median(np.abs(d3 - np.median(d3))))
    spread = float(np.nanstd(v))
    return max(1.4826 * mad / math.sqrt(20.0), 1e-6 * max(spread, 1e-9))
