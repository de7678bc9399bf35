"""What a CPAP device measures at the prongs, breath by breath (pure numpy).

**Beyond the paper.**  The model gives the infant's airway-opening pressure
P_ao (the set CPAP), the infant's flow V_dot and lung volume V at each sample
(``runner.engine`` samples, or a ``breath_waveform`` message).  A device sees
neither F_rec nor c_F nor V: it sees the pressure at its prongs and the flow at
its generator.  Per sample (``t`` in s):

* prong pressure ``P = P_ao - R_if V_dot`` (the resistive drop of the
  infant's flow through the interface, ``interface_resistance_cmh2o_s_l``;
  not fed back into the model, whose P_ao stays the set CPAP);
* an orifice leak through the interface ``Q_leak = k sign(P) sqrt(|P|)`` with
  ``k`` set by ``leak_l_min_at_5_cmh2o`` (bench studies of neonatal CPAP use
  1-4 L/min), times ``mouth_open_leak_factor`` during seeded mouth-open
  episodes (Poisson, ``mouth_open_per_h``, exponential durations of mean
  ``mouth_open_mean_s``);
* generator flow ``Q = V_dot + Q_leak + offset + noise`` and measured
  pressure ``P_m = P + offset + noise``: white noise per sample
  (``*_noise_*`` SD) plus an offset drift (Ornstein-Uhlenbeck, SD
  ``*_drift_*``, time constant ``drift_tau_s``, updated once per breath).

Per breath (the samples since the previous breath; the breath clock stands for
the device's breath detection) the device derives :data:`DEVICE_FIELDS`:

* ``peep_cmh2o``: mean P_m over the last 0.1 s (end-expiration);
  ``pressure_swing_cmh2o``: max - min of P_m;
* ``leak_l_min``: the mean of Q over the breath (the infant's net flow over
  a breath is ~0), and from it the leak at each sample, shaped by sqrt(P_m)
  (constant below CPAP ~0.25 cmH2O).  Without CPAP part of each breath goes
  through the leak unseen (P swings around 0): the device under-reads V_T
  there, as a real one does;
* ``tidal_volume_ml``: max - min of the integral of the leak-compensated flow
  (mean-free over the breath, so offset drift cancels);
* ``rate_br_min`` (from the breath's sample count), ``minute_ventilation_ml_min``;
* ``imposed_wob_mj``: the integral of (PEEP - P_m) x compensated flow over
  inspiration, and ``imposed_wob_j_per_l`` per litre of V_T;
* ``eit_eelv_rel_ml`` (with ``eit``): end-expiratory volume relative to the
  first breath, as EIT gives it: a seeded gain error, noise and a drift
  (random walk); NaN without EIT;
* ``cpap_set_cmh2o``: the device's own setting.

Randomness: three independent streams seeded from ``(seed, k)`` (noise,
leak episodes, EIT), drawn in breath order only, so a run in process and the
same run over DDS see the same values to the bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from preterm_lung_sim.interface.contract import ParamSpec
from preterm_lung_sim.model.params import ParameterError

#: The device observation of one breath (DeviceBreath.msg fields after the header).
DEVICE_FIELDS = (
    "breath_index", "start_time_s", "duration_s", "rate_br_min", "cpap_set_cmh2o",
    "peep_cmh2o", "pressure_swing_cmh2o", "leak_l_min", "tidal_volume_ml",
    "minute_ventilation_ml_min", "imposed_wob_mj", "imposed_wob_j_per_l", "eit_eelv_rel_ml",
)
ML_S_PER_L_MIN = 1000.0 / 60.0
MJ_PER_CMH2O_ML = 0.0980665  # 1 cmH2O x 1 ml = 98.0665 Pa x 1e-6 m3
END_EXPIRATION_S = 0.1
#: Below this mean sqrt(prong pressure) (CPAP ~0.25 cmH2O) the leak is taken as constant.
MIN_ROOT = 0.5


def _signed_sqrt(p: np.ndarray) -> np.ndarray:
    return np.sign(p) * np.sqrt(np.abs(p))

#: The device's parameters (one range type: the contract's ParamSpec).
SENSOR_PARAMETERS: tuple[ParamSpec, ...] = (
    ParamSpec("leak_l_min_at_5_cmh2o", "double", 2.0,
              "interface leak at 5 cmH2O (orifice: sqrt of the prong pressure), L/min", 0.0, 30.0),
    ParamSpec("mouth_open_per_h", "double", 4.0, "mouth-open episodes per hour (Poisson)",
              0.0, 3600.0),
    ParamSpec("mouth_open_mean_s", "double", 20.0, "mean episode duration, s", 0.1, 3600.0),
    ParamSpec("mouth_open_leak_factor", "double", 3.0, "leak multiplier while the mouth is open",
              1.0, 100.0),
    ParamSpec("interface_resistance_cmh2o_s_l", "double", 15.0,
              "pressure drop at the prongs per infant flow, cmH2O s/L", 0.0, 1000.0),
    ParamSpec("flow_noise_l_min", "double", 0.1, "flow sensor white noise SD per sample, L/min",
              0.0, 10.0),
    ParamSpec("flow_drift_l_min", "double", 0.2, "flow offset drift SD, L/min", 0.0, 10.0),
    ParamSpec("pressure_noise_cmh2o", "double", 0.05, "pressure white noise SD, cmH2O",
              0.0, 5.0),
    ParamSpec("pressure_drift_cmh2o", "double", 0.1, "pressure offset drift SD, cmH2O",
              0.0, 5.0),
    ParamSpec("drift_tau_s", "double", 600.0, "offset drift time constant, s", 1.0, 1e6),
    ParamSpec("eit", "bool", True, "provide the relative end-expiratory volume (EIT) channel"),
    ParamSpec("eit_noise_ml", "double", 0.3, "EIT white noise SD per breath, ml", 0.0, 100.0),
    ParamSpec("eit_drift_ml_per_sqrt_h", "double", 2.0, "EIT random-walk drift, ml per sqrt(h)",
              0.0, 100.0),
    ParamSpec("eit_gain_sd", "double", 0.2, "EIT relative gain error SD (seeded per infant)",
              0.0, 0.9),
)
SENSOR_PARAM_BY_NAME = {p.name: p for p in SENSOR_PARAMETERS}


@dataclass(frozen=True)
class SensorConfig:
    """Validated device parameters (:data:`SENSOR_PARAMETERS`)."""

    values: tuple[tuple[str, Any], ...]

    @staticmethod
    def make(overrides: dict[str, Any] | None = None) -> SensorConfig:
        """Defaults with ``overrides`` (ParameterError, one line, for a bad name or value)."""

        given = dict(overrides or {})
        unknown = sorted(set(given) - set(SENSOR_PARAM_BY_NAME))
        if unknown:
            raise ParameterError(f"unknown sensor parameter '{unknown[0]}' (allowed: "
                                 f"{', '.join(SENSOR_PARAM_BY_NAME)})")
        return SensorConfig(tuple((p.name, p.check(given.get(p.name, p.default)))
                                  for p in SENSOR_PARAMETERS))

    @staticmethod
    def ideal() -> SensorConfig:
        """No leak, no noise, no drift, no interface drop (tests: recovery of the truth)."""
        zero = {p.name: 0.0 for p in SENSOR_PARAMETERS if p.type == "double" and p.low == 0.0}
        return SensorConfig.make({**zero, "eit_gain_sd": 0.0})

    def __getitem__(self, name: str) -> Any:
        return dict(self.values)[name]

    def as_dict(self) -> dict[str, Any]:
        return dict(self.values)


class Device:
    """One infant's CPAP device: samples in, one observation per breath out."""

    def __init__(self, config: SensorConfig | None = None, seed: int = 0,
                 sample_rate_hz: float = 100.0) -> None:
        self.cfg = (config or SensorConfig.make()).as_dict()
        self.seed = int(seed)
        self.dt = 1.0 / sample_rate_hz
        self.rng_noise = np.random.default_rng([self.seed, 1])
        self.rng_leak = np.random.default_rng([self.seed, 2])
        self.rng_eit = np.random.default_rng([self.seed, 3])
        self.k_ml_s = self.cfg["leak_l_min_at_5_cmh2o"] * ML_S_PER_L_MIN / math.sqrt(5.0)
        self.flow_offset = self.rng_noise.standard_normal() * self.cfg["flow_drift_l_min"] \
            * ML_S_PER_L_MIN
        self.p_offset = self.rng_noise.standard_normal() * self.cfg["pressure_drift_cmh2o"]
        self.eit_gain = 1.0 + self.cfg["eit_gain_sd"] * float(self.rng_eit.standard_normal())
        self.eit_drift = 0.0
        self.eit_ref: float | None = None
        self.episodes: list[tuple[float, float]] = []
        self._episodes_until = 0.0
        self.breaths = 0
        self.last_t: float | None = None
        self.truth: dict[str, float] = {}  # ground truth of the last breath (scoring only)

    # ---------------------------------------------------------------- leak
    def _extend_episodes(self, t_end: float) -> None:
        rate = self.cfg["mouth_open_per_h"] / 3600.0
        if rate <= 0.0:
            self._episodes_until = math.inf
            return
        while self._episodes_until <= t_end:
            start = self._episodes_until + float(self.rng_leak.exponential(1.0 / rate))
            length = float(self.rng_leak.exponential(self.cfg["mouth_open_mean_s"]))
            self.episodes.append((start, start + length))
            self._episodes_until = start + length

    def mouth_open(self, t: np.ndarray) -> np.ndarray:
        """Mouth-open indicator at the times ``t`` (seeded episodes)."""
        if len(t) == 0:
            return np.zeros(0, dtype=bool)
        self._extend_episodes(float(t[-1]))
        out = np.zeros(len(t), dtype=bool)
        lo, hi = float(t[0]), float(t[-1])
        keep = []
        for a, b in self.episodes:
            if b >= lo:
                keep.append((a, b))
                if a <= hi:
                    out |= (t >= a) & (t < b)
        self.episodes = keep  # episodes that ended before this breath are done
        return out

    # ------------------------------------------------------------- measure
    def measure(self, t: np.ndarray, p_ao: np.ndarray, flow_ml_s: np.ndarray,
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Measured prong pressure (cmH2O), generator flow (ml/s), true leak (ml/s)."""
        c = self.cfg
        p = p_ao - c["interface_resistance_cmh2o_s_l"] * flow_ml_s * 1e-3
        k = np.where(self.mouth_open(t), self.k_ml_s * c["mouth_open_leak_factor"], self.k_ml_s)
        leak = k * _signed_sqrt(p)
        noise = self.rng_noise.standard_normal((2, len(t)))
        q = flow_ml_s + leak + self.flow_offset + noise[0] * c["flow_noise_l_min"] * ML_S_PER_L_MIN
        pm = p + self.p_offset + noise[1] * c["pressure_noise_cmh2o"]
        return pm, q, leak

    def _drift(self, duration_s: float) -> None:
        """Ornstein-Uhlenbeck step of both offsets over one breath."""
        c = self.cfg
        a = math.exp(-duration_s / c["drift_tau_s"])
        s = math.sqrt(max(1.0 - a * a, 0.0))
        z = self.rng_noise.standard_normal(2)
        self.flow_offset = a * self.flow_offset + s * float(z[0]) * c["flow_drift_l_min"] \
            * ML_S_PER_L_MIN
        self.p_offset = a * self.p_offset + s * float(z[1]) * c["pressure_drift_cmh2o"]

    def observe(self, t: np.ndarray, p_ao: np.ndarray, flow_ml_s: np.ndarray,
                volume_ml: np.ndarray, breath_index: int, cpap_set_cmh2o: float,
                ) -> dict[str, float]:
        """The device observation of one breath from its samples (:data:`DEVICE_FIELDS`)."""
        t = np.asarray(t, dtype=float)
        n = len(t)
        nan = math.nan
        start = self.last_t if self.last_t is not None else 0.0
        duration = float(t[-1]) - start if n else 0.0
        obs: dict[str, float] = {
            "breath_index": int(breath_index), "start_time_s": start, "duration_s": duration,
            "rate_br_min": 60.0 / duration if duration > 0 else nan,
            "cpap_set_cmh2o": float(cpap_set_cmh2o), "peep_cmh2o": nan,
            "pressure_swing_cmh2o": nan, "leak_l_min": nan, "tidal_volume_ml": nan,
            "minute_ventilation_ml_min": nan, "imposed_wob_mj": nan, "imposed_wob_j_per_l": nan,
            "eit_eelv_rel_ml": nan,
        }
        self.breaths += 1
        if n == 0:
            return obs
        self.last_t = float(t[-1])
        pm, q, leak = self.measure(t, np.asarray(p_ao, float), np.asarray(flow_ml_s, float))
        tail = max(1, int(round(END_EXPIRATION_S / self.dt)))
        peep = float(np.mean(pm[-tail:]))
        mean_q = float(np.mean(q))
        root = _signed_sqrt(pm)
        mean_root = float(np.mean(root))
        shape = root / mean_root if mean_root > MIN_ROOT else np.ones(n)
        qc = q - mean_q * shape
        vol = np.cumsum(qc) * self.dt
        vt = float(np.max(vol) - np.min(vol)) if n > 1 else 0.0
        insp = qc > 0.0
        wob = float(np.sum((peep - pm[insp]) * qc[insp]) * self.dt) * MJ_PER_CMH2O_ML
        rate = obs["rate_br_min"]
        obs.update(peep_cmh2o=peep, pressure_swing_cmh2o=float(np.max(pm) - np.min(pm)),
                   leak_l_min=mean_q / ML_S_PER_L_MIN, tidal_volume_ml=vt,
                   minute_ventilation_ml_min=vt * rate, imposed_wob_mj=wob,
                   imposed_wob_j_per_l=wob / vt if vt > 1e-9 else nan)
        eelv = float(np.asarray(volume_ml, float)[-1])
        if self.cfg["eit"]:
            if self.eit_ref is None:
                self.eit_ref = eelv
            z = self.rng_eit.standard_normal(2)
            self.eit_drift += float(z[0]) * self.cfg["eit_drift_ml_per_sqrt_h"] \
                * math.sqrt(duration / 3600.0)
            obs["eit_eelv_rel_ml"] = (self.eit_gain * (eelv - self.eit_ref) + self.eit_drift
                                      + float(z[1]) * self.cfg["eit_noise_ml"])
        self.truth = {"leak_l_min": float(np.mean(leak)) / ML_S_PER_L_MIN,
                      "mouth_open_fraction": float(np.mean(self.mouth_open(t))),
                      "volume_excursion_ml": float(np.ptp(np.asarray(volume_ml, float))),
                      "eelv_ml": eelv}
        self._drift(duration)
        return obs
