# Table 3 column: high C_w, increased R_u (laryngeal braking: 10x expiratory R_u,m and K_u).
# ROS 2 parameter file: configures both the patient node and the batch CLI.
# Every other parameter takes the Table 2 / Table 6 default (see docs/model.md).
/**:
  ros__parameters:
    chest_wall:
      d_w_cmh2o: 0.48
    breathing:
      a_mus_cmh2o: 3.2
    upper_airway:
      r_u_m_cmh2o_s_l: 20.0
      k_u_cmh2o_s2_l2: 60.0
      expiratory_r_u_m_cmh2o_s_l: 200.0
