"""``companion monitor``: watch one vehicle or a fleet over MQTT, in the terminal or a browser.

Exit status with ``--once``: 0 when a vehicle was seen, 1 when none was, 2 when the broker
could not be reached at all (so scripts and health checks can use it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.shipped import shipped

DEFAULT_MAP = shipped("maps", "naip2020")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "monitor",
        help="ground monitor: live dashboard or web map of the vehicles' MQTT telemetry",
        description="Watch one vehicle or a fleet over MQTT, in the terminal or a browser. "
                    "With --once the exit status is 0 when a vehicle was seen, 1 when none was, "
                    "2 when the broker could not be reached.",
    )
    p.add_argument("--broker", default="mqtt://127.0.0.1:1883",
                   help="mqtt://[user[:pass]@]host[:port] or mqtts://... (default %(default)s)")
    p.add_argument("--vehicle", help="only this vehicle (default: all under PREFIX/+/)")
    p.add_argument("--prefix", default="companion", help="topic prefix (default %(default)s)")
    p.add_argument("--ca-file", default="", help="CA bundle for mqtts:// (default: system)")
    p.add_argument("--tls-insecure", action="store_true",
                   help="mqtts:// without host-name verification (test brokers only)")
    p.add_argument("--password-file", default="", help="read the broker password from a file")
    p.add_argument("--once", action="store_true",
                   help="listen for --duration seconds (default 2), print one screen, exit")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--interval", type=float, default=1.0, metavar="S",
                   help="redraw period of the dashboard (default %(default)s s)")
    p.add_argument("--no-color", action="store_true", help="no ANSI colours")
    p.add_argument("--web", type=int, metavar="PORT",
                   help="serve the web map on PORT instead of the terminal dashboard")
    p.add_argument("--bind", default="127.0.0.1",
                   help="address of the web server (default %(default)s; it has no login)")
    p.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                   help="a host name the page may be reached by (repeatable); IP addresses and "
                        "localhost always work, any other Host header gets 421 (DNS rebinding)")
    p.add_argument("--map", type=Path,
                   help=f"GeoTIFF file or folder for the web map (default {DEFAULT_MAP}, "
                   "if present)")
    p.set_defaults(func=run_monitor)


def run_monitor(args: argparse.Namespace) -> int:
    from companion.telemetry.config import MqttConfig

    settings = {"url": args.broker, "vehicle": "monitor", "topic_prefix": args.prefix}
    if args.ca_file:
        settings["ca_file"] = args.ca_file
    if args.tls_insecure:
        settings["tls_insecure"] = True
    if args.password_file:
        settings["password_file"] = args.password_file
    try:
        config = MqttConfig.from_dict(settings)
    except ValueError as exc:
        print(f"companion monitor: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("companion monitor: --duration must be > 0", file=sys.stderr)
        return 2
    from companion.monitor.app import run

    return run(args, config, DEFAULT_MAP)
