"""``preterm-lung monitor``: the bedside view in the browser (and Foxglove).

    preterm-lung monitor [--namespace NS ...] [--controls] [--foxglove] [--host H] [--port N]
    preterm-lung monitor --bag BAG [--port N]

Serves the page on 127.0.0.1 unless ``--host`` says otherwise; prints its URL
(with the per-run control token when ``--controls`` is given).  See
docs/monitor.md.  Also the ``monitor_node`` executable (same options).
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import re
import secrets
import signal
import sys
from typing import Any

from .errors import CliError

DEFAULT_PORT = 8770
DEFAULT_FOXGLOVE_PORT = 8765
_NAMESPACE = re.compile(r"^/?([A-Za-z][A-Za-z0-9_]*(/[A-Za-z][A-Za-z0-9_]*)*)?/?$")


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"port {text!r} is not a number") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"port {value} is outside [0, 65535] (0 = any free)")
    return value


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--namespace", "-n", action="append", default=[], metavar="NS",
                   help="a bed's namespace (repeat for several beds; default: every patient "
                        "found in the graph)")
    p.add_argument("--bag", metavar="BAG", help="open a recording (bag directory or .mcap) "
                                                "instead of a live patient")
    p.add_argument("--controls", action="store_true",
                   help="allow CPAP, larynx resistance, pause/resume and reset from the page "
                        "(with the token printed at start)")
    p.add_argument("--foxglove", action="store_true",
                   help="also serve the patient's topics to Foxglove (WebSocket, ros2msg/CDR)")
    p.add_argument("--foxglove-port", type=_port, default=DEFAULT_FOXGLOVE_PORT, metavar="N",
                   help=f"Foxglove server port (default {DEFAULT_FOXGLOVE_PORT}; 0 = any free)")
    p.add_argument("--host", default="127.0.0.1",
                   help="address to serve on (default 127.0.0.1; another address exposes the "
                        "view to the network)")
    p.add_argument("--port", type=_port, default=DEFAULT_PORT, metavar="N",
                   help=f"page port (default {DEFAULT_PORT}; 0 = any free)")


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("monitor", help="bedside view of a running patient or a bag in the "
                                       "browser (and Foxglove)",
                       description="Serve a neonatal-ventilator-style view on 127.0.0.1: "
                                   "waveforms, numerics, trends, alarms (docs/monitor.md).")
    add_arguments(p)
    p.set_defaults(func=run)


def _check(args: argparse.Namespace) -> list[str]:
    """Validate the options; the namespaces, normalised."""
    try:
        ipaddress.ip_address(args.host)
    except ValueError:
        if args.host != "localhost":
            raise CliError(f"--host {args.host!r} is not an IP address (e.g. 127.0.0.1)") \
                from None
    if args.bag and (args.controls or args.foxglove or args.namespace):
        raise CliError("--bag shows a recording: --controls, --foxglove and --namespace "
                       "need a live patient (Foxglove opens bags itself: docs/monitor.md)")
    out = []
    for ns in args.namespace:
        if not _NAMESPACE.match(ns):
            raise CliError(f"--namespace {ns!r} is not a ROS namespace (e.g. /bed1)")
        out.append("/" + ns.strip("/"))
    return out


def _loopback(host: str) -> bool:
    try:
        return host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args: argparse.Namespace) -> int:
    from preterm_lung_sim.interface import contract as c
    from preterm_lung_sim.monitor.server import Log, MonitorServer

    namespaces = _check(args)
    log = Log()
    relay = None
    source: Any
    if args.bag:
        from preterm_lung_sim.monitor.bag import BagSource, BagView

        source = BagSource(BagView(args.bag))
    else:
        from preterm_lung_sim.monitor.ros_source import LiveSource

        if args.foxglove:
            from preterm_lung_sim.monitor.foxglove_relay import FoxgloveRelay

            try:
                relay = FoxgloveRelay(args.host, args.foxglove_port)
            except Exception as exc:  # noqa: BLE001 - the SDK raises its own types
                raise CliError(f"cannot start the Foxglove server on {args.host}:"
                               f"{args.foxglove_port}: {exc}") from None
        source = LiveSource(namespaces, relay, log)
    token = secrets.token_urlsafe(16) if args.controls else None
    ranges = {"cpap": c.topic("cpap_pressure").value_range or (0.0, 0.0),
              "larynx": c.topic("larynx_resistance").value_range or (0.0, 0.0)}
    server = MonitorServer(source, host=args.host, port=args.port, controls=args.controls,
                           token=token, ranges=ranges, log=log)

    def ready(url: str) -> None:
        if not _loopback(args.host):
            print(f"preterm-lung monitor: warning: serving on {args.host}: the view is "
                  "reachable from the network", file=sys.stderr, flush=True)
        what = f"bag {args.bag}" if args.bag else (
            "beds " + ", ".join(namespaces) if namespaces else "every patient found")
        print(f"preterm-lung monitor: {what}", flush=True)
        if token:
            print(f"preterm-lung monitor: controls on; token {token}", flush=True)
            print(f"preterm-lung monitor: open {url}?token={token}", flush=True)
        else:
            print(f"preterm-lung monitor: open {url}", flush=True)
        if relay is not None:
            print(f"preterm-lung monitor: foxglove {relay.url}", flush=True)

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await server.run(stop, ready)

    if not args.bag:
        source.start()
    try:
        asyncio.run(main())
    except OSError as exc:
        raise CliError(f"cannot serve on {args.host}:{args.port}: {exc.strerror or exc}") \
            from None
    finally:
        if not args.bag:
            source.stop()
        if relay is not None:
            relay.stop()
    return 0


def node_main(argv: list[str] | None = None) -> int:
    """``monitor_node``: the same options; ROS arguments after ``--ros-args`` are ignored."""
    from .main import main

    args = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in args:
        args = args[:args.index("--ros-args")]
    return main(["monitor", *args])


if __name__ == "__main__":
    sys.exit(node_main())
