"""``fit``: a patient-specific twin from a pressure/flow recording (docs/fitting.md).

``preterm-lung fit RECORDING [--pressure-topic T] [--flow-topic T] [--pes-topic T]
[--pressure-label L] [--flow-label L] [--pes-label L] [--prior SCENARIO] [--out DIR]
[--profile N] [--max-seconds S] [--forecast [--cpap-trigger F ...] [--cpap-fixed P ...]
[--infants N] [--max-hours H]] [--json]``

RECORDING is a rosbag2 MCAP (directory or ``.mcap``; topics ``TOPIC[:FIELD]``)
or a CSV ``time,P_ao,flow[,P_es]`` (s, cmH2O, ml/s, cmH2O) or an EDF/BDF file
(signals by label, each at its own rate, units from its header). Writes into DIR:
``report.html`` (figures embedded), ``fit.json``, ``fitted_infant.yaml`` (a
scenario: ``preterm-lung simulate DIR/fitted_infant.yaml``) and, with
``--forecast``, ``forecast.json`` and ``survival.png``. Bad input (no flow
topic, too short, flat or mostly missing/clipped signals, a channel too slow)
is one line on stderr and exit 2; what was dropped is listed in the report.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from .errors import CliError

#: The paper's four infants (Table 3), the candidate priors of ``--prior auto``.
TABLE3_PRESETS = ("high_cw", "high_cw_braking", "low_cw", "low_cw_braking")

def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``fit``."""
    p = sub.add_parser(
        "fit",
        help="fit the virtual infant to a pressure/flow recording; forecast its TTF",
        description="Identifiability analysis, bounded least-squares fit with intervals, an "
        "HTML report and the fitted infant as a scenario file; --forecast runs a cohort "
        "sampled around the fit to failure without and with CPAP.",
    )
    p.add_argument("recording", help="rosbag2 bag (directory or .mcap), CSV "
                   "time,P_ao,flow[,P_es] or EDF/BDF (.edf, .bdf)")
    p.add_argument("--pressure-topic", default=None, metavar="TOPIC[:FIELD]",
                   help="airway-opening pressure (default /state:p_ao_cmh2o)")
    p.add_argument("--flow-topic", default=None, metavar="TOPIC[:FIELD]",
                   help="airway flow, ml/s, + = inspiration (default /state:flow_ml_s, else "
                   "/flow)")
    p.add_argument("--pes-topic", default=None, metavar="TOPIC[:FIELD]",
                   help="esophageal pressure, fitted as P_pl (e.g. /state:p_pl_cmh2o); "
                   "default: not used")
    p.add_argument("--pressure-label", default=None, metavar="LABEL",
                   help="EDF: airway-opening pressure signal (default: the first labelled "
                   "P_ao, Paw, Pressure, ...; cmH2O, mbar, hPa, kPa or Pa)")
    p.add_argument("--flow-label", default=None, metavar="LABEL",
                   help="EDF: flow signal, + = inspiration (default: the first labelled Flow, "
                   "Airflow, ...; ml/s, L/s, L/min or ml/min)")
    p.add_argument("--pes-label", default=None, metavar="LABEL",
                   help="EDF: esophageal pressure signal, fitted as P_pl; default: not used")
    p.add_argument("--prior", default="auto", metavar="SCENARIO",
                   help="prior infant: a preset or scenario YAML, or 'auto' (default): the "
                   "Table 3 preset whose pre-fit (A_mus, rate free) matches best")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default fit_<recording name>)")
    p.add_argument("--profile", type=int, default=3, metavar="N",
                   help="profile-likelihood intervals for the N leading parameters (0: none)")
    p.add_argument("--max-seconds", type=float, default=None, metavar="S",
                   help="fit only the first S seconds of the recording")
    p.add_argument("--forecast", action="store_true",
                   help="run a cohort sampled around the fit to failure, per CPAP policy")
    p.add_argument("--cpap-trigger", type=float, action="append", metavar="F",
                   help="policy: CPAP 5 cmH2O once F_rec at EI < F (repeatable)")
    p.add_argument("--cpap-fixed", type=float, action="append", metavar="P",
                   help="policy: CPAP P cmH2O from t = 0 (repeatable)")
    p.add_argument("--infants", type=int, default=50, help="forecast cohort size (default 50)")
    p.add_argument("--seed", type=int, default=1, help="forecast sampling seed")
    p.add_argument("--max-hours", type=float, default=12.0,
                   help="forecast horizon; no failure by then = censored (default 12)")
    p.add_argument("--uncertainty", choices=("with-prior", "jacobian"), default="with-prior",
                   help="forecast sampling: fitted and prior-fixed parameters (default), or "
                   "the fitted ones from the Jacobian covariance only")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_fit)


