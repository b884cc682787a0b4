"""``companion config``: print the documented default configuration, or check a file."""

from __future__ import annotations

import argparse
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("config", help="print the default configuration or check a file")
    group = p.add_mutually_exclusive_group(required=True)
    group.add_argument("--print-default", action="store_true",
                       help="print the complete default TOML, every key documented")
    group.add_argument("--check", metavar="FILE",
                       help="validate FILE and what it names (files, folders, the map, the "
                            "calibration) as 'run' would; errors name the key")
    p.set_defaults(func=handler)


def handler(args: argparse.Namespace) -> int:
    from companion.cli.preflight import file_problems, vision_problems
    from companion.config import ConfigError
    from companion.service.config import default_toml, load_config

    if args.print_default:
        sys.stdout.write(default_toml())
        return 0
    try:
        cfg = load_config(args.check)
    except ConfigError as exc:
        print(f"companion config: {exc}", file=sys.stderr)
        return 2
    problems = file_problems(cfg) + vision_problems(cfg)
    for problem in problems:
        print(f"companion config: {problem}", file=sys.stderr)
    if problems:
        return 2
    print(f"{args.check}: ok")
    return 0
