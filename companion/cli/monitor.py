"""``companion monitor``: watch one vehicle or a fleet over MQTT, in the terminal or a browser.

Exit status with ``--once``: 0 when a vehicle was seen, 1 when none was, 2 when the broker
could not be reached at all (so scripts and health checks can use it).
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import sys
import time
from pathlib import Path

DEFAULT_MAP = Path("maps/naip2020")
log = logging.getLogger(__name__)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "monitor",
        help="ground monitor: live dashboard or web map of the vehicles' MQTT telemetry",
        description=__doc__.splitlines()[0],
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
    try:
        return asyncio.run(_main(args, config))
    except KeyboardInterrupt:
        return 0


async def _main(args: argparse.Namespace, config) -> int:
    from companion.monitor.fleet import FleetModel
    from companion.monitor.subscriber import FleetSubscriber

    model = FleetModel(args.prefix, args.vehicle)
    subscriber = FleetSubscriber(config, model)
    task = asyncio.create_task(subscriber.run(), name="monitor-mqtt")
    try:
        if args.web is not None:
            return await _web(args, model)
        return await _terminal(args, config, model, subscriber)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def _terminal(args, config, model, subscriber) -> int:
    from companion.monitor import dashboard

    colour = sys.stdout.isatty() and not args.no_color
    title = f"{config.host}:{config.port}" + (f"  vehicle {args.vehicle}" if args.vehicle else "")
    if args.once:
        await asyncio.sleep(args.duration or 2.0)
        sys.stdout.write(dashboard.render(model, time.monotonic(), colour=colour, title=title))
        if subscriber.connects == 0:
            print(f"broker unreachable: {subscriber.last_error}", file=sys.stderr)
            return 2
        return 0 if model.vehicles else 1
    end = time.monotonic() + args.duration if args.duration else float("inf")
    while time.monotonic() < end:
        screen = dashboard.render(model, time.monotonic(), colour=colour, title=title)
        if not subscriber.connected:
            screen += f"\nbroker {config.host}:{config.port} unreachable: {subscriber.last_error}\n"
        # a terminal is redrawn in place; a pipe or capture gets one screen after another
        sys.stdout.write(dashboard.CLEAR + screen if sys.stdout.isatty() else screen + "\n")
        sys.stdout.flush()
        await asyncio.sleep(min(args.interval, max(0.0, end - time.monotonic())))
    return 0


async def _web(args, model) -> int:
    from companion.monitor.tiles import MapTiles
    from companion.monitor.web import WebMonitor

    map_path = args.map or (DEFAULT_MAP if DEFAULT_MAP.exists() else None)
    tiles = None
    if map_path is not None:
        try:
            tiles = MapTiles(map_path)
        except (ValueError, OSError) as exc:  # rasterio's errors derive from these
            print(f"companion monitor: {exc}", file=sys.stderr)
            return 2
    server = WebMonitor(model, tiles)
    try:
        port = await server.start(args.bind, args.web)
    except OSError as exc:
        print(f"companion monitor: cannot listen on {args.bind}:{args.web}: {exc}", file=sys.stderr)
        return 2
    print(f"web monitor on http://{args.bind}:{port}/  map: {map_path or 'none'}", flush=True)
    try:
        if args.duration:
            await asyncio.sleep(args.duration)
        else:
            await asyncio.Event().wait()
    finally:
        await server.close()
        if tiles is not None:
            tiles.close()
    return 0
