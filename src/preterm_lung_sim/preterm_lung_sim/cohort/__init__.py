"""Virtual cohorts: sampled patients run to failure on Dask, with a summary.

No ROS import anywhere here: the cohort path runs on the same core as the
node and the CLI (``preterm_lung_sim.model``).

* :mod:`spec` -- cohort files (ROS 2 parameter-file style), validated at load;
* :mod:`distributions`, :mod:`sampling` -- bounded distributions, Sobol /
  Latin hypercube (scipy.stats.qmc) and Saltelli (SALib) designs;
* :mod:`worker` -- one batch of patients on a worker (rows, never exceptions);
* :mod:`engine` -- Dask LocalCluster or an existing scheduler, batches,
  Parquet parts as batches finish, resume;
* :mod:`results` -- the output directory; :mod:`summary`, :mod:`report` --
  survival with censoring, quantiles, Sobol indices, plots, report.md;
* :mod:`survival` -- the project's one Kaplan-Meier (statsmodels), with bands,
  quantiles and RMST (trials and fit forecasts use it too).

Import from the submodules (``cohort.engine.run_cohort``,
``cohort.spec.load_cohort``): the package itself imports nothing, so loading a
cohort file does not load Dask.
"""
