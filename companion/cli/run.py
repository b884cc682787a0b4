"""``companion run``: the navigation service on a real autopilot link."""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("run", help="run the navigation service on an autopilot link")
    p.add_argument("--config", metavar="FILE", help="TOML configuration (default: built-in)")
    p.add_argument("--connect", metavar="URL", help="MAVLink connection string [link.connect]")
    p.add_argument("--camera", metavar="SOURCE",
                   help="frame source, or 'none' for INS + GNSS only [camera.source]")
    p.add_argument("--map", metavar="PATH", help="map tiles folder or GeoTIFF [vision.map]")
    p.set_defaults(func=handler)


def apply_overrides(cfg, args: argparse.Namespace):
    """Command-line options over the file: each maps to one configuration key."""
    if args.connect:
        from companion.mavlink.connection import check_connection_string

        check_connection_string(args.connect)
        cfg = replace(cfg, link=replace(cfg.link, connect=args.connect))
    if args.camera:
        cfg = replace(cfg, camera=replace(cfg.camera, source=args.camera))
    if args.map:
        cfg = replace(cfg, vision=replace(cfg.vision, map=args.map))
    return cfg


def handler(args: argparse.Namespace) -> int:
    from companion.service.camera import MonotonicClock, open_source
    from companion.service.config import ConfigError, load_config
    from companion.service.logsetup import configure_logging
    from companion.service.service import Service, run_service

    try:
        cfg = apply_overrides(load_config(args.config), args)
    except (ConfigError, ValueError) as exc:
        print(f"companion run: {exc}", file=sys.stderr)
        return 2
    configure_logging(cfg.logging, args.verbose)
    clock = MonotonicClock()
    if cfg.camera.source == "sim":
        print("companion run: camera.source = sim is only for 'companion sim'", file=sys.stderr)
        return 2
    try:
        source = open_source(cfg.camera.source, clock) if cfg.vision.enabled else None
        service = Service(cfg, clock=clock, frame_source=source)
    except (ValueError, OSError) as exc:
        print(f"companion run: {exc}", file=sys.stderr)
        return 2
    return run_service(service)
