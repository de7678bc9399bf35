"""Bag size per simulated hour for the patient's default recording set.

state (RespiratoryState) + 4 Float64 streams + /clock at 100 Hz, breath at
1 Hz, zstd chunks, smooth synthetic sinusoids.  Prints one JSON line.
Usage: python bench/recording_size.py [simulated_seconds]
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "preterm_lung_sim"))

from preterm_lung_sim.recording.synthetic import write_synthetic_bag


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 600.0
    root = Path(tempfile.mkdtemp(prefix="recording_size_"))
    try:
        result = {}
        for compression in ("zstd", "none"):
            t0 = time.perf_counter()
            writer = write_synthetic_bag(
                root / compression,
                duration_s=seconds,
                rate_hz=100.0,
                period_s=1.0,
                decline_per_s=0.5 / seconds,
                compression=compression,
            )
            wall = time.perf_counter() - t0
            size = writer.mcap_path.stat().st_size
            result[compression] = {
                "mb_per_sim_hour": round(size / 1e6 * 3600.0 / seconds, 2),
                "messages": writer.message_count,
                "write_msgs_per_s": round(writer.message_count / wall),
            }
        print(json.dumps({"simulated_s": seconds, "rate_hz": 100, **result}))
    finally:
        shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
