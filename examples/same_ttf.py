#!/usr/bin/env python3
"""Does a controller give the same result per infant in two population trials?

    python3 examples/same_ttf.py trials/pop_ros trials/pop_class [--arm LABEL]

Compares each trial's arm under test (its first non-reference arm; ``--arm LABEL``: that
arm in both) infant by infant (sample index):
failed or censored, min(TTF, horizon) and the CPAP onset.  Prints one line per
disagreeing infant and a summary; exit code 0 when every infant agrees, 1 otherwise,
2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import pandas as pd


def arm_rows(trial: Path, arm: str | None) -> tuple[str, pd.DataFrame]:
    summary = json.loads((trial / "summary.json").read_text())
    labels = [a["label"] for a in summary["trial"]["arms"]]
    if arm is None:
        arm = next(a["label"] for a in summary["trial"]["arms"] if not a["reference"])
    if arm not in labels:
        raise ValueError(f"{trial}: no arm '{arm}' (arms: {', '.join(labels)})")
    rows = pd.read_parquet(trial / "results.parquet")
    return arm, rows[rows["arm"] == arm].set_index("sample_index").sort_index()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("first", type=Path)
    p.add_argument("second", type=Path)
    p.add_argument("--arm", default=None, help="arm label (default: the arm under test)")
    args = p.parse_args(argv)
    try:
        arm, a = arm_rows(args.first, args.arm)
        arm_b, b = arm_rows(args.second, args.arm)
    except (OSError, ValueError, KeyError, StopIteration) as exc:
        print(f"same_ttf: error: {exc}", file=sys.stderr)
        return 2
    common = a.index.intersection(b.index)
    worst_s, bad = 0.0, 0
    for s in common:
        x, y = a.loc[s], b.loc[s]
        if x["status"] != "ok" or y["status"] != "ok":
            bad += 1
            print(f"infant {s}: status {x['status']} / {y['status']} {x['message']}{y['message']}")
            continue
        diff = abs(float(x["observed_s"]) - float(y["observed_s"]))
        onset = (x["cpap_start_s"], y["cpap_start_s"])
        same_onset = (math.isnan(onset[0]) and math.isnan(onset[1])) or \
            abs(onset[0] - onset[1]) <= 1e-6
        worst_s = max(worst_s, diff)
        if bool(x["failed"]) != bool(y["failed"]) or diff > 1e-6 or not same_onset:
            bad += 1
            print(f"infant {s}: failed {x['failed']} / {y['failed']}, min(TTF, horizon) "
                  f"{x['observed_s']:.1f} / {y['observed_s']:.1f} s, CPAP onset "
                  f"{onset[0]:.1f} / {onset[1]:.1f} s")
    ok = a.loc[common, "status"] == "ok"
    failed = int((a.loc[common][ok]["failed"]).sum())
    label = arm if arm == arm_b else f"{arm} / {arm_b}"
    print(f"{label}: {len(common)} infants in both trials ({len(a)} and {len(b)} rows), "
          f"{failed} failed; max |TTF difference| {worst_s:g} s; {bad} disagree")
    return 0 if bad == 0 and len(common) == len(a) == len(b) else 1


if __name__ == "__main__":
    sys.exit(main())
