# The 14 conditions of Table 5 (constant rate), the controller under test replacing the
# paper's CPAP rule: the patient's own trigger is off; s9-s14 pass the row's trigger level
# (0.9 / 0.95 / 0.97) to the controllers as -p trigger_frec:=..., which the threshold
# reference uses (it then applies the paper's rule).  30 simulated hours at most each.
name: table5
description: Table 5 simulations 1-14 (constant f), to failure or 30 h
scenarios:
  - name: s1
    table5: s1
    horizon_h: 30.0
  - name: s2
    table5: s2
    horizon_h: 30.0
  - name: s3
    table5: s3
    horizon_h: 30.0
  - name: s4
    table5: s4
    horizon_h: 30.0
  - name: s5
    table5: s5
    horizon_h: 30.0
  - name: s6
    table5: s6
    horizon_h: 30.0
  - name: s7
    table5: s7
    horizon_h: 30.0
  - name: s8
    table5: s8
    horizon_h: 30.0
  - name: s9
    table5: s9
    horizon_h: 30.0
  - name: s10
    table5: s10
    horizon_h: 30.0
  - name: s11
    table5: s11
    horizon_h: 30.0
  - name: s12
    table5: s12
    horizon_h: 30.0
  - name: s13
    table5: s13
    horizon_h: 30.0
  - name: s14
    table5: s14
    horizon_h: 30.0
