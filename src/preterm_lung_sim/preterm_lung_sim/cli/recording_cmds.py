"""``analyze`` and ``replay`` subcommands (recordings).

``preterm-lung analyze BAG [--json] [--plot DIR] [--csv FILE]``
    per-breath series, TTF and CPAP / larynx events of a recorded run
    (:mod:`preterm_lung_sim.recording.analysis`); ``--plot`` writes the
    paper's Figs 2-5 as PNG, ``--csv`` the per-breath series.
``preterm-lung replay BAG [--rate X] [--loop] [--topics T ...] [--delay S]``
    republish a bag like ``ros2 bag play`` (:mod:`preterm_lung_sim.nodes.replay_node`).

Unusable bags raise :class:`BagError` (one line on stderr, exit 2, see
``cli/main.py``).  A truncated bag is analysed as far as it goes; the output
says so and the exit code stays 0.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path
from typing import Any

from .main import CliError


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
    r.add_argument("bag", help="bag directory or .mcap file")
    r.add_argument("--rate", type=float, default=1.0, help="playback rate factor (default 1)")
    r.add_argument("--loop", action="store_true", help="replay until interrupted")
    r.add_argument("--topics", nargs="+", metavar="TOPIC", help="only these topics")
    r.add_argument(
        "--delay",
        type=float,
        default=0.5,
        metavar="S",
        help="wall seconds to wait for subscribers before the first message (default 0.5)",
    )
    r.add_argument(
        "--wait-for-subscribers",
        type=int,
        default=0,
        metavar="N",
        help="before playing, wait (up to 30 s) until N subscriptions are matched "
        "(summed over the replayed topics); --delay still applies after that",
    )
    r.set_defaults(func=cmd_replay)


# ------------------------------------------------------------------ analyze
def _fmt(value: float | None, spec: str = ".3f") -> str:
    return "-" if value is None else format(value, spec)


def _text_report(data: dict[str, Any]) -> str:
    s = data["series_summary"]
    lines = [f"bag: {data['bag']}"]
    if data["truncated"]:
        why = f" ({data['problem']})" if data.get("problem") else ""
        lines.append(f"truncated: yes{why}; every complete chunk was analysed")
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
        "time to failure: "
        + ("not reached" if data["ttf_hours"] is None else f"{data['ttf_hours']:.4f} h"),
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
    if args.json:
        print(json.dumps(data, indent=2, sort_keys=False, default=_json_default))
    else:
        print(_text_report(data))
        for p in data.get("plots", []):
            print(f"plot: {p}")
        if args.csv:
            print(f"series: {args.csv}")
    if result.truncated:
        print(f"preterm-lung analyze: warning: {args.bag} is truncated", file=sys.stderr)
    return 0


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


# ------------------------------------------------------------------- replay
def cmd_replay(args: argparse.Namespace) -> int:
    """``preterm-lung replay``."""
    from preterm_lung_sim.recording.bag_reader import open_bag

    if not args.rate > 0:
        raise CliError(f"--rate must be > 0, got {args.rate:g}")
    if args.delay < 0:
        raise CliError(f"--delay must be >= 0, got {args.delay:g}")
    open_bag(args.bag)  # a bad bag is a one-line error before ROS starts
    try:
        from preterm_lung_sim.nodes.replay_node import replay
    except ImportError as exc:
        raise CliError(f"replay needs ROS 2 (rclpy): {exc}") from None
    topics = ["/" + t.lstrip("/") for t in args.topics] if args.topics else None
    count = replay(
        args.bag,
        rate=args.rate,
        loop=args.loop,
        topics=topics,
        delay_s=args.delay,
        wait_for_subscribers=args.wait_for_subscribers,
    )
    print(f"replayed {count} messages from {args.bag}")
    return 0
