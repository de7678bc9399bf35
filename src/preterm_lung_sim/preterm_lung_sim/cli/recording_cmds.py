"""``analyze`` and ``replay`` subcommands (recordings).

``preterm-lung analyze BAG [--json] [--plot DIR] [--csv FILE]``
    per-breath series, TTF and CPAP / larynx events of a recorded run
    (:mod:`preterm_lung_sim.recording.analysis`); ``--plot`` writes the
    paper's Figs 2-5 as PNG, ``--csv`` the per-breath series.
``preterm-lung replay BAG [--rate X] [--loop] [--topics T ...] [--delay S]``
    republish a bag like ``ros2 bag play`` (:mod:`preterm_lung_sim.recording.replay`).

Exit codes of ``analyze``: 0 analysed (warnings, e.g. a truncated bag or
skipped foreign topics, on stderr); 3 analysed, but a corrupt chunk was lost
before the first failed breath (or no failure was seen), so the TTF is
uncertain (the report gives the interval it may lie in); 2 nothing usable
(:class:`BagError`: one line on stderr, see ``cli/main.py``); 141 the output
pipe was closed (``analyze BAG | head``), quietly.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from pathlib import Path
from typing import Any

from .errors import CliError


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Register ``analyze`` and ``replay``."""
    p = sub.add_parser(
        "analyze",
        help="analyse a recorded run: per-breath series, TTF, events, plots",
        description="Analyse a recorded bag (directory or .mcap file): per-breath V_T, EELV, "
        "EILV, F_rec at EI, dynamic C_L; time to failure; CPAP and larynx events.",
    )
    p.add_argument("bag", help="bag directory or .mcap file")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--plot", metavar="DIR", help="write Fig 2-5 style PNG plots into DIR")
    p.add_argument("--csv", metavar="FILE", help="write the per-breath series as CSV")
    p.set_defaults(func=cmd_analyze)

    r = sub.add_parser(
        "replay",
        help="republish a recorded bag (like ros2 bag play)",
        description="Republish the recorded topics with their recorded QoS and timing scaled "
        "by --rate, publishing /clock from the recording.",
    )
    from preterm_lung_sim.recording.replay import add_arguments

    add_arguments(r)
    r.set_defaults(func=cmd_replay)


# ------------------------------------------------------------------ analyze
def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def _text_report(data: dict[str, Any]) -> str:
    s = data["series_summary"]
    lines = [f"bag: {data['bag']}"]
    if data["truncated"]:
        why = f" ({data['problem']})" if data.get("problem") else ""
        lines.append(f"truncated: yes{why}; every readable chunk was analysed")
    for gap in data.get("lost_spans", []):
        lines.append("lost: " + _span_text(gap))
    run = data["metadata"].get("run", {})
    scenario = data["metadata"].get("scenario", {})
    name = scenario.get("name") if isinstance(scenario, dict) else None
    if name or run.get("scenario"):
        lines.append(f"scenario: {name or run.get('scenario')}")
    if run.get("recorder"):
        lines.append(f"recorder: {run['recorder']}")
    lines += [
        f"breaths: {data['breaths']} (from {data['source']} messages)",
        f"simulated: {data['simulated_hours']:.4f} h",
        "time to failure: " + _ttf_text(data),
        f"V_T first/last: {_fmt(s['first_tidal_volume_ml'])} / "
        f"{_fmt(s['last_tidal_volume_ml'])} ml",
        f"EELV first/last: {_fmt(s['first_eelv_ml'])} / {_fmt(s['last_eelv_ml'])} ml",
    ]
    events = data["events"]
    lines.append(f"events: {len(events)}")
    for e in events[:50]:
        old = "" if e["old"] is None else f" (was {e['old']:g})"
        lines.append(f"  {e['time_s'] / 3600.0:9.4f} h  {e['kind']:<6} {e['value']:g}{old}")
    if len(events) > 50:
        lines.append(f"  ... {len(events) - 50} more (see --json)")
    return "\n".join(lines)


def _span_text(gap: dict[str, Any]) -> str:
    a, b = gap["start_s"], gap["end_s"]
    start = "start" if a is None else f"{a:.2f} s ({a / 3600.0:.4f} h)"
    end = "end" if b is None else f"{b:.2f} s ({b / 3600.0:.4f} h)"
    return f"simulated {start} to {end} (corrupt chunk at byte {gap['offset']}: {gap['reason']})"


