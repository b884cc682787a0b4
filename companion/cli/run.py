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
    add_telemetry_options(p)
    p.set_defaults(func=handler)


def add_telemetry_options(p: argparse.ArgumentParser) -> None:
    """``--mqtt`` and ``--record``, shared with ``companion sim``."""
    p.add_argument("--mqtt", metavar="URL",
                   help="publish telemetry: mqtt://host[:port] or mqtts://user@host "
                        "[telemetry.enabled, telemetry.mqtt.url]")
    p.add_argument("--record", metavar="DIR",
                   help="record every input for replay into DIR "
                        "[recorder.enabled, recorder.directory]")


def apply_record(cfg, directory: str | None):
    """``--record DIR``: the recorder on, writing below DIR."""
    if not directory:
        return cfg
    return replace(cfg, recorder=replace(cfg.recorder, enabled=True, directory=directory))


def apply_overrides(cfg, args: argparse.Namespace):
    """Command-line options over the file: each maps to one configuration key."""
    if args.connect:  # checked by LinkOptions, naming link.connect
        cfg = replace(cfg, link=replace(cfg.link, connect=args.connect))
    if args.camera:
        cfg = replace(cfg, camera=replace(cfg.camera, source=args.camera))
    if args.map:
        cfg = replace(cfg, vision=replace(cfg.vision, map=args.map))
    return apply_record(cfg, args.record)


def handler(args: argparse.Namespace) -> int:
    from companion.cli.preflight import file_problems, listen_problem
    from companion.config import ConfigError
    from companion.service.camera import MonotonicClock, open_source
    from companion.service.config import load_config, mqtt_config
    from companion.service.logsetup import configure_logging
    from companion.service.service import Service, run_service

    try:
        cfg = apply_overrides(load_config(args.config), args)
        mqtt = mqtt_config(cfg, args.mqtt)
    except (ConfigError, ValueError) as exc:
        print(f"companion run: {exc}", file=sys.stderr)
        return 2
    problems = file_problems(cfg) + [p for p in [listen_problem(cfg.link.connect)] if p]
    for problem in problems:
        print(f"companion run: {problem}", file=sys.stderr)
    if problems:
        return 2
    try:
        configure_logging(cfg.logging, args.verbose)
    except OSError as exc:  # the folder vanished since the check, or a full disk
        print(f"companion run: logging.file: {exc}", file=sys.stderr)
        return 2
    clock = MonotonicClock()
    if cfg.camera.source == "sim":
        print("companion run: camera.source = sim is only for 'companion sim'", file=sys.stderr)
        return 2
    try:
        source = open_source(cfg.camera.source, clock) if cfg.vision.enabled else None
        service = Service(cfg, clock=clock, frame_source=source, mqtt=mqtt)
    except (ValueError, OSError) as exc:
        print(f"companion run: {exc}", file=sys.stderr)
        return 2
    return run_service(service)
