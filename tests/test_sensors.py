"""The device observation model (sensors/): leak, noise, V_T recovery (no ROS, no engine
except one short closed-loop run)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from preterm_lung_sim.model.params import ParameterError
from preterm_lung_sim.sensors import DEVICE_FIELDS, Device, SensorConfig
from preterm_lung_sim.sensors.device import ML_S_PER_L_MIN

DT = 0.01


def breath(i: int, vt_ml: float = 6.0, period_s: float = 1.0, p_ao: float = 5.0,
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Breath i of a sinusoidal breather: samples (t, P_ao, flow, V) on (i T, (i + 1) T]."""
    n = round(period_s / DT)
    t = i * period_s + DT * np.arange(1, n + 1)
    phase = 2 * np.pi * (t - i * period_s) / period_s
    flow = vt_ml * np.pi / period_s * np.sin(phase)  # ml/s; integral over half a period = V_T
    volume = 20.0 + vt_ml / 2 * (1 - np.cos(phase))
    return t, np.full(n, p_ao), flow, volume


def run(device: Device, breaths: int, **kw: float) -> list[dict[str, float]]:
    return [device.observe(*breath(i, **kw), breath_index=i, cpap_set_cmh2o=kw.get("p_ao", 5.0))
            for i in range(breaths)]


def test_fields_and_ideal_recovery() -> None:
    obs = run(Device(SensorConfig.ideal(), seed=1), 5)
    assert list(obs[0]) == list(DEVICE_FIELDS)
    for o in obs:
        assert o["tidal_volume_ml"] == pytest.approx(6.0, rel=2e-3)  # rectangle rule at 100 Hz
        assert o["peep_cmh2o"] == pytest.approx(5.0) and o["pressure_swing_cmh2o"] == 0.0
        assert o["leak_l_min"] == pytest.approx(0.0, abs=1e-9)
        assert o["rate_br_min"] == pytest.approx(60.0)
        assert o["minute_ventilation_ml_min"] == pytest.approx(60.0 * o["tidal_volume_ml"])
        assert o["eit_eelv_rel_ml"] == pytest.approx(0.0, abs=1e-9)
    assert obs[0]["start_time_s"] == 0.0 and obs[1]["start_time_s"] == pytest.approx(1.0)


def test_orifice_leak_and_mouth_open() -> None:
    closed = SensorConfig.make({"mouth_open_per_h": 0.0, "flow_noise_l_min": 0.0,
                                "flow_drift_l_min": 0.0, "pressure_noise_cmh2o": 0.0,
                                "pressure_drift_cmh2o": 0.0, "interface_resistance_cmh2o_s_l": 0.0})
    o = run(Device(closed), 3, p_ao=5.0)[-1]
    assert o["leak_l_min"] == pytest.approx(2.0, rel=1e-9)  # the stated leak at 5 cmH2O
    o8 = run(Device(closed), 3, p_ao=8.0)[-1]
    assert o8["leak_l_min"] == pytest.approx(2.0 * math.sqrt(8.0 / 5.0), rel=1e-9)  # orifice
    assert o["tidal_volume_ml"] == pytest.approx(6.0, rel=2e-3)  # leak compensated exactly
    # mouth-open episodes: the time fraction open ~ rate x mean / (1 + rate x mean)
    dev = Device(SensorConfig.make({"mouth_open_per_h": 60.0, "mouth_open_mean_s": 20.0}), seed=4)
    t = np.arange(0.0, 20 * 3600.0, 1.0)
    frac = float(np.mean(np.concatenate([dev.mouth_open(t[i:i + 3600])
                                         for i in range(0, len(t), 3600)])))
    expected = (60 / 3600 * 20) / (1 + 60 / 3600 * 20)
    assert frac == pytest.approx(expected, rel=0.25)


def test_noise_is_seeded_and_reproducible() -> None:
    a = run(Device(seed=7), 50)
    b = run(Device(seed=7), 50)
    c = run(Device(seed=8), 50)
    assert a == b
    assert [o["tidal_volume_ml"] for o in a] != [o["tidal_volume_ml"] for o in c]


def test_vt_recovery_with_default_leak_noise_and_drift() -> None:
    """Stated tolerance at CPAP 5 cmH2O, default device: median V_T within 3% of the truth,
    90% of breaths within 10% (leak 2 L/min, mouth-open episodes, noise, drift)."""
    obs = run(Device(seed=11), 600)
    vt = np.array([o["tidal_volume_ml"] for o in obs])
    err = vt / 6.0 - 1.0
    assert abs(float(np.median(err))) < 0.03
    assert float(np.mean(np.abs(err) < 0.10)) >= 0.9
    leak = np.array([o["leak_l_min"] for o in obs])
    assert 1.0 <= float(np.median(leak)) <= 4.0  # bench-study range
    # without any leak compensation the reading would be off by the leak volume
    assert float(np.median(leak)) * ML_S_PER_L_MIN * 0.5 > 0.05 * 6.0


def test_bad_sensor_parameter_is_one_line() -> None:
    with pytest.raises(ParameterError, match=r"^parameter 'flow_noise_l_min' = -1 is outside "
                                             r"the allowed range \[0, 10\]$"):
        SensorConfig.make({"flow_noise_l_min": -1})
    with pytest.raises(ParameterError, match="unknown sensor parameter 'nope'"):
        SensorConfig.make({"nope": 1})


def test_device_vt_against_the_model_in_the_loop() -> None:
    """Closed loop (engine samples at 100 Hz): ideal device = the model's volume excursion
    (about 5-8% above the alveolar V_T of the breath fields); default device within 5% of ideal."""
    from preterm_lung_sim.control import make_policy
    from preterm_lung_sim.control.loop import run_policy
    from preterm_lung_sim.interface.scenario import load_scenario

    scen = load_scenario("s3")
    ideal = run_policy(make_policy("fixed"), scen, "device", sensor=SensorConfig.ideal(),
                       horizon_s=120.0, keep_observations=True)
    noisy = run_policy(make_policy("fixed"), scen, "device", seed=5, horizon_s=120.0,
                       keep_observations=True)
    vi = np.array([o["tidal_volume_ml"] for o in ideal.observations])[2:]
    vn = np.array([o["tidal_volume_ml"] for o in noisy.observations])[2:]
    alveolar = ideal.breaths[2:, 5]
    assert np.all((vi / alveolar > 1.03) & (vi / alveolar < 1.10))
    assert abs(float(np.median(vn / vi)) - 1.0) < 0.05
