"""Fuzzing bench: hostile MAVLink at a running service, damaged files at ``companion replay``,
hostile MQTT payloads at the ground monitor. Seeded; prints one row per target (cases,
escapes, hangs, worst recovery) and the first few escapes and hangs in full; ``--json PATH``
writes the same. Exit status 1 when anything escaped or hung.

    python tools/fuzz.py                       # 10^6 frames, 10^4 file mutations, 10^4 payloads
    python tools/fuzz.py --frames 20000 --files 40 --payloads 200 --json fuzz.json   # quick

The MAVLink target flies in real time (about 25 s + bursts x (burst + 30 s)); the file target
runs two worker processes.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# this checkout first (not an installed copy), then fuzzing/ and support/ (the broker)
sys.path[:0] = [str(ROOT), str(ROOT / "tools"), str(ROOT / "tests")]

from fuzzing import at_monitor, at_replay, at_service  # noqa: E402
from fuzzing.tally import Tally  # noqa: E402


def _print(tallies: list[Tally]) -> None:
    print(f"{'target':24} {'cases':>9} {'escapes':>8} {'hangs':>6} {'recovery max s':>15}")
    for t in tallies:
        if t.skipped:
            print(f"{t.target:24} skipped: {t.skipped}")
            continue
        rec = [r for r in t.recovery_s if math.isfinite(r)]
        worst = "-" if not t.recovery_s else ("never" if len(rec) < len(t.recovery_s)
                                              else f"{max(rec):.2f}")
        print(f"{t.target:24} {t.cases:>9} {t.escapes:>8} {t.hangs:>6} {worst:>15}")
    for t in tallies:
        for line in t.examples:
            print(f"  {t.target}: {line}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--frames", type=int, default=1_000_000, help="MAVLink frames (0: skip)")
    ap.add_argument("--rate", type=float, default=20_000.0, help="MAVLink frames per second")
    ap.add_argument("--bursts", type=int, default=5)
    ap.add_argument("--via", choices=("link", "stray"), action="append",
                    help="MAVLink from inside the autopilot's path (default) or another "
                         "address; repeat for both")
    ap.add_argument("--files", type=int, default=10_000, help="file mutations (0: skip)")
    ap.add_argument("--seed-file", type=Path, action="append", default=[],
                    help="another file to mutate (default: the shared DataFlash sample if "
                         "../shared exists)")
    ap.add_argument("--timeout", type=float, default=30.0, help="per file case (s): a hang")
    ap.add_argument("--payloads", type=int, default=10_000, help="MQTT payloads (0: skip)")
    ap.add_argument("--json", type=Path, metavar="PATH")
    args = ap.parse_args(argv)
    extra = args.seed_file or [ROOT / p for p in at_replay.SHARED_SEEDS]
    tallies = []
    if args.files:
        tallies.append(at_replay.run(args.files, args.seed, extra, args.timeout))
    if args.payloads:
        tallies.append(at_monitor.run(args.payloads, args.bursts, args.seed))
    for via in (args.via or ["link"]) if args.frames else []:
        plan = at_service.Plan(args.frames, args.rate, args.bursts, args.seed, via)
        tallies.append(at_service.run(plan))
    _print(tallies)
    if args.json:
        args.json.write_text(json.dumps({"seed": args.seed, "targets": [t.row() for t in tallies]},
                                        indent=2, default=str) + "\n")
    return 1 if any(t.escapes or t.hangs for t in tallies) else 0


if __name__ == "__main__":
    sys.exit(main())
