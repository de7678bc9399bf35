# Instantaneous state of the virtual preterm patient (one sample of simulated time).
# Pressures are gauge pressures relative to atmosphere in cmH2O; flows in ml/s,
# positive = inspiration (into the patient); volumes in ml; resistances in cmH2O*s/L.
std_msgs/Header header        # stamp = simulated time of the sample
uint32 breath_index           # index of the breath this sample belongs to (0-based)
float64 p_ao_cmh2o            # airway-opening (mouth) pressure, e.g. CPAP
float64 p_a_cmh2o             # alveolar pressure P_A
float64 p_pl_cmh2o            # pleural pressure P_pl
float64 p_el_cmh2o            # lung elastic recoil P_el (transpulmonary, static)
float64 p_ve_cmh2o            # lung viscoelastic pressure P_ve
float64 p_ldyn_cmh2o          # dynamic lung pressure P_l,dyn = P_el + P_ve = P_A - P_pl
float64 p_tm_cmh2o            # collapsible-airway transmural pressure P_tm
float64 p_cw_cmh2o            # chest-wall elastic recoil P_cw
float64 p_mus_cmh2o           # respiratory muscle pressure P_mus (<= 0)
float64 flow_ml_s             # airway-opening flow V_dot (+ = inspiration)
float64 alveolar_flow_ml_s    # flow into the alveolar compartment V_dot_A
float64 v_a_ml                # alveolar volume V_A
float64 v_c_ml                # collapsible-airway volume V_c
float64 volume_ml             # total lung volume V = V_A + V_c = V_cw
float64 f_rec                 # recruited fraction F_rec(P_el), 0..1
float64 r_u_cmh2o_s_l         # upper-airway (Rohrer) resistance R_u
float64 r_c_cmh2o_s_l         # collapsible-airway resistance R_c
float64 r_s_cmh2o_s_l         # small-airway resistance R_s
