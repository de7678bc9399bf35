"""``preterm-lung trial``: run a CPAP controller node against a scenario suite and score it.

With ``--cohort FILE`` it is a population trial instead: every sampled infant
under the controller class ``--policy module:Class`` and each reference
(in process, on Dask; :mod:`preterm_lung_sim.trial.population`).

Also the ``trial`` executable of the ROS package (``ros2 run preterm_lung_sim
trial ...``), with the same arguments.  See README "Controller trials" and
docs/trials.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

DEFAULT_BASE_DOMAIN_ID = 170
MAX_DOMAIN_ID = 232  # Fast DDS port arithmetic limit


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The trial's options (shared by the subcommand and the ``trial`` executable)."""
    from preterm_lung_sim.interface.contract import DECISION_EVERY_BREATHS

    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--controller", metavar="CMD",
                     help="controller command line (any; quoted), e.g. "
                          "\"ros2 run my_pkg my_cpap_node\"; '--ros-args -p use_sim_time:=true "
                          "...' is appended")
    who.add_argument("--ros-run", nargs=2, metavar=("PACKAGE", "EXECUTABLE"),
                     help="resolve the controller like 'ros2 run PACKAGE EXECUTABLE' "
                          "(ament index), e.g. --ros-run preterm_lung_sim threshold_controller")
    who.add_argument("--policy", metavar="MODULE:CLASS",
                     help="population trial (--cohort): a controller class run in process, "
                          "e.g. my_pkg.my_module:MyController, or a reference name")
    pop = p.add_argument_group("population trials (--cohort)")
    pop.add_argument("--cohort", type=Path, metavar="FILE",
                     help="a cohort file with one base arm (e.g. "
                          "config/cohorts/high_cw_population.yaml): every sampled infant in "
                          "every arm; rerun with the same --out to resume")
    pop.add_argument("--patients", type=int, default=None, metavar="N",
                     help="sample N infants instead of the file's cohort.patients (sobol: "
                          "the first N of the same sequence)")
    pop.add_argument("--decision-every-breaths", type=int, default=1, metavar="N",
                     help="decision period N (every arm): the controller decides, and a ROS "
                     "arm's patient waits for its breath_ack, only after every N-th breath "
                     f"(integer in {DECISION_EVERY_BREATHS.allowed()}; default 1: every "
                     "breath; docs/trials.md)")
    pop.add_argument("--policy-params", default="", metavar="TEXT",
                     help="the class's parameters: 'name=value,...' or a YAML mapping")
    pop.add_argument("--observation", choices=("truth", "device"), default="truth",
                     help="what the controllers see: truth (the breath fields) or device "
                          "(what a CPAP device measures; references that cannot read it run "
                          "on truth)")
    pop.add_argument("--sensor", default="", metavar="TEXT",
                     help="device parameters, 'name=value,...' (sensors.SENSOR_PARAMETERS)")
    pop.add_argument("--scheduler", default=None, metavar="ADDRESS",
                     help="an existing Dask scheduler (default: a local cluster on 127.0.0.1)")
    pop.add_argument("--workers", type=int, default=None,
                     help="local worker processes (default: one per core)")
    pop.add_argument("--batch-size", type=int, default=None,
                     help="infants per Dask task (default: automatic)")
    p.add_argument("--label", help="name of the controller under test in the report "
                                   "(default: the executable's name)")
    p.add_argument("--suite", default="smoke",
                   help="built-in suite (smoke, table5) or a suite YAML (default smoke)")
    p.add_argument("--scenarios", nargs="+", metavar="NAME",
                   help="only these scenarios of the suite")
    p.add_argument("--max-horizon-h", type=float, metavar="H",
                   help="cap every scenario's horizon (simulated hours)")
    p.add_argument("--out", type=Path,
                   help="output directory (default trials/<label>-<UTC time>)")
    p.add_argument("--force", action="store_true",
                   help="replace the results of a previous trial in --out")
    p.add_argument("--references", default="none,threshold",
                   help="reference controllers to compare with, comma-separated from none, "
                        "fixed, threshold, pi (default none,threshold; '' for none at all)")
    p.add_argument("--jobs", type=int, default=0,
                   help="beds in parallel (default: number of cores)")
    p.add_argument("--mode", choices=("lockstep", "free"), default="lockstep",
                   help="lockstep: the patient waits for each breath_ack (reproducible; "
                        "default); free: the patient runs at --rtf")
    p.add_argument("--rtf", type=float, default=100.0,
                   help="free mode: real-time factor (0 = as fast as possible; default 100)")
    p.add_argument("--publish-mode", choices=("breaths", "samples"), default="breaths",
                   help="the patient's publish_mode: breaths (fast; default) or samples "
                        "(100 Hz streams, for controllers that read state/flow/...)")
    p.add_argument("--waveforms", action="store_true",
                   help="breaths mode: also one breath_waveform message per breath")
    dev = p.add_argument_group("device realism (beyond the paper; off by default)")
    dev.add_argument("--cpap-rise-time-s", type=float, default=0.0, metavar="TAU",
                     help="delivered CPAP follows the command with this first-order time "
                          "constant (simulated s, updated per breath)")
    dev.add_argument("--command-delay-s", type=float, default=0.0, metavar="S",
                     help="commands reach the patient this many simulated s later")
    dev.add_argument("--sensor-noise", type=float, default=0.0, metavar="SD",
                     help="relative Gaussian noise on the breath metrics the controller "
                          "sees (F_rec,EI: absolute SD/10)")
    dev.add_argument("--noise-seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--base-domain-id", type=int, default=DEFAULT_BASE_DOMAIN_ID,
                   help=f"bed k runs in ROS_DOMAIN_ID base + k mod span (default "
                        f"{DEFAULT_BASE_DOMAIN_ID})")
    p.add_argument("--domain-span", type=int, default=30,
                   help="number of domain ids the beds cycle through (default 30)")
    p.add_argument("--start-timeout-s", type=float, default=60.0,
                   help="wall seconds for the patient and the controller to be ready "
                        "(default 60)")
    p.add_argument("--max-wall-s", type=float, default=3600.0,
                   help="wall-clock limit per bed (default 3600)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the scorecard as JSON")


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("trial", help="score a CPAP controller node on a scenario suite",
                       description=__doc__.splitlines()[0])
    add_arguments(p)
    p.set_defaults(func=cmd_trial)


