# Virtual cohort: the same variability around the low-C_w infant of Table 3,
# without CPAP (Table 5 s1) and with CPAP 5 cmH2O once F_rec,EI < 0.95 (the
# s13 rule applied to low C_w: preset low_cw plus the intervention override).
#
#   preterm-lung cohort config/cohorts/low_cw_variability.yaml --out cohorts/low_cw
/**:
  ros__parameters:
    cohort:
      patients: 256
      seed: 20261216
      sampler: lhs           # Latin hypercube
      max_hours: 12.0
    arms:
      no_cpap:
        scenario: s1         # low C_w, no CPAP
      cpap_095:
        preset: low_cw
        variant: constant
        interventions:
          cpap_trigger_f_rec: 0.95
          cpap_trigger_pressure_cmh2o: 5.0
    distributions:
      chest_wall.d_w_cmh2o: {type: lognormal, median: 2.4, sigma: 0.25, low: 1.5, high: 4.0}
      breathing.a_mus_cmh2o: {type: normal, mean: 2.78, sd: 0.2, low: 2.3, high: 3.3}
      lung.c_f_cmh2o: {type: triangular, low: 0.5, mode: 1.0, high: 2.0, relative: true}
      lung.d_f_cmh2o: {type: normal, mean: 1.0, sd: 0.1, low: 0.75, high: 1.25, relative: true}
