"""Unit convention of the model core, converted once, here.

Internal units: volume ml, time s, pressure cmH2O, flow ml/s.
The paper prints resistances per litre (cmH2O s/L), the Rohrer coefficient
K_u per litre squared (cmH2O s^2/L^2, printed as "cmH2O s/L"), the inertance
per litre (cmH2O s^2/L) and C_ve in L/cmH2O. Parameter files keep the paper's
units (the names say so: ``r_u_m_cmh2o_s_l``); :mod:`params` converts them to
internal units with the factors below and nothing else converts units.
"""

ML_PER_L = 1000.0

#: cmH2O s/L -> cmH2O s/ml
PER_L_TO_PER_ML = 1.0 / ML_PER_L
#: cmH2O s^2/L^2 -> cmH2O s^2/ml^2 (Rohrer turbulent coefficient)
PER_L2_TO_PER_ML2 = 1.0 / ML_PER_L**2
#: L/cmH2O -> ml/cmH2O
L_TO_ML = ML_PER_L
#: cmH2O s/ml -> cmH2O s/L (for reporting resistances in the paper's unit)
PER_ML_TO_PER_L = ML_PER_L
