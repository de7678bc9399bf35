"""Controller trials: run any CPAP controller node against a scenario suite and score it.

* :mod:`.suite` -- suites of scenarios (YAML; built-in ``smoke``, ``table5``), validated at load;
* :mod:`.bed` -- one bed: patient + controller processes in their own ROS_DOMAIN_ID;
* :mod:`.suite_run` -- beds in parallel, Ctrl-C handling, the scorecard;
* :mod:`.score` -- scores from a bed's MCAP recording (no ROS);
* :mod:`.report` -- scorecard.json, report.md, self-contained report.html;
* :mod:`.policies` -- the reference controllers' logic (no ROS).

Command line: ``preterm-lung trial`` (or ``ros2 run preterm_lung_sim trial``).
"""

from __future__ import annotations

from pathlib import Path

from .bed import PACKAGE, ControllerSpec, package_executable
from .suite import load_suite
from .suite_run import TrialOptions, run_trial


def demo_trial(out_dir: str | Path, base_domain_id: int = 170, progress: bool = True) -> Path:
    """The reference controllers on the ``smoke`` suite; returns the path of report.html.

    The controller under test is the closed-loop ``pi_controller`` (beyond the
    paper), compared with ``none``, ``fixed`` and ``threshold`` (the paper's
    rule), in lockstep.  ``out_dir`` is replaced if it holds a previous trial.
    """

    exe = package_executable(PACKAGE, "pi_controller")
    opts = TrialOptions(suite=load_suite("smoke"), controller=ControllerSpec("pi", (str(exe),)),
                        out_dir=Path(out_dir), references=("none", "fixed", "threshold"),
                        base_domain_id=base_domain_id, progress=progress, force=True)
    return run_trial(opts).report_html
