# Three short scenarios for a quick look at a controller (`preterm-lung trial --suite smoke`).
# The controller replaces the paper's CPAP rule: the patient's own trigger is off.
name: smoke
description: three short scenarios (about 0.6 simulated hours in total)
scenarios:
  - name: high_cw_s11
    description: Table 5 s11 (high C_w) -- fails at 0.30 h without CPAP
    table5: s11
    horizon_h: 0.4
  - name: low_cw_apnea
    description: low C_w, variable rate with a 20 s apnea at 2 min
    preset: low_cw
    variant: variable_apnea
    horizon_h: 0.1
  - name: high_cw_weak_effort
    description: high C_w with a weaker muscle effort (A_mus 1.75 cmH2O)
    preset: high_cw
    parameters:
      breathing.a_mus_cmh2o: 1.75
    horizon_h: 0.15
