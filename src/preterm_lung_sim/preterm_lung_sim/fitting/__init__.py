"""A patient-specific twin: fit the virtual infant to a pressure/flow recording.

* :mod:`.data` -- read a CSV or a rosbag2 MCAP, check and clean it;
* :mod:`.parameters` -- the candidate parameters, transforms and bounds;
* :mod:`.model` -- predictions through the project's engine;
* :mod:`.identifiability` -- sensitivities, ranking, collinearity, subset (Brun et al. 2001);
* :mod:`.fit` -- bounded least squares, intervals, profile likelihood;
* :mod:`.report` -- the HTML fit report;
* :mod:`.forecast` -- the fitted infant as a scenario, and its time to failure.

docs/fitting.md describes the method and what was measured.
"""