def _check(args: argparse.Namespace) -> None:
    from preterm_lung_sim.cli.errors import CliError

    def bad(option: str, value: Any, allowed: str) -> CliError:
        return CliError(f"{option} = {value!r} is outside the allowed range {allowed}")

    if args.jobs < 0:
        raise bad("--jobs", args.jobs, "[0, inf) (0 = number of cores)")
    if not 1 <= args.domain_span <= 100:
        raise bad("--domain-span", args.domain_span, "[1, 100]")
    if not 0 <= args.base_domain_id <= MAX_DOMAIN_ID - args.domain_span + 1:
        raise bad("--base-domain-id", args.base_domain_id,
                  f"[0, {MAX_DOMAIN_ID - args.domain_span + 1}] (with --domain-span "
                  f"{args.domain_span})")
    if not 0.0 <= args.rtf <= 1e6:
        raise bad("--rtf", args.rtf, "[0, 1e6]")
    if not 0.0 < args.start_timeout_s <= 3600.0:
        raise bad("--start-timeout-s", args.start_timeout_s, "(0, 3600]")
    if not 0.0 < args.max_wall_s:
        raise bad("--max-wall-s", args.max_wall_s, "(0, inf)")
    from preterm_lung_sim.trial.device_node import DEVICE_PARAM_BY_NAME

    for name, value in (("cpap_rise_time_s", args.cpap_rise_time_s),
                        ("command_delay_s", args.command_delay_s),
                        ("sensor_noise", args.sensor_noise), ("noise_seed", args.noise_seed)):
        if not DEVICE_PARAM_BY_NAME[name].range.contains(value):  # the device node's range
            raise bad("--" + name.replace("_", "-"), value, DEVICE_PARAM_BY_NAME[name].allowed())
    if args.max_horizon_h is not None and not 0.0 < args.max_horizon_h <= 1000.0:
        raise bad("--max-horizon-h", args.max_horizon_h, "(0, 1000]")
    if args.label is not None and not re.match(r"^[A-Za-z0-9_.-]{1,64}$", args.label):
        raise CliError(f"--label = {args.label!r} must match [A-Za-z0-9_.-]{{1,64}}")


def _sensor(args: argparse.Namespace) -> dict[str, Any]:
    """--sensor as validated device parameters (CliError, one line)."""
    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.control.protocol import PolicyParameterError, parse_params
    from preterm_lung_sim.model.params import ParameterError
    from preterm_lung_sim.sensors import SensorConfig

    try:
        given = parse_params(args.sensor)
        SensorConfig.make(given)
    except (ParameterError, PolicyParameterError) as exc:
        raise CliError(str(exc)) from None
    return given


