"""Per-parameter distributions of a virtual cohort, in the parameter's own units.

Every distribution is bounded (``low``, ``high``): the samplers draw points in
the unit hypercube and :meth:`Distribution.ppf` maps each coordinate through
the inverse CDF of the (truncated) distribution. The same unit design
therefore serves Sobol/LHS sampling and the Saltelli design for Sobol indices
(whose indices are defined with respect to these input distributions).

Kinds (cohort file ``type:``):

* ``uniform``: ``low``, ``high``;
* ``normal``: ``mean``, ``sd``, truncated to [low, high];
* ``lognormal``: ``median`` (the parameter's units), ``sigma`` (sd of the
  natural log, dimensionless), truncated to [low, high] (low >= 0);
* ``triangular``: ``low``, ``mode``, ``high``.

``relative: true`` makes every number a multiplier of the arm's base value of
that parameter (``{type: uniform, low: 0.9, high: 1.1, relative: true}`` is
+-10% around the preset/Table 5 value of each arm), so one file stays centred
on the model's defaults when they change, and arms with different base values
(high and low C_w) each vary around their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import stats

from preterm_lung_sim.model.params import ParameterError

#: Keys each kind takes (besides ``type``), in the order shown in messages.
KINDS: dict[str, tuple[str, ...]] = {
    "uniform": ("low", "high"),
    "normal": ("mean", "sd", "low", "high"),
    "lognormal": ("median", "sigma", "low", "high"),
    "triangular": ("low", "mode", "high"),
}


@dataclass(frozen=True)
class Distribution:
    """One parameter's bounded distribution (see the module docstring)."""

    kind: str
    low: float
    high: float
    mean: float = math.nan
    sd: float = math.nan
    median: float = math.nan
    sigma: float = math.nan
    mode: float = math.nan
    relative: bool = False

    def ppf(self, u: np.ndarray) -> np.ndarray:
        """Inverse CDF: unit-interval coordinates -> values in [low, high]."""
        u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
        lo, hi = self.low, self.high
        if self.kind == "uniform":
            out = lo + u * (hi - lo)
        elif self.kind == "normal":
            a, b = (lo - self.mean) / self.sd, (hi - self.mean) / self.sd
            out = stats.truncnorm.ppf(u, a, b, loc=self.mean, scale=self.sd)
        elif self.kind == "lognormal":
            mu = math.log(self.median)
            a = -math.inf if lo == 0.0 else (math.log(lo) - mu) / self.sigma
            b = (math.log(hi) - mu) / self.sigma
            out = np.exp(stats.truncnorm.ppf(u, a, b, loc=mu, scale=self.sigma))
        elif self.kind == "triangular":
            c = (self.mode - lo) / (hi - lo)
            out = stats.triang.ppf(u, c, loc=lo, scale=hi - lo)
        else:  # pragma: no cover - excluded by from_mapping
            raise ParameterError(f"unknown distribution '{self.kind}'")
        # Rounding in the inverse CDFs can step a hair outside the bounds.
        return np.clip(out, lo, hi)

    def describe(self) -> str:
        """Short text for reports, e.g. ``triangular(0.36, 0.48, 0.6)``."""
        args = [getattr(self, k) for k in KINDS[self.kind]]
        text = f"{self.kind}({', '.join(f'{a:g}' for a in args)})"
        return f"{text} x base value" if self.relative else text

    def as_dict(self) -> dict[str, Any]:
        return {"type": self.kind, **{k: getattr(self, k) for k in KINDS[self.kind]},
                "relative": self.relative}

    @classmethod
    def from_mapping(cls, where: str, spec: Any) -> Distribution:
        """Validate a cohort-file entry; errors are one line naming ``where``."""
        if not isinstance(spec, dict):
            raise ParameterError(f"{where}: expected a mapping with 'type' and its bounds, "
                                 f"got {spec!r}")
        kind = spec.get("type")
        if kind not in KINDS:
            raise ParameterError(f"{where}.type = {kind!r}: must be one of "
                                 f"{', '.join(KINDS)}")
        needed = KINDS[kind]
        unknown = sorted(set(spec) - {"type", "relative", *needed})
        if unknown:
            raise ParameterError(f"{where}: unknown key '{unknown[0]}' for a {kind} "
                                 f"distribution (takes {', '.join(needed)})")
        values: dict[str, float] = {}
        for key in needed:
            if key not in spec:
                raise ParameterError(f"{where}: a {kind} distribution needs '{key}' "
                                     f"(takes {', '.join(needed)})")
            value = spec[key]
            if (isinstance(value, bool) or not isinstance(value, (int, float))
                    or not math.isfinite(value)):
                raise ParameterError(f"{where}.{key} = {value!r}: must be a finite number")
            values[key] = float(value)
        relative = spec.get("relative", False)
        if not isinstance(relative, bool):
            raise ParameterError(f"{where}.relative = {relative!r}: must be true or false")
        lo, hi = values["low"], values["high"]
        if not lo < hi:
            raise ParameterError(f"{where}: low = {lo:g} must be below high = {hi:g}")
        if kind == "normal":
            if values["sd"] <= 0:
                raise ParameterError(f"{where}.sd = {values['sd']:g}: must be > 0")
            if not lo <= values["mean"] <= hi:
                raise ParameterError(f"{where}.mean = {values['mean']:g}: must lie in "
                                     f"[low, high] = [{lo:g}, {hi:g}]")
        elif kind == "lognormal":
            if lo < 0:
                raise ParameterError(f"{where}.low = {lo:g}: a lognormal needs low >= 0")
            if values["sigma"] <= 0:
                raise ParameterError(f"{where}.sigma = {values['sigma']:g}: must be > 0")
            if not (values["median"] > 0 and lo <= values["median"] <= hi):
                raise ParameterError(f"{where}.median = {values['median']:g}: must be > 0 "
                                     f"and lie in [low, high] = [{lo:g}, {hi:g}]")
        elif kind == "triangular":
            if not lo <= values["mode"] <= hi:
                raise ParameterError(f"{where}.mode = {values['mode']:g}: must lie in "
                                     f"[low, high] = [{lo:g}, {hi:g}]")
        return cls(kind=kind, relative=relative, **values)