def _ttf_text(data: dict[str, Any]) -> str:
    ttf = data["ttf_hours"]
    text = "not reached" if ttf is None else f"{ttf:.4f} h"
    if ttf is None and data.get("ttf_uncertain"):
        text = "not seen"
    if data.get("ttf_uncertain"):
        lo, hi = data["ttf_bounds_hours"]
        upper = f"{hi:.4f} h" if hi is not None else "the end of the bag or later"
        text += f" - UNCERTAIN: data lost before it; the true TTF lies between {lo:.4f} h and "
        text += upper
        recorded = data["metadata"].get("result", {}).get("ttf_hours")
        if isinstance(recorded, (int, float)):
            text += f" (the recorder's own result record says {recorded:.4f} h)"
    return text


def _write_csv(result: Any, path: str) -> None:
    names = list(result.series)
    try:
        with open(path, "w", newline="", encoding="utf-8") as fp:
            writer = csv.writer(fp)
            writer.writerow(names)
            columns = [result.series[n] for n in names]
            for row in zip(*columns, strict=True):
                writer.writerow([repr(float(v)) for v in row])
    except OSError as exc:
        raise CliError(f"cannot write {path}: {exc.strerror or exc}") from None


def cmd_analyze(args: argparse.Namespace) -> int:
    """``preterm-lung analyze``."""
    from preterm_lung_sim.recording.analysis import analyze_bag
    from preterm_lung_sim.recording.bag_reader import open_bag

    bag = open_bag(args.bag)
    result = analyze_bag(args.bag, bag=bag)
    data = result.to_json_dict()
    if args.plot:
        from preterm_lung_sim.recording.plots import make_plots

        try:
            paths = make_plots(result, bag, args.plot)
        except OSError as exc:
            raise CliError(f"cannot write plots to {args.plot}: {exc.strerror or exc}") from None
        data["plots"] = [str(p) for p in paths]
    if args.csv:
        _write_csv(result, args.csv)
        data["csv"] = args.csv
    try:
        if args.json:
            print(json.dumps(data, indent=2, sort_keys=False, default=_json_default))
        else:
            print(_text_report(data))
            for p in data.get("plots", []):
                print(f"plot: {p}")
            if args.csv:
                print(f"series: {args.csv}")
        sys.stdout.flush()
    except BrokenPipeError:
        return _closed_pipe()
    warn = "preterm-lung analyze: warning:"
    if result.truncated:
        print(f"{warn} {args.bag} is truncated", file=sys.stderr)
    for gap in data["lost_spans"]:
        print(f"{warn} lost {_span_text(gap)}", file=sys.stderr)
    for text in result.warnings:
        print(f"{warn} {text}", file=sys.stderr)
    if result.ttf_uncertain:
        print(f"{warn} time to failure uncertain: {_ttf_text(data)}", file=sys.stderr)
        return EXIT_UNCERTAIN
    return 0


#: ``analyze`` exit code when corrupt chunks make the TTF uncertain.
EXIT_UNCERTAIN = 3
#: Exit code after the reader of stdout went away (128 + SIGPIPE, as coreutils).
EXIT_CLOSED_PIPE = 141


def _closed_pipe() -> int:
    """stdout's reader is gone (``| head``): stop quietly, no traceback at interpreter exit."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):
        pass
    return EXIT_CLOSED_PIPE


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# ------------------------------------------------------------------- replay
def cmd_replay(args: argparse.Namespace) -> int:
    """``preterm-lung replay``."""
    from preterm_lung_sim.recording.replay import (
        ReplayArgumentError,
        gaps_summary,
        run_from_arguments,
    )

    def warn(text: str) -> None:
        print(f"preterm-lung replay: warning: {text}", file=sys.stderr, flush=True)

    try:
        count, gaps = run_from_arguments(args, warn=warn)
    except ReplayArgumentError as exc:
        raise CliError(str(exc)) from None
    except ImportError as exc:
        raise CliError(f"replay needs ROS 2 (rclpy): {exc}") from None
    try:
        print(f"replayed {count} messages from {args.bag}{gaps_summary(gaps)}")
    except BrokenPipeError:
        return _closed_pipe()
    return 0
