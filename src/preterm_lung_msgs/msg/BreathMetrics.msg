# Metrics of one completed breath of the virtual preterm patient.
# EI = end-inspiration (maximum volume), EE = end-expiration (minimum volume).
std_msgs/Header header                 # stamp = simulated time at the end of the breath
uint32 breath_index                    # 0-based breath counter
float64 start_time_s                   # simulated time at the start of the breath
float64 duration_s                     # breath period T
float64 rate_br_min                    # respiratory rate 60/T
bool apnea                             # true if this cycle was an apneic pause (no muscle effort)
float64 tidal_volume_ml                # V_T = V_A(EI) - V_A(EE), alveolar (docs/model.md)
float64 eelv_ml                        # end-expiratory lung volume
float64 eilv_ml                        # end-inspiratory lung volume
float64 pip_cmh2o                      # peak inspiratory distending pressure (P_el at EI)
float64 f_rec_ei                       # recruited fraction at EI
float64 c_l_ml_cmh2o                   # dynamic lung compliance (Table 4 formula)
float64 c_w_ml_cmh2o                   # dynamic chest-wall compliance
float64 c_rs_ml_cmh2o                  # respiratory-system compliance (1/C_L + 1/C_w)^-1
float64 r_rs_min_cmh2o_s_l             # minimum of R_u + R_c + R_s over the breath
float64 r_rs_max_cmh2o_s_l             # maximum of R_u + R_c + R_s over the breath
float64 minute_ventilation_ml_min      # V_T * rate
float64 c_f_cmh2o                      # recruitment curve opening pressure c_F used this breath
float64 d_f_cmh2o                      # recruitment curve slope d_F used this breath
float64 gamma                          # maximum recruitable fraction used this breath
float64 volume_loss_fraction           # 1 - F_rec at EI (failure at >= 0.9)
float64 p_ao_cmh2o                     # airway-opening pressure (CPAP) applied at the end of the breath
float64 larynx_resistance_cmh2o_s_l    # expiratory laminar upper-airway resistance R_u,m in force
bool failed                            # time-to-failure criterion reached
