# Table 3 column: low C_w, normal R_u.
# ROS 2 parameter file: configures both the patient node and the batch CLI.
# Every other parameter takes the Table 2 / Table 6 default (see docs/model.md).
/**:
  ros__parameters:
    chest_wall:
      d_w_cmh2o: 2.4
    breathing:
      a_mus_cmh2o: 2.78
    upper_airway:
      r_u_m_cmh2o_s_l: 20.0
      k_u_cmh2o_s2_l2: 60.0
      expiratory_r_u_m_cmh2o_s_l: 20.0
