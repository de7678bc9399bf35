# Sensitivity analysis: first- and total-order Sobol indices of the time to
# failure of the high-C_w infant (Table 5 s3) over four parameters, each
# varied +-10% (uniform) around its Table 2/3 value. Saltelli design (SALib):
# N (D + 2) = 128 x 6 = 768 patients.
#
#   preterm-lung cohort config/cohorts/high_cw_sobol.yaml --out cohorts/high_cw_sobol
/**:
  ros__parameters:
    cohort:
      patients: 768          # rounded down to a multiple of D + 2 = 6 (N = 128)
      seed: 7
      sampler: saltelli
      max_hours: 4.0
    arms:
      s3:
        scenario: s3
    distributions:             # each +-10% around the arm's value (relative: true)
      chest_wall.d_w_cmh2o: {type: uniform, low: 0.9, high: 1.1, relative: true}
      breathing.a_mus_cmh2o: {type: uniform, low: 0.9, high: 1.1, relative: true}
      lung.d_f_cmh2o: {type: uniform, low: 0.9, high: 1.1, relative: true}
      viscoelastic.r_ve_cmh2o_s_l: {type: uniform, low: 0.9, high: 1.1, relative: true}