def options_from_args(args: argparse.Namespace) -> Any:
    """TrialOptions from parsed arguments (raises CliError / SuiteError / TrialError)."""
    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.trial.bed import BedConfig, ControllerSpec, package_executable
    from preterm_lung_sim.trial.suite import load_suite
    from preterm_lung_sim.trial.suite_run import TrialOptions

    _check(args)
    suite = load_suite(args.suite).select(args.scenarios).capped(args.max_horizon_h)
    from preterm_lung_sim.trial.suite_run import REFERENCES

    if args.ros_run:
        exe = package_executable(*args.ros_run)
        named = {v: k for k, v in REFERENCES.items()} if args.ros_run[0] == "preterm_lung_sim" \
            else {}
        label = args.label or named.get(args.ros_run[1], args.ros_run[1])
        controller = ControllerSpec(label, (str(exe),))
    else:
        spec = ControllerSpec.from_command("x", args.controller)
        argv = spec.argv
        if argv[:2] == ("ros2", "run") and len(argv) >= 4:
            name = argv[3]
        elif Path(argv[0]).name.startswith("python") and len(argv) >= 2:
            name = Path(argv[-1] if argv[1] == "-m" else argv[1]).stem
        else:
            name = Path(argv[0]).name
        label = args.label or re.sub(r"[^A-Za-z0-9_.-]", "_", name)[:64] or "controller"
        controller = ControllerSpec(label, spec.argv)
    refs = tuple(r.strip() for r in args.references.split(",") if r.strip())
    unknown = [r for r in refs if r not in REFERENCES]
    if unknown:
        raise CliError(f"--references: unknown reference '{unknown[0]}' (allowed: "
                       f"{', '.join(REFERENCES)})")
    if len(set(refs)) != len(refs):
        raise CliError(f"--references = {args.references!r}: a reference is listed twice")
    out = args.out or Path("trials") / (
        f"{controller.label}-{dt.datetime.now(dt.UTC).strftime('%Y%m%dT%H%M%SZ')}")
    bed = BedConfig(mode=args.mode, rtf=args.rtf, start_timeout_s=args.start_timeout_s,
                    max_wall_s=args.max_wall_s, publish_mode=args.publish_mode,
                    breath_waveforms=args.waveforms,
                    device={"cpap_rise_time_s": args.cpap_rise_time_s,
                            "command_delay_s": args.command_delay_s,
                            "sensor_noise": args.sensor_noise,
                            "noise_seed": float(args.noise_seed)},
                    observation=args.observation, sensor=_sensor(args), seed=args.noise_seed)
    if bed.device_on and bed.observation == "device":
        raise CliError("--observation device replaces the legacy device realism "
                       "(--cpap-rise-time-s, --command-delay-s, --sensor-noise): use one")
    return TrialOptions(suite=suite, controller=controller, out_dir=out, references=refs,
                        jobs=args.jobs, base_domain_id=args.base_domain_id,
                        domain_span=args.domain_span, bed=bed,
                        progress=not args.no_progress and sys.stderr.isatty(),
                        force=args.force)


def cmd_trial(args: argparse.Namespace) -> int:
    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.control.protocol import PolicyParameterError
    from preterm_lung_sim.trial.bed import TrialError
    from preterm_lung_sim.trial.suite import SuiteError
    from preterm_lung_sim.trial.suite_run import run_trial

    if args.cohort is not None or args.policy is not None:
        return cmd_population(args)
    try:
        opts = options_from_args(args)
    except (SuiteError, TrialError, PolicyParameterError) as exc:
        raise CliError(str(exc)) from None
    n_beds = len(opts.suite.scenarios) * (1 + len(opts.references))
    print(f"trial: {opts.controller.label} ({opts.controller.display()}) on suite "
          f"'{opts.suite.name}' ({len(opts.suite.scenarios)} scenarios, up to {n_beds} beds, "
          f"{opts.bed.mode}) -> {opts.out_dir}", file=sys.stderr, flush=True)
    try:
        result = run_trial(opts)
    except (SuiteError, TrialError) as exc:
        raise CliError(str(exc)) from None
    card = result.scorecard
    if args.json:
        print(json.dumps(card, indent=2))
    else:
        for row in card["scenarios"]:
            parts = []
            for label, e in row["results"].items():
                ttf = (f"TTF {e['ttf_h']:.3f} h" if e.get("status") == "failed"
                       else "no failure" if e.get("status") == "censored"
                       else str(e.get("status")).upper())
                parts.append(f"{label}: {ttf}")
            print(f"{row['name']:>20}  " + "; ".join(parts))
        for fault in card["faults"]:
            print(f"fault: {fault['scenario']}/{fault['controller']}: {fault.get('detail')}")
        print(f"report: {result.report_html} (also {result.report_md}, "
              f"{result.out_dir / 'scorecard.json'}); {card['timing']['wall_s']:.1f} s wall")
    return 130 if result.interrupted else 0


