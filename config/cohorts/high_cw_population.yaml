# Trial population: the high-C_w infant of Table 3 (Table 5 s3, no CPAP of its own)
# with chest-wall, recruitment and effort variability. A population for
# `preterm-lung trial --cohort`: one base arm (the infant), the trial's arms are the
# controllers; the model's CPAP trigger is switched off (the controller decides).
#
#   preterm-lung trial --cohort config/cohorts/high_cw_population.yaml \
#       --policy my_pkg.my_module:MyController --references none,threshold --out trials/pop
/**:
  ros__parameters:
    cohort:
      patients: 200          # sampled infants (every one runs in every arm)
      seed: 20270116
      sampler: sobol
      max_hours: 4.0         # horizon: no failure by then = censored
    arms:
      infant:
        scenario: s3         # high C_w, constant rate
        variant: constant
    distributions:
      chest_wall.d_w_cmh2o: {type: lognormal, median: 0.48, sigma: 0.25, low: 0.3, high: 0.8}
      breathing.a_mus_cmh2o: {type: normal, mean: 1.85, sd: 0.15, low: 1.5, high: 2.2}
      lung.c_f_cmh2o: {type: triangular, low: 0.5, mode: 1.0, high: 2.0, relative: true}
      lung.d_f_cmh2o: {type: normal, mean: 1.0, sd: 0.1, low: 0.75, high: 1.25, relative: true}
