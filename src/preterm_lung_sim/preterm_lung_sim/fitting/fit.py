"""Fit the virtual infant to a prepared recording.

Steps (docs/fitting.md):

1. noise scale per channel (third differences), the initial rate from the
   inspiration onsets, the time offset from a phase search over one breath;
2. a pre-fit of the forced coordinates (A_mus, rate, offset) with every other
   parameter at its prior;
3. identifiability at the pre-fit point (:mod:`.identifiability`): the subset;
4. bounded nonlinear least squares (``scipy.optimize.least_squares``, ``trf``)
   over the subset, then the noise scales re-estimated from the residuals and
   one more fit with those weights;
5. the covariance ``s^2 (J'J)^-1`` from the Jacobian at the estimate, inflated
   for correlated residuals (lag-1 autocorrelation rho per channel:
   variance x (1 + rho)/(1 - rho), the AR(1) effective sample size), and 95%
   Wald intervals in x (log for positive parameters), mapped back;
6. profile likelihood for the leading parameters: each fixed on a grid, the
   others refitted; the 95% profile interval is where the (inflated)
   chi-square rises by less than 3.84.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from preterm_lung_sim.model.params import PatientParams, params_from_mapping, to_flat_dict
from preterm_lung_sim.model.patient import SolverError

from . import identifiability as ident
from .data import Prepared
from .errors import FitError
from .model import _COL, FitModel, fit_base, noise_sigma
from .parameters import (
    CANDIDATES,
    FORCED,
    OFFSET,
    FitParameter,
    fit_parameter,
    offset_parameter,
)

Z95 = 1.959963984540054
CHI2_95 = 3.841458820694124
#: The model's numerical accuracy relative to a channel's spread: the integrator at its
#: default tolerances is 2e-5 ml/s RMS from a 1e-8 reference on a 14 ml/s (SD) flow, 1.4e-6;
#: intervals never assume less noise than 1e-5 of the spread (noise-free recordings).
NUMERICAL_FLOOR = 1e-5



@dataclass
class Estimate:
    """One fitted coordinate."""

    name: str
    value: float
    prior: float
    lower: float  # 95% interval from the Jacobian (measurement noise), natural units
    upper: float
    se_x: float  # its standard error in x
    lower_total: float  # 95% interval adding the prior uncertainty of the parameters
    upper_total: float  # left at their prior ("consider" covariance)
    se_total_x: float
    unit: str
    transform: str
    profile: tuple[float, float] | None = None  # 95% profile-likelihood interval
    profile_curve: list[tuple[float, float]] | None = None  # (value, delta chi^2)
    at_bound: bool = False

    def covers(self, value: float) -> bool:
        return self.lower <= value <= self.upper

    def to_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


@dataclass
class FitResult:
    data: Prepared
    estimates: list[Estimate]
    identifiability: ident.Identifiability
    params: PatientParams  # the fitted infant (prior + estimates)
    prior: PatientParams
    offset_s: float
    correlation: np.ndarray
    cov_x: np.ndarray
    sigma: dict[str, float]
    rms: dict[str, float]  # residual RMS per channel (natural units)
    rho: dict[str, float]  # lag-1 autocorrelation of residuals per channel
    inflation: float
    predicted: dict[str, np.ndarray]  # every recorded time
    n_samples: int
    simulations: int
    wall_s: float
    cost_prior: float
    cost: float
    subset_at_estimate: list[str] = field(default_factory=list)  # the analysis there
    prior_name: str = "prior"
    prior_costs: dict[str, float] = field(default_factory=dict)  # pre-fit cost per prior
    cov_noise_x: np.ndarray | None = None  # covariance from the noise alone (x units)
    #: the parameters left at their prior: names, prior values, prior Delta x, and
    #: d x_hat / d x_fixed (the linear response of the estimates to them)
    fixed_names: list[str] = field(default_factory=list)
    fixed_x: np.ndarray | None = None
    fixed_dx: np.ndarray | None = None
    fixed_gain: np.ndarray | None = None
    fitted_params: list[FitParameter] = field(default_factory=list)
    fixed_params: list[FitParameter] = field(default_factory=list)
    x_hat: np.ndarray | None = None
    optimizer: dict[str, Any] = field(default_factory=dict)

    @property
    def fitted_names(self) -> list[str]:
        return [e.name for e in self.estimates]

    def estimate(self, name: str) -> Estimate:
        for e in self.estimates:
            if e.name == name:
                return e
        raise KeyError(name)

    @property
    def model_estimates(self) -> list[Estimate]:
        return [e for e in self.estimates if e.name != OFFSET]

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.data.source,
            "duration_s": self.data.duration_s,
            "rate_hz": self.data.rate_hz,
            "channels": self.data.channels,
            "n_samples": self.n_samples,
            "notes": list(self.data.notes),
            "p_ao_levels": [list(x) for x in self.data.p_ao_levels],
            "estimates": [e.to_dict() for e in self.estimates],
            "at_prior": {n: to_flat_dict(self.prior)[n]
                         for n in self.identifiability.at_prior},
            "identifiability": self.identifiability.to_dict(),
            "correlation": {"names": self.fitted_names,
                            "matrix": np.round(self.correlation, 4).tolist()},
            "sigma": self.sigma, "residual_rms": self.rms, "residual_rho": self.rho,
            "variance_inflation": self.inflation,
            "cost_prior": self.cost_prior, "cost": self.cost,
            "simulations": self.simulations, "wall_s": self.wall_s,
            "subset_at_estimate": self.subset_at_estimate,
            "prior": self.prior_name, "prior_costs": self.prior_costs,
            "optimizer": self.optimizer,
        }


def _phase_search(model: FitModel, period_s: float) -> float:
    """Offset in [T, 2T) that best aligns the prior model's flow with the recording's."""
    d = model.data
    probe = FitModel(d, model.base, [], model.sigma, fixed={OFFSET: 0.0})
    # the model run covers the recording shifted by up to 2 T
    rows = probe.simulate(model.base, 2.0 * period_s)

    t_m, f_m = rows[:, 0], rows[:, _COL["flow_ml_s"]]
    span = min(d.t_s[-1], 10.0 * period_s)
    use = (d.t_s <= span) & d.flow_ok
    t_r, f_r = d.t_s[use], d.flow_ml_s[use]
    best, best_cost = period_s, math.inf
    for off in np.arange(period_s, 2.0 * period_s, 0.5 / d.rate_hz):
        pred = np.interp(t_r + off, t_m, f_m)
        cost = float(np.sum((pred - f_r) ** 2))
        if cost < best_cost:
            best, best_cost = float(off), cost
    return best


def _solve(model: FitModel, x0: np.ndarray, max_nfev: int = 60) -> Any:
    lo, hi = model.bounds()
    x0 = np.clip(x0, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    scale = np.array([p.prior_dx for p in model.params])
    return least_squares(model.residuals, x0, jac=model.jacobian, bounds=(lo, hi),
                         method="trf", x_scale=scale, max_nfev=max_nfev,
                         xtol=1e-8, ftol=1e-10, gtol=1e-10)


def _rho(r: np.ndarray) -> float:
    if len(r) < 3 or not np.any(r):
        return 0.0
    a = r - r.mean()
    den = float(a @ a)
    return float((a[1:] @ a[:-1]) / den) if den > 0 else 0.0


def _prefit(data: Prepared, prior: PatientParams, sigma: dict[str, float]
            ) -> tuple[PatientParams, dict[str, Any], dict[str, float], float, int]:
    """Steps 1-2 for one prior: (fit base, its flat dict, pre-fit values, cost, simulations)."""

    base = fit_base(prior, data)
    period = data.period_s
    rate = 60.0 / period
    lo_r, hi_r = fit_parameter("breathing.rate_br_min", to_flat_dict(base)).x_bounds
    if not math.exp(lo_r) <= rate <= math.exp(hi_r):
        raise FitError(f"breathing rate {rate:.1f} br/min is outside the model's fit range "
                       f"[{math.exp(lo_r):.0f}, {math.exp(hi_r):.0f}] br/min")
    base = params_from_mapping({"breathing.rate_br_min": rate}, base)
    flat = to_flat_dict(base)
    probe = FitModel(data, base, [], sigma)
    try:
        offset0 = _phase_search(probe, period)
    except SolverError:
        return base, flat, {}, math.inf, probe.calls
    forced = [fit_parameter(n, flat) for n in FORCED] + [offset_parameter(offset0, period)]
    pre = FitModel(data, base, forced, sigma)
    sol = _solve(pre, pre.x0(), max_nfev=30)
    ok = pre.predict(sol.x) is not None
    cost = float(0.5 * np.sum(sol.fun ** 2)) if ok else math.inf
    return base, flat, pre.values(sol.x), cost, probe.calls + pre.calls


def fit_recording(data: Prepared, prior: PatientParams | dict[str, PatientParams], *,
                  candidates: tuple[str, ...] = CANDIDATES, profile: int = 3,
                  progress: Callable[[str], None] | None = None,
                  gamma_max: float = ident.GAMMA_MAX) -> FitResult:
    """Fit ``data`` starting from ``prior`` (see the module docstring).

    ``prior`` may be several named priors (e.g. the four Table 3 infants): each is
    pre-fitted (A_mus, rate, offset free) and the one with the lowest cost is used.
    """

    start = time.perf_counter()
    say = progress or (lambda _msg: None)
    sigma = {"flow": noise_sigma(data.flow_ml_s, data.flow_ok)}
    if data.p_es_cmh2o is not None and data.p_es_ok is not None:
        sigma["p_es"] = noise_sigma(data.p_es_cmh2o, data.p_es_ok)
    period = data.period_s
    priors = prior if isinstance(prior, dict) else {"prior": prior}
    sims = 0
    # 1-2: offset search and pre-fit of the forced coordinates (for each prior)
    best: tuple[float, str] = (math.inf, "")
    prefits: dict[str, tuple[PatientParams, dict[str, Any], dict[str, float]]] = {}
    prior_costs: dict[str, float] = {}
    for name, pp in priors.items():
        say(f"phase search and pre-fit of A_mus, rate, offset (prior {name})")
        base, flat, pre_vals, cost, calls = _prefit(data, pp, sigma)
        sims += calls
        prefits[name] = (base, flat, pre_vals)
        prior_costs[name] = cost
        if cost < best[0]:
            best = (cost, name)
    if not math.isfinite(best[0]):
        raise FitError("the model cannot run at any prior for this recording (solver failure)")
    prior_name = best[1]
    prior = priors[prior_name]
    base, flat, pre_vals = prefits[prior_name]
    base1 = params_from_mapping({n: pre_vals[n] for n in FORCED}, base)
    flat1 = to_flat_dict(base1)

    # 3: identifiability at the pre-fit point (the prior with the fitted A_mus, rate and
    # offset): the same point for every recording of one population, so the subset is
    # stable; the analysis is repeated at the estimate for the covariance and reported
    point = {**flat1, **pre_vals}
    say("sensitivities of every candidate")
    first = _identify(data, base, point, sigma, candidates, period, gamma_max)
    sims += first.calls
    idn = first.idn
    # 4: the fit of that subset; with two channels re-weighted from its residuals and refitted
    chosen = [offset_parameter(float(point[OFFSET]), period) if n == OFFSET
              else fit_parameter(n, flat) for n in idn.selected]
    say(f"fitting {len(chosen)} coordinates")
    model = FitModel(data, base, chosen, sigma)
    x0 = np.array([p.to_x(float(point[p.name])) for p in chosen])
    cost_prior = float(0.5 * np.sum(model.residuals(x0) ** 2))
    sol = sol2 = _solve(model, x0)
    sims += model.calls
    if len(sigma) > 1:
        r = model.residuals(sol.x) / model.weights
        sigma = {ch: max(float(np.sqrt(np.mean(r[sl] ** 2))), 1e-12)
                 for ch, sl in model.channel_slices.items()}
        model = FitModel(data, base, chosen, sigma)
        say("refit with residual-based weights")
        sol2 = _solve(model, sol.x)
        sims += model.calls
    x_hat = sol2.x
    if model.predict(x_hat) is None:
        raise FitError("the fit ended where the model cannot run (solver failure); try "
                       "another --prior")
    point = {**flat, **model.values(x_hat)}
    say("sensitivities at the estimate")
    here = _identify(data, base, point, sigma, candidates, period, gamma_max)
    sims += here.calls
    r_nat = model.residuals(x_hat) / model.weights
    rms = {ch: float(np.sqrt(np.mean(r_nat[sl] ** 2))) for ch, sl in model.channel_slices.items()}
    rho = {ch: _rho(r_nat[sl]) for ch, sl in model.channel_slices.items()}
    inflation = _inflation(model, r_nat)

    # 5: covariance (noise, inflated for correlated residuals, plus the prior uncertainty of
    # the parameters left at their prior: "consider" covariance) and Wald intervals
    names_all = here.names
    cols = [names_all.index(n) for n in model.names]
    rest = [i for i in range(len(names_all)) if i not in cols]
    n, p = len(r_nat), len(cols)
    # noise per channel: the residual RMS (n - p degrees of freedom), never below the
    # model's numerical accuracy (NUMERICAL_FLOOR of the channel's spread)
    w_eff = np.empty(n)
    for ch, sl in model.channel_slices.items():
        scale = float(np.std(model.measured[sl]))
        sd = max(rms[ch] * math.sqrt(n / max(n - p, 1)), NUMERICAL_FLOOR * scale)
        w_eff[sl] = 1.0 / sd
    jw = here.dy_dx * w_eff[:, None]  # output derivatives at the estimate, noise units
    js, jc = jw[:, cols], jw[:, rest]
    rw = model.residuals(x_hat)
    # the same noise level for the profile's chi-square (weighted units of the fit)
    s2_profile = float(np.max((model.weights / w_eff) ** 2))
    fim_inv = np.linalg.pinv(js.T @ js)
    cov_noise = fim_inv * inflation
    gain = fim_inv @ (js.T @ jc)  # d x_hat / d x_fixed
    p_c = np.diag(here.prior_dx[rest] ** 2)
    cov = cov_noise + gain @ p_c @ gain.T
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    se_noise = np.sqrt(np.clip(np.diag(cov_noise), 0.0, None))
    corr = cov / np.outer(se, se) if np.all(se > 0) else np.eye(p)
    lo, hi = model.bounds()
    estimates = []
    for j, prm in enumerate(model.params):
        a, b = _interval(prm, float(x_hat[j]), float(se_noise[j]), lo[j], hi[j])
        c, d = _interval(prm, float(x_hat[j]), float(se[j]), lo[j], hi[j])
        at_bound = bool(min(x_hat[j] - lo[j], hi[j] - x_hat[j]) < 1e-6 * (hi[j] - lo[j]))
        estimates.append(Estimate(prm.name, prm.from_x(float(x_hat[j])), prm.prior, a, b,
                                  float(se_noise[j]), c, d, float(se[j]), prm.unit,
                                  prm.transform, at_bound=at_bound))

    # 6: profile likelihood of the leading model parameters (noise only: the others refit)
    leading = [r_.name for r_ in sorted(idn.ranked, key=lambda q: q.rank)
               if r_.name in model.names and r_.name not in (OFFSET, *FORCED[1:])]
    for name in leading[:max(profile, 0)]:
        say(f"profile likelihood: {name}")
        j = model.names.index(name)
        est = estimates[j]
        est.profile_curve, est.profile, calls = _profile(model, x_hat, j, se_noise[j],
                                                          s2_profile * inflation)
        sims += calls
    vals = model.values(x_hat)
    # the fitted infant is the prior (not the fit base) with the estimates
    fitted = params_from_mapping({k: v for k, v in vals.items() if k != OFFSET}, prior)
    predicted = model.predict_all(x_hat)
    return FitResult(
        data=data, estimates=estimates, identifiability=idn, params=fitted, prior=prior,
        offset_s=float(vals[OFFSET]), correlation=corr, cov_x=cov, sigma=sigma, rms=rms,
        rho=rho, inflation=inflation, predicted=predicted, n_samples=n, simulations=sims,
        wall_s=time.perf_counter() - start, cost_prior=cost_prior,
        cost=float(0.5 * np.sum(rw ** 2)),
        subset_at_estimate=here.idn.selected, cov_noise_x=cov_noise,
        prior_name=prior_name, prior_costs=prior_costs,
        fixed_names=[names_all[i] for i in rest], fixed_x=here.x[rest],
        fixed_dx=here.prior_dx[rest], fixed_gain=gain, fitted_params=list(model.params),
        fixed_params=[here.params[i] for i in rest], x_hat=x_hat,
        optimizer={"status": int(sol2.status), "message": str(sol2.message),
                   "nfev": int(sol.nfev + (sol2.nfev if sol2 is not sol else 0))})


@dataclass
class _Here:
    idn: ident.Identifiability
    calls: int
    names: list[str]
    dy_dx: np.ndarray
    prior_dx: np.ndarray
    x: np.ndarray
    params: list[FitParameter]


def _interval(prm: FitParameter, x: float, se: float, lo: float, hi: float
              ) -> tuple[float, float]:
    xl, xu = max(x - Z95 * se, lo), min(x + Z95 * se, hi)
    a, b = sorted((prm.from_x(xl), prm.from_x(xu)))
    return a, b


def _identify(data: Prepared, base: PatientParams, point: dict[str, Any],
              sigma: dict[str, float], candidates: tuple[str, ...], period: float,
              gamma_max: float) -> _Here:
    """Sensitivities of every candidate at ``point`` and the selected subset."""

    flat = to_flat_dict(base)
    here = params_from_mapping({n: point[n] for n in candidates}, base)
    flat_here = to_flat_dict(here)
    params = [fit_parameter(n, flat) for n in FORCED] + \
        [fit_parameter(n, flat) for n in candidates if n not in FORCED] + \
        [offset_parameter(float(point[OFFSET]), period)]
    model = FitModel(data, here, params, sigma)
    x = np.array([p.to_x(float(flat_here[p.name] if p.name in flat_here else point[p.name]))
                  for p in params])
    dy = model.output_jacobian(x)
    scales = np.concatenate([np.full(int(m.sum()), float(np.nanstd(v[m])))
                             for v, m in _channels(data)])
    r_nat = model.residuals(x) / model.weights
    idn = ident.select(model.names, dy, model.weights, scales,
                       np.array([p.prior_dx for p in params]), forced=[*FORCED, OFFSET],
                       inflation=_inflation(model, r_nat), gamma_max=gamma_max)
    return _Here(idn, model.calls, model.names, dy, np.array([p.prior_dx for p in params]), x,
                 params)


def _channels(data: Prepared) -> list[tuple[np.ndarray, np.ndarray]]:
    out = [(data.flow_ml_s, data.flow_ok)]
    if data.p_es_cmh2o is not None and data.p_es_ok is not None:
        out.append((data.p_es_cmh2o, data.p_es_ok))
    return out


def _inflation(model: FitModel, r_nat: np.ndarray) -> float:
    """Variance factor (1 + rho)/(1 - rho) of the worst channel (AR(1) residuals), >= 1."""
    worst = 1.0
    for sl in model.channel_slices.values():
        rho = min(max(_rho(r_nat[sl]), 0.0), 0.999)
        worst = max(worst, (1.0 + rho) / (1.0 - rho))
    return worst


def _profile(model: FitModel, x_hat: np.ndarray, j: int, se_j: float, s2: float,
             n_points: int = 4) -> tuple[list[tuple[float, float]], tuple[float, float], int]:
    """Profile of coordinate j: (value, delta chi^2) points and the 95% interval."""
    prm = model.params[j]
    lo, hi = model.bounds()
    others = [i for i in range(len(x_hat)) if i != j]
    rss_min = float(np.sum(model.residuals(x_hat) ** 2))
    calls0 = model.calls
    points: list[tuple[float, float]] = [(float(x_hat[j]), 0.0)]
    for direction in (-1.0, 1.0):
        x_prev = x_hat.copy()
        for k in range(1, n_points + 1):
            xj = float(x_hat[j] + direction * k * se_j * 1.0)
            if not lo[j] <= xj <= hi[j]:
                break
            sub = FitModel(model.data, model.base, [model.params[i] for i in others],
                           model.sigma, fixed={prm.name: prm.from_x(xj)})
            sol = _solve(sub, x_prev[others], max_nfev=20)
            model.calls += sub.calls
            rss = float(np.sum(sol.fun ** 2))
            delta = max((rss - rss_min) / s2 * 1.0, 0.0)
            points.append((xj, delta))
            x_prev[others] = sol.x
            if delta > 2.0 * CHI2_95:
                break
    points.sort()
    xs = np.array([p[0] for p in points])
    ds = np.array([p[1] for p in points])
    # weighted residuals are in noise units with sigma = the fit's RMS: delta chi^2 =
    # delta RSS_w / (s2 inflation); s2 ~ 1 after re-weighting
    c = int(np.argmin(ds))
    lower = _crossing(xs[: c + 1][::-1], ds[: c + 1][::-1], lo[j])
    upper = _crossing(xs[c:], ds[c:], hi[j])
    a, b = sorted((prm.from_x(lower), prm.from_x(upper)))
    curve = [(prm.from_x(float(x)), float(d)) for x, d in zip(xs, ds, strict=True)]
    return curve, (a, b), model.calls - calls0


def _crossing(xs: np.ndarray, ds: np.ndarray, bound: float) -> float:
    """Where delta chi^2 first reaches CHI2_95 along xs (linear); the bound if never."""
    for k in range(1, len(xs)):
        if ds[k] >= CHI2_95:
            d0, d1 = ds[k - 1], ds[k]
            w = (CHI2_95 - d0) / (d1 - d0) if d1 > d0 else 1.0
            return float(xs[k - 1] + w * (xs[k] - xs[k - 1]))
    return float(bound)