def population_from_args(args: argparse.Namespace) -> Any:
    """The PopulationSpec of parsed arguments (raises CliError)."""
    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.cohort.spec import load_cohort
    from preterm_lung_sim.control.policies import POLICIES
    from preterm_lung_sim.control.protocol import PolicyParameterError, parse_params
    from preterm_lung_sim.model.params import ParameterError
    from preterm_lung_sim.trial.population import ArmSpec, make_population

    if args.cohort is None:
        raise CliError("--policy runs a population trial: give --cohort FILE (suite trials "
                       "run controller nodes: --controller or --ros-run)")
    if args.policy is None and args.jobs:
        raise CliError("--jobs: a population trial runs one bed per Dask worker (--workers)")
    from preterm_lung_sim.trial.bed import ControllerSpec, TrialError, package_executable
    from preterm_lung_sim.trial.population import BedSettings

    command: tuple[str, ...] = ()
    if args.policy is None:  # a ROS arm: one bed per infant on the Dask workers
        _check(args)
        try:
            if args.ros_run:
                command = (str(package_executable(*args.ros_run)),)
                default_label = args.ros_run[1]
            else:
                command = ControllerSpec.from_command("x", args.controller).argv
                default_label = Path(command[-1] if Path(command[0]).name.startswith("python")
                                     else command[0]).stem
        except TrialError as exc:
            raise CliError(str(exc)) from None
    if args.max_horizon_h is not None and not 0.0 < args.max_horizon_h <= 1000.0:
        raise CliError(f"--max-horizon-h = {args.max_horizon_h!r} is outside the allowed "
                       "range (0, 1000]")
    if args.label is not None and not re.match(r"^[A-Za-z0-9_.-]{1,64}$", args.label):
        raise CliError(f"--label = {args.label!r} must match [A-Za-z0-9_.-]{{1,64}}")
    refs = tuple(r.strip() for r in args.references.split(",") if r.strip())
    unknown = [r for r in refs if r not in POLICIES]
    if unknown:
        raise CliError(f"--references: unknown reference '{unknown[0]}' (allowed: "
                       f"{', '.join(POLICIES)})")
    if command:
        label = args.label or re.sub(r"[^A-Za-z0-9_.-]", "_", default_label)[:64] or "controller"
    else:
        label = args.label or (args.policy if args.policy in POLICIES
                               else args.policy.rpartition(":")[2] or "policy")
    if label in refs and not args.label and args.policy_params:
        label = f"{label}_test"  # a reference with other parameters is its own arm
    try:
        cohort = load_cohort(args.cohort)
        if args.patients is not None:
            cohort = _resized(cohort, args.patients)
        params = tuple(sorted(parse_params(args.policy_params).items()))
        if command:
            arms = [ArmSpec(label, "", (), args.observation, command=command)]
        else:
            arms = [ArmSpec(label, args.policy, params, args.observation)]
        arms += [ArmSpec(r, r, (), args.observation, reference=True) for r in refs
                 if not (r == args.policy and not params) and r != label]
        sensor = {k: v for k, v in parse_params(args.sensor).items()}
        out = args.out or Path("trials") / f"{label}-{cohort.name}"
        beds = BedSettings(str(out), args.base_domain_id, args.domain_span,
                           args.start_timeout_s, args.max_wall_s)
        from preterm_lung_sim.interface.contract import DECISION_EVERY_BREATHS

        every = args.decision_every_breaths
        if not DECISION_EVERY_BREATHS.range.contains(every):
            raise CliError(f"--decision-every-breaths = {every!r} is outside the allowed "
                           f"range {DECISION_EVERY_BREATHS.allowed()}")
        return make_population(cohort, arms, args.max_horizon_h, sensor, beds, every)
    except (ParameterError, PolicyParameterError, OSError) as exc:
        raise CliError(str(exc)) from None


