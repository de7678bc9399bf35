"""The paper's experiments over the model: Table 4 and 5, the stability appendix,
the volume-loss calibration and the reproduction report (``make reproduce``).

Each runs the patient on the one loop (:mod:`preterm_lung_sim.runner.engine`);
the ``preterm-lung`` commands only parse their arguments and print.
"""
