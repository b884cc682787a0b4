"""``companion monitor`` at run time: the MQTT subscription plus the dashboard or the web server.

Kept out of ``companion/cli/monitor.py`` so that ``companion --help`` imports no asyncio.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time
from pathlib import Path

from companion.monitor import dashboard
from companion.monitor.fleet import FleetModel
from companion.monitor.subscriber import FleetSubscriber
from companion.telemetry.config import MqttConfig


def run(args: argparse.Namespace, config: MqttConfig, default_map: Path) -> int:
    """Run until --duration, --once or Ctrl-C; the exit status is the command's."""
    try:
        return asyncio.run(_main(args, config, default_map))
    except KeyboardInterrupt:
        return 0


async def _main(args: argparse.Namespace, config: MqttConfig, default_map: Path) -> int:
    model = FleetModel(args.prefix, args.vehicle)
    subscriber = FleetSubscriber(config, model)
    task = asyncio.create_task(subscriber.run(), name="monitor-mqtt")
    try:
        if args.web is not None:
            return await _web(args, model, default_map)
        return await _terminal(args, config, model, subscriber)
    finally:
        task.cancel()
        await asyncio.gather(task, return_exceptions=True)


async def _terminal(
    args: argparse.Namespace, config: MqttConfig, model: FleetModel, subscriber: FleetSubscriber
) -> int:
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


async def _web(args: argparse.Namespace, model: FleetModel, default_map: Path) -> int:
    from companion.monitor.tiles import MapTiles  # rasterio and OpenCV: only for the web map
    from companion.monitor.web import WebMonitor

    map_path = args.map or (default_map if default_map.exists() else None)
    tiles = None
    if map_path is not None:
        try:
            tiles = MapTiles(map_path)
        except (ValueError, OSError) as exc:  # rasterio's errors derive from these
            print(f"companion monitor: {exc}", file=sys.stderr)
            return 2
    server = WebMonitor(model, tiles, allowed_hosts=frozenset(args.allow_host))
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
