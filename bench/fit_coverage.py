"""Synthetic truth for ``preterm-lung fit``: blind fits of infants from the high-C_w cohort.

Run: ``.venv/bin/python bench/fit_coverage.py [--infants 50] [--noise 0.5] [--pes]``.
Infants are drawn from ``config/cohorts/high_cw_variability.yaml`` (its Sobol
design: d_w, A_mus, c_F, d_F), each breathes 62 s through the project's
engine at 100 Hz, white Gaussian noise (``--noise`` ml/s on flow; with
``--pes`` also P_es = P_pl with ``--pes-noise`` cmH2O) is added, and the
recording is fitted blind (``--prior auto``: the fit does not know the
infant). Reported: coverage of the 95% Jacobian intervals and of the wider
"with prior" intervals over (infant, fitted model parameter) pairs, per
parameter, how often each subset was selected, and the wall time per fit.
The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def synthetic(truth, noise: float, pes_noise: float | None, seed: int):  # type: ignore[no-untyped-def]
    from preterm_lung_sim.fitting.data import Channel, Recording
    from preterm_lung_sim.interface.scenario import Scenario
    from preterm_lung_sim.model.patient import SAMPLE_COLUMNS
    from preterm_lung_sim.runner.engine import Engine, SampleCollector, sampled

    col = {n: i for i, n in enumerate(SAMPLE_COLUMNS)}
    s = SampleCollector()
    Engine(Scenario("truth", truth, horizon_s=62.0), [s], sampled(100.0, chunk_s=62.0)).run()
    x = s.samples
    rng = np.random.default_rng(seed)
    t = x[:, 0]
    rec = Recording(f"infant_{seed}",
                    Channel("flow", t, x[:, col["flow_ml_s"]] + rng.normal(0, noise, len(t))),
                    Channel("p_ao", t, x[:, col["p_ao_cmh2o"]]))
    if pes_noise is not None:
        rec.p_es = Channel("p_es", t, x[:, col["p_pl_cmh2o"]] + rng.normal(0, pes_noise, len(t)))
    return rec


def run(infants: int, noise: float, pes_noise: float | None, out=sys.stdout):  # type: ignore[no-untyped-def]
    from preterm_lung_sim.cohort.sampling import design
    from preterm_lung_sim.cohort.spec import load_cohort
    from preterm_lung_sim.fitting.data import prepare
    from preterm_lung_sim.fitting.fit import fit_recording
    from preterm_lung_sim.interface.scenario import load_scenario
    from preterm_lung_sim.model.params import params_from_mapping, to_flat_dict

    spec = load_cohort(REPO / "config" / "cohorts" / "high_cw_variability.yaml")
    values = spec.arm_values(0, design(spec))
    presets = ("high_cw", "high_cw_braking", "low_cw", "low_cw_braking")
    priors = {name: load_scenario(name).params for name in presets}
    base = priors["high_cw"]
    pairs = hits = hits_total = 0
    per: dict[str, list[int]] = {}
    subsets: Counter[tuple[str, ...]] = Counter()
    chosen_priors: Counter[str] = Counter()
    walls, cpus, rms = [], [], []
    for k in range(infants):
        truth = params_from_mapping(dict(zip(spec.parameter_names, values[k], strict=True)),
                                    base)
        rec = synthetic(truth, noise, pes_noise, k)
        w0, c0 = time.perf_counter(), time.process_time()
        res = fit_recording(prepare(rec), priors, profile=0)
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
        rms.append(res.rms["flow"])
        tf = to_flat_dict(truth)
        subsets[tuple(sorted(e.name for e in res.model_estimates))] += 1
        chosen_priors[res.prior_name] += 1
        misses = []
        for e in res.model_estimates:
            ok = e.covers(tf[e.name])
            ok_total = e.lower_total <= tf[e.name] <= e.upper_total
            pairs += 1
            hits += ok
            hits_total += ok_total
            per.setdefault(e.name, [0, 0])
            per[e.name][0] += ok
            per[e.name][1] += 1
            if not ok:
                misses.append(f"{e.name}={e.value:.4g} [{e.lower:.4g}, {e.upper:.4g}] "
                              f"truth {tf[e.name]:.4g}")
        print(f"infant {k:2d}: prior {res.prior_name}, {len(res.model_estimates)} fitted, "
              f"RMS {res.rms['flow']:.3f}, {walls[-1]:.1f} s"
              + (f"; outside: {'; '.join(misses)}" if misses else ""), file=out, flush=True)
    top = subsets.most_common(1)[0]
    return {
        "infants": infants, "noise_flow_ml_s": noise, "noise_pes_cmh2o": pes_noise,
        "pairs": pairs, "coverage_jacobian": hits / pairs, "coverage_with_prior":
        hits_total / pairs,
        "coverage_by_parameter": {n: v[0] / v[1] for n, v in per.items()},
        "most_common_subset": list(top[0]), "most_common_subset_share": top[1] / infants,
        "distinct_subsets": len(subsets), "priors_chosen": dict(chosen_priors),
        "residual_rms_median": float(np.median(rms)),
        "wall_s_median": float(np.median(walls)), "cpu_s_median": float(np.median(cpus)),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--infants", type=int, default=50)
    ap.add_argument("--noise", type=float, default=0.5, help="flow noise SD (ml/s)")
    ap.add_argument("--pes", action="store_true", help="also fit P_es")
    ap.add_argument("--pes-noise", type=float, default=0.05, help="P_es noise SD (cmH2O)")
    args = ap.parse_args()
    result = run(args.infants, args.noise, args.pes_noise if args.pes else None)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