def ranking(summary: dict[str, Any]) -> str:
    """One line: the arms best first by restricted mean survival time (the primary endpoint
    over the horizon), each other arm's RMST difference and log-rank p against the reference."""
    ref = summary["reference"]
    arms = [(name, arm["rmst"]["rmst_h"]) for name, arm in summary["arms"].items()]
    order = sorted(arms, key=lambda a: -math.inf if a[1] is None else -a[1])
    parts = []
    for rank, (name, rmst_h) in enumerate(order, 1):
        vs = summary["versus_reference"].get(name)
        text = f"{rank}. {name} {'-' if rmst_h is None else f'{rmst_h:.3g} h'}"
        if name == ref:
            text += " (reference)"
        elif vs and vs.get("rmst_difference_h") is not None:
            p = vs.get("logrank_p")
            text += (f" ({vs['rmst_difference_h']:+.3g} h vs {ref}, log-rank p "
                     f"{'-' if p is None else f'{p:.2g}'})")
        parts.append(text)
    return f"ranking by RMST to {summary['horizon_h']:g} h: " + "; ".join(parts)


def _resized(cohort: Any, patients: int) -> Any:
    """The cohort with ``patients`` infants (--patients; CliError for a bad value)."""
    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.cohort.spec import MAX_PATIENTS

    if not 1 <= patients <= MAX_PATIENTS:
        raise CliError(f"--patients = {patients} is outside the allowed range "
                       f"[1, {MAX_PATIENTS}]")
    if cohort.sampler == "saltelli":
        raise CliError("--patients: a saltelli design sets its size in the cohort file")
    return dataclasses.replace(cohort, patients=patients, requested_patients=patients)


def cmd_population(args: argparse.Namespace) -> int:
    """A population trial: run (or resume), then the endpoints and the report."""
    from preterm_lung_sim.cli.errors import CliError
    from preterm_lung_sim.cohort import results
    from preterm_lung_sim.model.params import ParameterError
    from preterm_lung_sim.trial.population import run_population
    from preterm_lung_sim.trial.population_report import write_population_report

    spec = population_from_args(args)
    out = Path(spec.beds.out_dir)
    print(f"trial: {spec.patients} infants x {len(spec.arms)} arms "
          f"({', '.join(f'{a.label} [{a.observation}]' for a in spec.arms)}), horizon "
          f"{spec.horizon_s / 3600:g} h -> {out}", file=sys.stderr, flush=True)
    saved = out / results.PARTS
    try:
        results.prepare_output(out, spec)  # a different trial in --out: one line, exit 2
        before = len(results.done_ids(out) & set(range(spec.n_rows)))
        if before:
            print(f"trial: resuming: {before} of {spec.n_rows} rows already in {saved}",
                  file=sys.stderr, flush=True)
        stats = run_population(spec, out, scheduler=args.scheduler, n_workers=args.workers,
                               batch_size=args.batch_size,
                               progress=not args.no_progress and sys.stderr.isatty())
    except ParameterError as exc:
        raise CliError(str(exc)) from None
    except KeyboardInterrupt:
        # Every finished batch is a complete part file; the report waits for the whole trial.
        kept = len(results.done_ids(out) & set(range(spec.n_rows)))
        print(f"trial: interrupted: {kept} of {spec.n_rows} rows saved in {saved} (no "
              "report written); rerun the same command to resume", file=sys.stderr)
        return 130
    rows = results.read_results(out)
    if len(rows):
        results.write_combined(out, rows)
    summary = write_population_report(out, spec, rows)
    if args.json:
        print(json.dumps(summary, indent=2, default=str))
    else:
        for name, arm in summary["arms"].items():
            km, rm = arm["kaplan_meier"], arm["rmst"]
            med = "> horizon" if km["median_h"] is None else f"{km['median_h']:.3g} h"
            rmst_h = "-" if rm["rmst_h"] is None else f"{rm['rmst_h']:.3g} h"
            vs = summary["versus_reference"].get(name)
            hr = "" if not vs or vs["hazard_ratio"] is None else \
                f"; HR vs {summary['reference']} {vs['hazard_ratio']:.3g}"
            print(f"{name}: {arm['ok']} ok ({arm['failed']} failed, {arm['censored']} censored)"
                  f", median TTF {med}, RMST {rmst_h}{hr}")
        print(ranking(summary))
        print(f"report: {out / 'report.html'} (also report.md, summary.json, results.parquet)")
    for line in stats.failed_batches:
        print(f"failed batch: {line}", file=sys.stderr)
    if len(rows) < spec.n_rows:
        print(f"trial: {len(rows)} of {spec.n_rows} rows; rerun the same command to run "
              "the missing ones", file=sys.stderr)
        return 1
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``trial`` executable (same options as ``preterm-lung trial``)."""
    from preterm_lung_sim.cli.errors import user_errors

    parser = argparse.ArgumentParser(prog="trial", description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        return cmd_trial(args)
    except user_errors() as exc:
        print(f"trial: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
