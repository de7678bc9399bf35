# Virtual cohort: chest-wall, recruitment and effort variability around the
# high-C_w infant of Table 3, without CPAP (Table 5 s3) and with CPAP 5 cmH2O
# started once F_rec at end-inspiration falls below 0.95 (Table 5 s13).
# Every sampled infant runs in both arms (paired design: same sample_index).
#
#   preterm-lung cohort config/cohorts/high_cw_variability.yaml --out cohorts/high_cw
#
# Distributions are in each parameter's own units (or, with relative: true, in
# multiples of each arm's value) and always bounded; the bounds must lie in the
# parameter's allowed range (model/params.py RANGES).
/**:
  ros__parameters:
    cohort:
      patients: 512          # sampled infants per arm (Sobol: a power of two is balanced)
      seed: 20261215
      sampler: sobol         # sobol | lhs | saltelli
      max_hours: 12.0        # horizon: no failure by then = censored
      batch_size: 0          # patients per Dask task; 0 = automatic
    arms:
      no_cpap:
        scenario: s3         # high C_w, no CPAP
        variant: constant
      cpap_095:
        scenario: s13        # high C_w, CPAP once F_rec,EI < 0.95
        variant: constant
    distributions:
      # chest wall: d_w sets the chest-wall compliance (0.48 = high C_w, 2.4 = low C_w)
      chest_wall.d_w_cmh2o: {type: lognormal, median: 0.48, sigma: 0.25, low: 0.3, high: 0.8}
      # breathing effort (Eq 13), cmH2O
      breathing.a_mus_cmh2o: {type: normal, mean: 1.85, sd: 0.15, low: 1.5, high: 2.2}
      # recruitment curve (Eq 12): centre and width of the opening-pressure
      # distribution, as multipliers of the model's value (relative: true), so the
      # cohort stays centred on the defaults if the calibration moves them
      lung.c_f_cmh2o: {type: triangular, low: 0.5, mode: 1.0, high: 2.0, relative: true}
      lung.d_f_cmh2o: {type: normal, mean: 1.0, sd: 0.1, low: 0.75, high: 1.25, relative: true}
