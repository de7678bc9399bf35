# What a CPAP device measures of one completed breath (preterm_lung_sim.sensors):
# computed only from the prong pressure and the generator flow (infant + leak, with
# sensor noise and drift), plus an optional relative end-expiratory volume (EIT).
# Published on device_breath by the trial's sensor node. NaN = not measured.
std_msgs/Header header                 # stamp = simulated time at the end of the breath
uint32 breath_index                    # the breath these values belong to (matches BreathMetrics)
float64 start_time_s                   # end of the previous breath (s, simulated)
float64 duration_s                     # breath length from the samples (s)
float64 rate_br_min                    # 60 / duration
float64 cpap_set_cmh2o                 # the device's CPAP setting during the breath
float64 peep_cmh2o                     # measured end-expiratory prong pressure
float64 pressure_swing_cmh2o           # max - min of the measured prong pressure
float64 leak_l_min                     # leak estimate: mean generator flow over the breath
float64 tidal_volume_ml                # V_T from the leak-compensated flow
float64 minute_ventilation_ml_min      # V_T * rate
float64 imposed_wob_mj                 # imposed work of breathing (interface), this breath
float64 imposed_wob_j_per_l            # imposed work per litre of V_T
float64 eit_eelv_rel_ml                # EIT: end-expiratory volume relative to the first breath
