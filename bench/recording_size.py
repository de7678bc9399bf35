"""Recording size, speed and memory of ``record_run`` (``simulate --record``).

Records a Table 5 scenario for ``--hours`` simulated hours at 100 Hz with the
patient node's message set (4 Float64 streams, state, /clock per sample;
breath per breath; diagnostics), then analyses the bag.  Prints one JSON line:
MB and MB per simulated hour, record wall time (total and per simulated hour,
model integration included), resident memory after the first chunk and at
the end (growth = memory held per simulated hour), analyze wall time.

Usage: python bench/recording_size.py [--scenario s3] [--hours 1] [--stop-on-failure]
``s3`` fails after 0.3 h: by default the run continues past failure so that the
whole requested span is recorded; ``--scenario s5 --hours 24`` is a day without
failure (low C_w with laryngeal braking).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

from preterm_lung_sim.cohort.worker import warm_up
from preterm_lung_sim.model.scenarios import TABLE5, scenario_params
from preterm_lung_sim.recording.analysis import analyze_bag
from preterm_lung_sim.recording.batch import record_run


def rss_mb() -> float:
    """Current resident set size (MB) from /proc/self/statm."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="s3")
    parser.add_argument("--hours", type=float, default=1.0)
    parser.add_argument("--stop-on-failure", action="store_true")
    parser.add_argument("--keep", metavar="DIR", help="write the bag here and keep it")
    args = parser.parse_args()

    params = scenario_params(TABLE5[args.scenario], "constant")
    warm_up()  # compile / load the model before timing
    root = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="recording_size_"))
    bag = root / f"{args.scenario}_{args.hours:g}h"
    rss: list[float] = []
    try:
        t0 = time.perf_counter()
        result = record_run(params,
            bag,
            max_hours=args.hours,
            stop_on_failure=args.stop_on_failure,
            progress=lambda _t: rss.append(rss_mb()),
        )
        wall = time.perf_counter() - t0
        t1 = time.perf_counter()
        analysis = analyze_bag(bag)
        analyze_wall = time.perf_counter() - t1
        hours = result.simulated_s / 3600.0
        size_mb = result.bytes / 1e6
        print(
            json.dumps(
                {
                    "scenario": args.scenario,
                    "simulated_hours": round(hours, 4),
                    "ttf_hours": result.ttf_hours,
                    "messages": result.messages,
                    "breaths": result.breaths,
                    "mb": round(size_mb, 2),
                    "mb_per_sim_hour": round(size_mb / hours, 2),
                    "record_wall_s": round(wall, 2),
                    "record_wall_s_per_sim_hour": round(wall / hours, 2),
                    "messages_per_wall_s": round(result.messages / wall),
                    "rss_mb_first_chunk": round(rss[0], 1) if rss else None,
                    "rss_mb_end": round(rss[-1], 1) if rss else None,
                    "rss_mb_max": round(max(rss), 1) if rss else None,
                    "analyze_wall_s": round(analyze_wall, 2),
                    "analyze_breaths": analysis.breaths,
                }
            )
        )
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
