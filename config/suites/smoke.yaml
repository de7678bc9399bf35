# Three short scenarios for a quick look at a controller (`preterm-lung trial --suite smoke`).
# The controller replaces the paper's CPAP rule: the patient's own trigger is off.
# Without CPAP each of them fails within its horizon (0.27-0.31 h).
name: smoke
description: three short scenarios (1.15 simulated hours in total), each fatal without CPAP
scenarios:
  - name: high_cw_s11
    description: Table 5 s11 (high C_w); fails at 0.30 h without CPAP
    table5: s11
    horizon_h: 0.4
  - name: low_cw_fatigue
    description: low C_w, a 20 s apnea at 1 min, then fatigue (A_mus 1.85 -> 1.5 cmH2O) at 2 min
    preset: low_cw
    horizon_h: 0.35
    events:
      - {at_s: 60.0, apnea_s: 20.0}
      - {at_s: 120.0, set: {breathing.a_mus_cmh2o: 1.5}}
  - name: high_cw_braking_bout
    description: high C_w, the infant brakes with its larynx (R_u,m 200 cmH2O s/L) from 5 to 10 min
    preset: high_cw
    horizon_h: 0.4
    events:
      - {at_s: 300.0, larynx_resistance_cmh2o_s_l: 200.0}
      - {at_s: 600.0, larynx_resistance_cmh2o_s_l: 20.0}