def cmd_fit(args: argparse.Namespace) -> int:
    """``fit``: a FitError (bad recording or fit) is one line, exit 2 (cli/errors.py)."""
    from preterm_lung_sim.fitting import data as fd
    from preterm_lung_sim.fitting.fit import fit_recording
    from preterm_lung_sim.fitting.report import write_report
    from preterm_lung_sim.interface.scenario import load_scenario

    if args.max_seconds is not None and not args.max_seconds > 0:
        raise CliError(f"--max-seconds = {args.max_seconds!r} must be positive")
    if args.profile < 0:
        raise CliError(f"--profile = {args.profile} must be >= 0")
    if (args.cpap_trigger or args.cpap_fixed) and not args.forecast:
        raise CliError("--cpap-trigger/--cpap-fixed are forecast policies: add --forecast")
    prior: Any = ({name: load_scenario(name).params for name in TABLE3_PRESETS}
                  if args.prior == "auto" else {args.prior: load_scenario(args.prior).params})
    rec = fd.read_recording(args.recording, args.pressure_topic, args.flow_topic,
                            args.pes_topic, pressure_label=args.pressure_label,
                            flow_label=args.flow_label, pes_label=args.pes_label)
    data = fd.prepare(rec, args.max_seconds)
    out = Path(args.out or f"fit_{Path(args.recording).stem}")
    quiet = args.json or not sys.stderr.isatty()

    def say(msg: str) -> None:
        if not quiet:
            print(f"fit: {msg}", file=sys.stderr)

    res = fit_recording(data, prior, profile=args.profile, progress=say)
    from preterm_lung_sim.fitting import forecast as fc

    scen_path = fc.write_scenario(res, out / "fitted_infant.yaml")
    result: dict[str, Any] = res.to_dict()
    result["scenario"] = str(scen_path)
    forecast_summary = None
    if args.forecast:
        pols = fc.policies(args.cpap_trigger, args.cpap_fixed)
        say(f"forecast: {args.infants} infants x {len(pols)} policies")
        forecast_summary = fc.forecast(res, pols, args.infants, args.seed, args.max_hours,
                                       args.uncertainty, progress=not quiet)
        forecast_summary["figure"] = fc.plot_survival(forecast_summary, out / "survival.png")
        body = {k: v for k, v in fc.summary_json(forecast_summary).items() if k != "figure"}
        (out / "forecast.json").write_text(json.dumps(body, indent=1), encoding="utf-8")
        result["forecast"] = {k: v for k, v in body.items()}
    report = write_report(res, out / "report.html", forecast_summary, str(scen_path))
    result["report"] = str(report)
    (out / "fit.json").write_text(json.dumps(result, indent=1, default=float),
                                  encoding="utf-8")
    if args.json:
        print(json.dumps(result, default=float))
        return 0
    print(_text(result))
    return 0


def _text(result: dict[str, Any]) -> str:
    lines = [f"fit of {result['source']} (prior {result['prior']}): "
             f"{result['duration_s']:.1f} s, "
             f"{', '.join(result['channels'])}; residual RMS "
             + ", ".join(f"{k} {v:.3g}" for k, v in result["residual_rms"].items())]
    for note in result["notes"]:
        lines.append(f"  dropped/changed: {note}")
    lines.append("fitted (estimate, 95% Jacobian interval, with prior-fixed uncertainty):")
    for e in result["estimates"]:
        lines.append(f"  {e['name']:44s} {e['value']:10.4g}  [{e['lower']:.4g}, "
                     f"{e['upper']:.4g}]  [{e['lower_total']:.4g}, {e['upper_total']:.4g}] "
                     f"{e['unit']}")
    lines.append("at prior (not informed by this recording): "
                 + ", ".join(result["at_prior"]))
    if "forecast" in result:
        lines.append("forecast (median TTF h, failed/censored; infants that could not run "
                     "are left out of the Kaplan-Meier):")
        for name, p in result["forecast"]["policies"].items():
            med = p["quantiles_hours"].get("0.5")
            horizon = result["forecast"]["max_hours"]
            shown = f"> {horizon:g}" if med is None else f"{med:.3f}"
            line = f"  {name:24s} {shown:>8s}  {p['failed']}/{p['censored']}"
            if p["not_run"]:
                first = p["not_run"][0]
                counts = ", ".join(f"{v} {k}" for k, v in p["not_run_by_status"].items())
                line += f"; not run: {counts} (infant {first['infant']}: {first['message']})"
            lines.append(line)
    lines.append(f"report: {result['report']}; scenario: {result['scenario']}")
    return "\n".join(lines)
