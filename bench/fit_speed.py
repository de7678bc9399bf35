"""Speed of one fit: 60 s of breathing, flow only, the CLI's defaults (profile of 3).

Run: ``.venv/bin/python bench/fit_speed.py``. One core: BLAS/OpenMP threads are
set to 1 before numpy loads, and the CPU time of this process is reported
beside the wall time (the target, < 60 s, is on CPU time of one core).
Baseline, measured in the same run: one simulation of the same 62 s through
the engine at the recording's 100 Hz; the ratios (wall, and CPU, which the load
of other processes moves less) say how many simulations one fit costs. The load
average is printed at the start and at the end. The recording is a noisy
(0.5 ml/s) high-C_w infant from the project's engine, fitted with ``--prior auto``.
The last line is one JSON object.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

TARGET_S = 60.0


def main() -> int:
    from preterm_lung_sim.fitting.data import Channel, Recording, prepare
    from preterm_lung_sim.fitting.fit import fit_recording
    from preterm_lung_sim.interface.scenario import Scenario, load_scenario
    from preterm_lung_sim.model.params import params_from_mapping
    from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
    from preterm_lung_sim.runner.engine import Engine, SampleCollector, sampled

    col = {n: i for i, n in enumerate(SAMPLE_COLUMNS)}
    presets = ("high_cw", "high_cw_braking", "low_cw", "low_cw_braking")
    priors = {n: load_scenario(n).params for n in presets}
    truth = params_from_mapping({"chest_wall.d_w_cmh2o": 0.55, "breathing.a_mus_cmh2o": 1.75,
                                 "lung.d_f_cmh2o": 0.47}, priors["high_cw"])

    def simulate() -> np.ndarray:
        s = SampleCollector()
        Engine(Scenario("truth", truth, horizon_s=62.0), [s], sampled(100.0, 62.0)).run()
        return s.samples

    load_start = os.getloadavg()[0]
    simulate()  # compile / load the numba cache outside the timings
    sims, sims_cpu = [], []
    for _ in range(5):
        w0, c0 = time.perf_counter(), time.process_time()
        x = simulate()
        sims.append(time.perf_counter() - w0)
        sims_cpu.append(time.process_time() - c0)
    sim_s, sim_cpu_s = float(np.median(sims)), float(np.median(sims_cpu))
    rng = np.random.default_rng(0)
    rec = Recording("bench", Channel("flow", x[:, 0], x[:, col["flow_ml_s"]]
                                     + rng.normal(0.0, 0.5, len(x))),
                    Channel("p_ao", x[:, 0], x[:, col["p_ao_cmh2o"]]))
    data = prepare(rec)
    w0, c0 = time.perf_counter(), time.process_time()
    res = fit_recording(data, priors, profile=3)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    print(f"one 62 s simulation at 100 Hz: {sim_s * 1e3:.1f} ms wall, {sim_cpu_s * 1e3:.1f} ms "
          "CPU (median of 5)")
    print(f"one fit of {data.duration_s:.1f} s: {wall:.1f} s wall, {cpu:.1f} s CPU, "
          f"{res.simulations} simulations, {len(res.estimates)} coordinates, prior "
          f"{res.prior_name}, residual RMS {res.rms['flow']:.3f} ml/s")
    print(f"load average: {load_start:.2f} at the start, {os.getloadavg()[0]:.2f} at the end")
    out = {"fit_wall_s": wall, "fit_cpu_s": cpu, "target_s": TARGET_S,
           "within_target": cpu < TARGET_S, "simulation_s": sim_s,
           "ratio_fit_to_simulation": wall / sim_s, "simulation_cpu_s": sim_cpu_s,
           "ratio_fit_to_simulation_cpu": cpu / sim_cpu_s, "simulations": res.simulations,
           "fitted_seconds": data.duration_s, "load_average_start": load_start,
           "load_average": os.getloadavg()[0],
           "script": Path(__file__).name}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
