"""``replay_node``: republish a recorded bag (like ``ros2 bag play``).

``ros2 run preterm_lung_sim replay_node BAG [--rate X] [--loop] [--topics T ...]
[--delay S] [--wait-for-subscribers N]`` — the same options, checks and
implementation as ``preterm-lung replay`` (:mod:`preterm_lung_sim.recording.replay`).
Errors (bad option, unusable bag) print one line and exit 2.
"""

from __future__ import annotations

import argparse
import signal
import sys

from preterm_lung_sim.recording.bag_reader import BagError
from preterm_lung_sim.recording.replay import (
    ReplayArgumentError,
    add_arguments,
    gaps_summary,
    replay,
    run_from_arguments,
)

__all__ = ["main", "replay"]


def main(args: list[str] | None = None) -> int:
    """ROS entry point (``ros2 run preterm_lung_sim replay_node BAG ...``)."""
    from rclpy.utilities import remove_ros_args

    signal.signal(signal.SIGINT, signal.default_int_handler)
    argv = remove_ros_args(sys.argv if args is None else args)[1:]
    parser = argparse.ArgumentParser(
        prog="replay_node",
        description="Republish a recorded bag with its recorded QoS and timing scaled by "
        "--rate, publishing /clock from the recording.",
    )
    add_arguments(parser)
    options = parser.parse_args(argv)
    try:
        count, gaps = run_from_arguments(options)
    except (ReplayArgumentError, BagError) as exc:
        print(f"replay_node: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    print(f"replayed {count} messages from {options.bag}{gaps_summary(gaps)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
