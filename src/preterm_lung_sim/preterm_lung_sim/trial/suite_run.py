"""Orchestration of a controller trial: beds in parallel, scoring, the report.

:func:`run_trial` runs every scenario of a suite against the controller under
test and the chosen reference controllers (each pair is a *bed*: its own
patient process, controller process and ``ROS_DOMAIN_ID`` = base + bed
number modulo the span), up to ``jobs`` beds at a time, scores each bed from
its MCAP recording as soon as it finishes, and writes ``scorecard.json``,
``report.md`` and ``report.html`` into the output directory.  SIGINT/SIGTERM
(Ctrl-C) stop every process the trial started and still write the report for
what finished.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import signal
import threading
import time
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

from preterm_lung_sim.runner.engine import CPAP, LARYNX, Engine

from .bed import (
    PACKAGE,
    Bed,
    BedConfig,
    BedResult,
    ControllerSpec,
    Fault,
    TrialError,
    package_executable,
)
from .report import write_reports
from .score import BedData, read_bag, score_bed, series, time_gained
from .suite import Suite, TrialScenario

#: Reference controller label -> executable of this package.
REFERENCES: dict[str, str] = {
    "none": "none_controller", "fixed": "fixed_controller",
    "threshold": "threshold_controller", "pi": "pi_controller",
}
DEFAULT_REFERENCES = ("none", "threshold")
FORMAT = "preterm_lung_sim.trial/1"
#: scorecard.json sections that depend on the wall clock (excluded from determinism).
WALL_SECTIONS = ("timing",)


@dataclass
class TrialOptions:
    """Everything a trial needs."""

    suite: Suite
    controller: ControllerSpec
    out_dir: Path
    references: tuple[str, ...] = DEFAULT_REFERENCES
    jobs: int = 0  # 0 = number of cores
    base_domain_id: int = 170
    domain_span: int = 30
    bed: BedConfig = field(default_factory=BedConfig)
    progress: bool = True
    force: bool = False


@dataclass
class TrialResult:
    """Paths written and the scorecard."""

    out_dir: Path
    scorecard: dict[str, Any]
    interrupted: bool

    @property
    def report_md(self) -> Path:
        return self.out_dir / "report.md"

    @property
    def report_html(self) -> Path:
        return self.out_dir / "report.html"


def reference_spec(label: str) -> ControllerSpec:
    """The reference controller ``label`` as an installed executable."""
    if label not in REFERENCES:
        raise TrialError(f"--references: unknown reference '{label}' "
                         f"(allowed: {', '.join(REFERENCES)})")
    exe = package_executable(PACKAGE, REFERENCES[label])
    return ControllerSpec(label, (str(exe),), reference=True)


def controllers_for(opts: TrialOptions) -> tuple[list[ControllerSpec], dict[str, str]]:
    """The controller under test first, then the references it is not already.

    Also returns aliases: reference label -> the label of the controller under test
    when that controller *is* the reference (same command line).
    """
    out = [opts.controller]
    aliases: dict[str, str] = {}
    for label in REFERENCES:
        try:
            if reference_spec(label).argv == opts.controller.argv:
                aliases[label] = opts.controller.label
        except TrialError:
            continue
    for label in opts.references:
        ref = reference_spec(label)
        if ref.argv == opts.controller.argv:
            continue
        if ref.label == opts.controller.label:
            raise TrialError(f"--label '{opts.controller.label}' is the name of a reference; "
                             "choose another")
        out.append(ref)
    return out, aliases


def prepare_out_dir(out: Path, force: bool) -> None:
    """Create the output directory; refuse a non-empty one unless ``force``."""
    if out.exists() and not out.is_dir():
        raise TrialError(f"--out {out}: exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise TrialError(f"--out {out}: directory is not empty (use --force to replace "
                             "a previous trial)")
        for name in ("beds", "plots", "scorecard.json", "report.md", "report.html"):
            target = out / name
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise TrialError(f"--out {out}: cannot create: {exc.strerror or exc}") from None


@contextmanager
def stop_on_signals(stop: threading.Event) -> Iterator[None]:
    """SIGINT/SIGTERM set ``stop`` (main thread only); previous handlers restored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, _frame: Any) -> None:
        stop.set()

    for sig in previous:
        signal.signal(sig, handler)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


