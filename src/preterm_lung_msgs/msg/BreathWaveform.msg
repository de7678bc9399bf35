# The sampled waveforms of one completed breath (patient publish_mode "breaths"
# with breath_waveforms): element i of every array is sample i, taken at
# t_s[i] (simulated time) every sample_period_s. Units as in RespiratoryState.
std_msgs/Header header        # stamp = simulated time at the end of the breath
uint32 breath_index           # the breath these samples belong to (matches BreathMetrics)
float64 sample_period_s       # 1 / publish_rate_hz
float64[] t_s                 # simulated time of each sample
float64[] p_ao_cmh2o          # airway-opening (mouth) pressure, e.g. CPAP
float64[] p_a_cmh2o           # alveolar pressure P_A
float64[] p_pl_cmh2o          # pleural pressure P_pl
float64[] flow_ml_s           # airway-opening flow V_dot (+ = inspiration)
float64[] volume_ml           # total lung volume V
float64[] v_a_ml              # alveolar volume V_A
float64[] f_rec               # recruited fraction F_rec(P_el)
