"""``companion replay``: run a recorded log through the navigation pipeline offline.

Exit status: 0 estimates written; 1 nothing usable could be read; 2 bad arguments or
configuration; 3 the log was read but the filter could not start (e.g. too short to align); 4
estimates written, but part of the log after the start has none (e.g. after a huge IMU gap with
no GNSS to start again): where is printed.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from companion.cli.paths import output_problem

log = logging.getLogger("companion.replay")
EXIT_INCOMPLETE = 4


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "replay", help="replay a DataFlash/ULog/tlog/CSV log offline",
        description="Run a recorded log through the navigation pipeline offline and compare it "
                    "with the log's reference solution (docs/replay.md).",
        epilog="exit status: 0 estimates written; 1 nothing usable read; 2 bad arguments or "
               "configuration; 3 read, but the filter could not start; 4 written, but part of "
               "the log after the start has no estimates (printed)")
    p.add_argument("input", type=Path,
                   help="log file (.BIN, .ulg, .tlog, the IMU CSV, or a recording)")
    p.add_argument("--format", default="auto",
                   choices=("auto", "dataflash", "ulog", "tlog", "csv", "recording"),
                   help="input format (auto: from the file's first bytes); recording = a "
                        "companion run recording (folder or segment), replayed exactly")
    p.add_argument("--gnss", type=Path, help="GNSS CSV (with --format csv)")
    p.add_argument("--speed", type=Path, metavar="CSV",
                   help="wheel speeds t_s, speed_mps, sigma_mps on the log's time axis (ground "
                        "vehicles; with [nav] vehicle_* for the mounting and lever arm)")
    p.add_argument("--reference", type=Path,
                   help="reference trajectory as an estimates CSV (overrides the log's own)")
    p.add_argument("--out", type=Path, help="estimates CSV to write")
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="write plots and a summary (markdown + JSON) here")
    p.add_argument("--realtime", action="store_true",
                   help="pace the replay by the log's clock instead of as fast as possible")
    p.add_argument("--config", type=Path, help="service TOML ([nav], [init], [link] are used)")
    p.add_argument("--init", choices=("auto", "gnss", "static"),
                   help="filter start (default: the config's init.mode; auto picks static "
                        "alignment for a log at rest throughout)")
    p.add_argument("--rate-hz", type=float, default=10.0, help="estimate output rate")
    p.add_argument("--imu-instance", type=int, default=None,
                   help="DataFlash IMU instance (default: the healthiest, said in the issues)")
    p.add_argument("--gnss-outage", type=_outages, action="extend", default=[],
                   metavar="START,END",
                   help="withhold the log's GNSS over START <= t < END (seconds of log time; "
                        "repeatable, or a list START,END,START,END): the report gives the error "
                        "against the withheld fix at the end of each cut and the stated sigma")
    p.set_defaults(func=handler)


def _outages(text: str) -> list:
    from companion.replay.outage import parse_outages

    try:
        return parse_outages(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def handler(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from companion.config import ConfigError
    from companion.logs import LogError, read_log
    from companion.replay.estimates import Estimates
    from companion.replay.outage import check_disjoint, cut_gnss
    from companion.replay.progress import ProgressBar
    from companion.replay.report import write_report
    from companion.replay.runner import choose_init, run_replay, start_problem
    from companion.service.config import load_config

    if args.rate_hz <= 0:
        print("companion replay: --rate-hz must be > 0", file=sys.stderr)
        return 2
    try:
        check_disjoint(args.gnss_outage)
    except ValueError as exc:
        print(f"companion replay: --gnss-outage: {exc}", file=sys.stderr)
        return 2
    if args.gnss is not None and args.format not in ("auto", "csv"):
        print("companion replay: --gnss goes with the CSV format", file=sys.stderr)
        return 2
    for option, problem in (("--out", output_problem(args.out)),
                            ("--report", output_problem(args.report, folder=True))):
        if problem:
            print(f"companion replay: {option}: {problem}", file=sys.stderr)
            return 2
    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        print(f"companion replay: {exc}", file=sys.stderr)
        return 2
    from companion.recorder.storage import session_dirs
    from companion.replay.reader import is_recording

    sessions = session_dirs(args.input)  # a --record folder: replay its newest session
    if sessions:
        args.input = sessions[-1]
        print(f"companion replay: newest recording in the folder: {args.input}", file=sys.stderr)
    recording = args.format == "recording" or (args.format == "auto" and
                                               is_recording(args.input))
    if recording:
        if args.gnss_outage:
            print("companion replay: --gnss-outage does not apply to a recording (it replays "
                  "exactly what was recorded)", file=sys.stderr)
            return 2
        return _replay_recording(args)
    bar = ProgressBar(f"reading {args.input.name}")
    try:
        data = read_log(args.input, args.format, args.gnss, cfg.link.geoid_undulation_m,
                        args.imu_instance, progress=bar)
    except (LogError, OSError) as exc:
        bar.close()
        print(f"companion replay: {exc}", file=sys.stderr)
        return 1
    bar.close()
    if args.speed is not None:
        from companion.logs.csvpair import read_speed_csv

        try:
            data.speed = read_speed_csv(args.speed, data.issues)
        except (LogError, OSError) as exc:
            print(f"companion replay: {exc}", file=sys.stderr)
            return 1
    for issue in data.issues:
        print(f"companion replay: {data.path}: {issue}", file=sys.stderr)
    if args.reference is not None:
        try:
            data.reference = Estimates.read_csv(args.reference).to_reference(args.reference.name)
        except (OSError, ValueError) as exc:
            print(f"companion replay: reference: {exc}", file=sys.stderr)
            return 2
    print(f"companion replay: {data.summary()}", file=sys.stderr)
    data.gnss, withheld = cut_gnss(data.gnss, args.gnss_outage)
    if not data.imu:
        print("companion replay: nothing usable: no IMU samples", file=sys.stderr)
        return 1
    init_cfg = cfg.init if args.init is None else replace(cfg.init, mode=args.init)
    init_cfg = choose_init(data, init_cfg)
    problem = start_problem(data, init_cfg)
    if problem:
        print(f"companion replay: cannot start the filter: {problem}", file=sys.stderr)
        if args.report is not None:
            write_report(args.report, data, run_replay(data, cfg.nav, init_cfg, 1e9), None,
                         init_cfg.mode)
        return 3
    bar = ProgressBar("replaying")
    result = run_replay(data, cfg.nav, init_cfg, every_s=1.0 / args.rate_hz,
                        realtime=args.realtime, progress=bar)
    bar.close()
    if args.gnss_outage:
        from companion.replay.outage import outage_results

        result.outages = outage_results(result.estimates, args.gnss_outage, withheld)
        for outage in result.outages:
            print(f"companion replay: {outage.line()}", file=sys.stderr)
    return _finish(args, data, result, init_cfg.mode, "the filter never started")


def _finish(args: argparse.Namespace, data: object, result: object, mode: str,
            no_estimates: str) -> int:
    """Compare with the reference, write the report and CSV, print the outcome: the same for a
    log and a recording; ``no_estimates`` says why an empty result is empty (exit 3)."""
    from companion.replay.compare import compare
    from companion.replay.report import write_report

    comparison = compare(result.estimates, data.reference) if data.reference else None
    if args.report is not None:
        write_report(args.report, data, result, comparison, mode)
    if len(result.estimates) == 0:
        print(f"companion replay: {no_estimates}: {result.status}", file=sys.stderr)
        return 3
    if args.out is not None:
        result.estimates.write_csv(args.out)
    _print_outcome(result, comparison)
    imu = getattr(data, "imu", None)
    if imu:
        import numpy as np

        from companion.replay.coverage import coverage_problem

        problem = coverage_problem(np.array([s.t_s for s in imu]),
                                   result.estimates.col("t_s"), 1.0 / args.rate_hz,
                                   result.status)
        if problem:
            print(f"companion replay: INCOMPLETE: {problem}", file=sys.stderr)
            return EXIT_INCOMPLETE
    return 0


def _print_outcome(result: object, comparison: object) -> None:
    from companion.replay.compare import summarize

    print(f"companion replay: {len(result.estimates)} estimates from t={result.start_t_s:.3f} s "
          f"(start: {result.started_how}), {result.speed_x_realtime:.0f}x real time",
          file=sys.stderr)
    print(f"companion replay: status: {result.status}", file=sys.stderr)
    if comparison is not None and len(comparison):
        s = summarize(comparison)
        print(f"companion replay: vs {comparison.source}: horizontal RMS {s['h_rms_m']:.3f} m, "
              f"vertical RMS {s['v_rms_m']:.3f} m, velocity RMS {s['vel_rms_mps']:.3f} m/s, "
              f"roll/pitch/yaw RMS {s['roll_rms_deg']:.2f}/{s['pitch_rms_deg']:.2f}/"
              f"{s['yaw_rms_deg']:.2f} deg over {s['epochs']} epochs", file=sys.stderr)


def _replay_recording(args: argparse.Namespace) -> int:
    """A recording replays exactly (vision, resets and all), compared with its own estimates."""
    from companion.recorder.format import FormatError
    from companion.replay.recording_log import read_recording_log
    from companion.replay.runner import replay_recorded

    try:
        data = read_recording_log(args.input)
        result = replay_recorded(str(args.input), data)
    except (FormatError, OSError, ValueError) as exc:
        print(f"companion replay: {args.input}: {exc}", file=sys.stderr)
        return 1
    for issue in data.issues:
        print(f"companion replay: {data.path}: {issue}", file=sys.stderr)
    print(f"companion replay: {data.summary()}", file=sys.stderr)
    return _finish(args, data, result, "recorded", "no estimate replayed")