class _Progress:
    """A tqdm bar over simulated hours (all beds), thread-safe."""

    def __init__(self, total_s: float, enabled: bool) -> None:
        self.bar: Any = None
        self.lock = threading.Lock()
        self.done: dict[int, float] = {}
        if enabled:
            self.bar = tqdm(total=round(total_s / 3600.0, 3), unit="sim h", desc="trial",
                            bar_format="{l_bar}{bar}| {n:.2f}/{total:.2f} sim h "
                                       "[{elapsed}<{remaining}] {postfix}")

    def update(self, key: int, sim_s: float) -> None:
        if self.bar is None:
            return
        with self.lock:
            self.done[key] = sim_s
            self.bar.n = round(sum(self.done.values()) / 3600.0, 3)
            self.bar.refresh()

    def note(self, text: str) -> None:
        if self.bar is not None:
            with self.lock:
                self.bar.set_postfix_str(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _initial_commands(scenario: TrialScenario) -> tuple[float, float]:
    """P_ao (cmH2O) and expiratory R_u,m (cmH2O s/L) the patient starts with."""

    commands = Engine(scenario.resolved()).commands
    return commands[CPAP], commands[LARYNX]


def score_result(result: BedResult, scenario: TrialScenario, config: BedConfig | None = None,
           ) -> tuple[dict[str, Any], Any]:
    """Scorecard entry + plot series of one finished bed."""
    cpap0, larynx0 = _initial_commands(scenario)
    data = BedData.empty()
    read_error = None
    if result.bag.exists():
        try:
            data = read_bag(result.bag, "/_device" if config is not None and config.device_on
                            else "")
        except Exception as exc:  # noqa: BLE001 - a broken bag is a bed fault, not a crash
            read_error = f"recording unreadable: {str(exc).splitlines()[0] if str(exc) else exc}"
    entry = score_bed(data, scenario.horizon_s, scenario.trigger_frec, cpap0, larynx0,
                      reached_horizon=result.status == "horizon")
    entry["lockstep"] = result.lockstep
    if config is not None and config.mode == "free" and config.rtf > 0:
        # free-running: a reaction of x simulated s took x / rtf wall seconds
        reaction = entry.get("reaction_time_s")
        entry["reaction_latency_wall_s"] = (None if reaction is None
                                            else round(reaction / config.rtf, 4))
    entry["notes"] = list(result.notes)
    if read_error:
        entry["notes"].append(read_error)
    if result.status in ("fault", "interrupted", "not_run"):
        entry["status"] = result.status
    if result.status == "failed" and entry["status"] == "censored" \
            and entry["scored_span_s"] is not None:
        entry["notes"].append("the patient failed after the horizon")
    entry["fault"] = result.fault.to_dict() if result.fault else None
    return entry, series(data, scenario.horizon_s, cpap0)


def run_trial(opts: TrialOptions) -> TrialResult:
    """Run the trial and write scorecard.json, report.md and report.html."""

    controllers, aliases = controllers_for(opts)
    patient_exe = package_executable(PACKAGE, "patient_node")
    prepare_out_dir(opts.out_dir, opts.force)
    jobs = opts.jobs if opts.jobs > 0 else (os.cpu_count() or 1)
    jobs = max(1, min(jobs, opts.domain_span))
    beds: list[tuple[TrialScenario, ControllerSpec]] = [
        (s, c) for s in opts.suite.scenarios for c in controllers]
    stop = threading.Event()
    progress = _Progress(sum(s.horizon_s for s, _ in beds), opts.progress)
    entries: dict[tuple[str, str], dict[str, Any]] = {}
    plots: dict[tuple[str, str], Any] = {}
    results: dict[tuple[str, str], BedResult] = {}
    started = dt.datetime.now(dt.UTC).isoformat(timespec="seconds")
    t0 = time.monotonic()

    def run_bed(k: int, scenario: TrialScenario, ctrl: ControllerSpec) -> None:
        key = (scenario.name, ctrl.label)
        bed_dir = opts.out_dir / "beds" / scenario.name / ctrl.label
        domain = opts.base_domain_id + k % opts.domain_span
        if stop.is_set():
            results[key] = BedResult(scenario.name, ctrl.label, bed_dir, bed_dir / "bag",
                                     domain, status="not_run")
        else:
            bed = Bed(scenario, ctrl, bed_dir, domain, opts.bed, patient_exe, stop,
                      lambda s: progress.update(k, s))
            try:
                results[key] = bed.run()
            except Exception as exc:  # noqa: BLE001 - one broken bed must not end the trial
                results[key] = BedResult(scenario.name, ctrl.label, bed_dir, bed_dir / "bag",
                                         domain, status="fault",
                                         fault=Fault("trial_error", f"the trial failed to run "
                                                     f"this bed: {exc!r}", None, 0.0))
        entries[key], plots[key] = score_result(results[key], scenario, opts.bed)
        progress.note(f"{scenario.name}/{ctrl.label}: {entries[key]['status']}")

    with stop_on_signals(stop), ThreadPoolExecutor(max_workers=jobs) as pool:
        futures: set[Future[None]] = {pool.submit(run_bed, k, s, c)
                                      for k, (s, c) in enumerate(beds)}
        while futures:
            done, futures = wait(futures, timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in done:
                fut.result()  # a bug in the orchestrator must not pass silently
    progress.close()
    wall = time.monotonic() - t0
    scorecard = build_scorecard(opts, controllers, beds, entries, results, started, wall,
                                jobs, stop.is_set(), aliases)
    write_reports(opts.out_dir, scorecard, plots)
    return TrialResult(opts.out_dir, scorecard, stop.is_set())


def build_scorecard(opts: TrialOptions, controllers: list[ControllerSpec],
                    beds: list[tuple[TrialScenario, ControllerSpec]],
                    entries: dict[tuple[str, str], dict[str, Any]],
                    results: dict[tuple[str, str], BedResult], started: str, wall_s: float,
                    jobs: int, interrupted: bool, aliases: dict[str, str] | None = None,
                    ) -> dict[str, Any]:
    """The scorecard: deterministic sections + ``timing`` (wall clock, excluded)."""
    labels = [c.label for c in controllers]
    scenarios = []
    for scenario in opts.suite.scenarios:
        row: dict[str, Any] = {"name": scenario.name, "description": scenario.description,
                               "horizon_h": scenario.horizon_s / 3600.0, "results": {}}
        for label in labels:
            entry = dict(entries.get((scenario.name, label), {"status": "not_run"}))
            for ref in ("none", "threshold"):
                ref_label = (aliases or {}).get(ref, ref)
                if ref_label != label:
                    entry[f"time_gained_vs_{ref}"] = time_gained(
                        entry, entries.get((scenario.name, ref_label)))
            row["results"][label] = entry
        scenarios.append(row)
    overall = {label: _overall([r["results"][label] for r in scenarios]) for label in labels}
    faults = [{"scenario": s, "controller": c, **(e.get("fault") or {})}
              for (s, c), e in sorted(entries.items()) if e.get("fault")]
    timing = {
        "started_utc": started, "wall_s": round(wall_s, 2), "jobs": jobs,
        "interrupted": interrupted,
        "beds": [{"scenario": s.name, "controller": c.label,
                  "domain_id": results[(s.name, c.label)].domain_id,
                  "wall_s": round(results[(s.name, c.label)].wall_s, 2),
                  "sim_s_seen": round(results[(s.name, c.label)].sim_s, 1),
                  "real_time_factor": round(results[(s.name, c.label)].sim_s
                                            / max(results[(s.name, c.label)].wall_s, 1e-9), 1),
                  "notes": results[(s.name, c.label)].wall_notes,
                  "pids": results[(s.name, c.label)].pids}
                 for s, c in beds if (s.name, c.label) in results],
    }
    return {
        "format": FORMAT,
        "suite": {"name": opts.suite.name, "description": opts.suite.description,
                  "scenarios": [s.to_dict() for s in opts.suite.scenarios]},
        "mode": {"mode": opts.bed.mode, "real_time_factor": 0.0 if opts.bed.mode == "lockstep"
                 else opts.bed.rtf, "publish_mode": opts.bed.publish_mode,
                 "breath_waveforms": opts.bed.breath_waveforms,
                 "device": dict(opts.bed.device) if opts.bed.device_on else None,
                 "observation": opts.bed.observation,
                 "sensor": dict(opts.bed.sensor) if opts.bed.observation == "device" else None,
                 "sensor_seed": opts.bed.seed if opts.bed.observation == "device" else None},
        "controller": {"label": opts.controller.label, "command": opts.controller.display()},
        "references": [c.label for c in controllers if c.reference],
        "reference_aliases": dict(aliases or {}),
        "scenarios": scenarios,
        "overall": overall,
        "faults": faults,
        "timing": timing,
    }


def _overall(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Totals of one controller over the suite."""
    scored = [r for r in rows if r.get("status") in ("failed", "censored")]
    out: dict[str, Any] = {
        "scenarios": len(rows),
        "failed": sum(r.get("status") == "failed" for r in rows),
        "censored": sum(r.get("status") == "censored" for r in rows),
        "faults": sum(r.get("status") == "fault" for r in rows),
        "not_completed": sum(r.get("status") in ("interrupted", "not_run") for r in rows),
        "pressure_time_product_cmh2o_h": round(sum(
            r.get("pressure_time_product_cmh2o_h") or 0.0 for r in scored), 4),
        "time_above_8_cmh2o_s": round(sum(r.get("time_above_8_cmh2o_s") or 0.0
                                          for r in scored), 3),
        "command_changes": sum(r.get("command_changes") or 0 for r in rows),
        "rejected_commands": sum(r.get("rejected_commands") or 0 for r in rows),
    }
    for ref in ("none", "threshold"):
        gains = [r.get(f"time_gained_vs_{ref}") for r in scored]
        known = [g for g in gains if g and g.get("seconds") is not None]
        out[f"time_gained_vs_{ref}_h"] = (round(sum(g["seconds"] for g in known) / 3600.0, 4)
                                          if known else None)
        out[f"time_gained_vs_{ref}_lower_bound"] = any(g["kind"] == "at_least" for g in known)
    return out


def deterministic_part(scorecard: dict[str, Any]) -> dict[str, Any]:
    """The scorecard without its wall-clock sections (what two runs must agree on)."""
    return {k: v for k, v in scorecard.items() if k not in WALL_SECTIONS}
