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
    distributions:
      chest_wall.d_w_cmh2o: {type: uniform, low: 0.432, high: 0.528}
      breathing.a_mus_cmh2o: {type: uniform, low: 1.665, high: 2.035}
      lung.d_f_cmh2o: {type: uniform, low: 0.36, high: 0.44}
      viscoelastic.r_ve_cmh2o_s_l: {type: uniform, low: 18.0, high: 22.0}
