"""``companion sim``: the SITL loopback flight over the sample map, scored against truth.

Exit status: 0 flown and scored; 2 unusable arguments or missing files; 4 flown, but the machine
could not keep up with ``--speedup`` (IMU received below half its nominal rate, or no position
sent: the figures do not describe the service; a warning says so); 128 + the signal's number
(130 SIGINT, 143 SIGTERM, 129 SIGHUP) when a signal stopped the flight early: the summary of
the part flown is still printed (and written with ``--json``), marked partial.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from pathlib import Path

from companion.cli.paths import output_problem
from companion.cli.run import add_telemetry_options

# (key, label, format) of the summary table
ROWS = (
    ("dialect", "autopilot dialect", "{}"),
    ("imu_message", "IMU message used", "{}"),
    ("duration_s", "flight (sim s)", "{:.0f}"),
    ("wall_s", "wall time (s)", "{:.1f}"),
    ("imu_rate_hz", "IMU rate received (Hz)", "{:.0f}"),
    ("vpe_sent", "VISION_POSITION_ESTIMATE sent", "{}"),
    ("vpe_received", "  received by the autopilot", "{}"),
    ("vision_fixes_accepted", "vision fixes fused", "{}"),
    ("vision_fixes_rejected", "vision fixes refused by the gate", "{}"),
    ("vision_no_fix", "frames without a fix", "{}"),
    ("vision_fix_median_err_m", "vision fix median error (m)", "{:.1f}"),
    ("vision_ground_point_median_err_m", "  its ground point (what is fused) (m)", "{:.1f}"),
    ("pos_rms_m", "horizontal position RMS (m)", "{:.2f}"),
    ("pos_max_m", "horizontal position max (m)", "{:.2f}"),
    ("vpe_axes_within_3sigma", "VPE N/E/D errors inside 3 sigma ArduPilot reads", "{:.1%}"),
    ("state_axes_within_3sigma", "  the filter's own N/E/D inside its 3 sigma", "{:.1%}"),
    ("denied_pos_rms_m", "GNSS denied: position RMS (m)", "{:.2f}"),
    ("denied_pos_rms_without_vision_m", "  same inputs without vision (m)", "{:.2f}"),
    ("spoof_detected_s", "spoofing flagged after (s)", "{:.1f}"),
    ("spoof_false_alarms", "spoofing false alarms", "{}"),
    ("vel_rms_mps", "velocity RMS (m/s)", "{:.3f}"),
    ("att_rms_deg", "attitude RMS (deg)", "{:.2f}"),
    ("resets", "filter resets (reset_counter bumps)", "{}"),
    ("vision_repositions", "  of which repositioned on the map", "{}"),
    ("telemetry_published", "MQTT messages published", "{}"),
    ("recording", "recording (companion replay it)", "{}"),
    ("stopped_by", "PARTIAL: flight stopped early by", "{}"),
)

# rows shown only with --mqtt / --record / after a signal
OPTIONAL = ("telemetry_published", "recording", "stopped_by")
EXIT_TOO_SLOW = 4
# a real autopilot SITL flying (--autopilot ardupilot:PATH / px4:PATH): its own estimate vs truth
SITL_ROWS = (
    ("autopilot", "autopilot", "{}"),
    ("mission_path_m", "mission path (m)", "{:.0f}"),
    ("agl_m", "height above ground (m)", "{:.0f}"),
    ("autopilot_pos_rms_m", "autopilot position RMS (m)", "{:.2f}"),
    ("autopilot_pos_max_m", "autopilot position max (m)", "{:.2f}"),
    ("autopilot_denied_pos_rms_m", "  GNSS denied: RMS (m)", "{:.2f}"),
    ("autopilot_denied_pos_max_m", "  GNSS denied: max (m)", "{:.2f}"),
    ("autopilot_spoof_pos_max_m", "  GNSS spoofed: max (m)", "{:.2f}"),
    ("tilt_rms_deg", "companion's tilt error vs truth, RMS (deg)", "{:.2f}"),
    ("denied_tilt_rms_deg", "  GNSS denied (deg)", "{:.2f}"),
    ("landing_error_m", "landing from the planned point (m)", "{:.2f}"),
    ("landing_stop_error_m", "  at rest (a plane rolls on) (m)", "{:.2f}"),
    ("ekf_source_switches", "EKF source set (s after the leg began, verdict)", "{}"),
)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim", help="SITL loopback: simulated autopilot + camera, the service, scored vs truth",
        description=__doc__.splitlines()[0],
        epilog=" ".join(__doc__.split("\n\n", 1)[1].split()))
    p.add_argument("--duration", type=float, default=240.0, metavar="S",
                   help="flight length in sim seconds (default 240)")
    p.add_argument("--speedup", type=float, default=None, metavar="K",
                   help="sim seconds per wall second (default 4; a real --autopilot: 1 only)")
    p.add_argument("--dialect", choices=("ardupilot", "px4"), default="ardupilot")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--imu-rate", type=float, default=200.0, metavar="HZ")
    p.add_argument("--no-camera", action="store_true", help="fly without the simulated camera")
    p.add_argument("--autopilot", default="builtin", metavar="SPEC",
                   help="builtin (the simulated autopilot), or a real SITL flying the jammed "
                   "and spoofed mission: ardupilot:PATH-TO-arducopter or PATH-TO-arduplane, "
                   "px4:PATH-TO-px4 (SIH quad; PATH empty: $COMPANION_ARDUCOPTER / "
                   "$COMPANION_PX4 or ../shared/sitl); real time, see docs/sitl.md")
    p.add_argument("--json", metavar="PATH", help="write the summary as JSON")
    add_telemetry_options(p)
    p.set_defaults(func=handler)


def _fmt(value: object, fmt: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if isinstance(value, list):  # ekf_source_switches
        return ", ".join(f"{s['source_set']} at {s['t_s']:.0f} s ({s['gnss']}, "
                         f"+{s['after_verdict_s']:.1f} s)" for s in value) or "none"
    return fmt.format(value)


def handler(args: argparse.Namespace) -> int:
    from companion.config import ConfigError
    from companion.loopback.flight import LoopbackPlan, run_loopback
    from companion.loopback.sitl_flight import AutopilotSpec
    from companion.service.config import LoggingConfig, ServiceConfig, mqtt_config
    from companion.service.logsetup import configure_logging

    speedup = 4.0 if args.speedup is None else args.speedup
    if not (args.duration > 0 and speedup > 0 and args.imu_rate > 0):
        print("companion sim: --duration, --speedup and --imu-rate must be > 0", file=sys.stderr)
        return 2
    problem = output_problem(Path(args.json)) if args.json else None
    if problem:
        print(f"companion sim: --json: {problem}", file=sys.stderr)
        return 2
    try:
        mqtt = mqtt_config(ServiceConfig(), args.mqtt) if args.mqtt else None
    except ConfigError as exc:
        print(f"companion sim: {exc}", file=sys.stderr)
        return 2
    try:
        autopilot = AutopilotSpec.parse(args.autopilot)
    except ValueError as exc:
        print(f"companion sim: {exc}", file=sys.stderr)
        return 2
    configure_logging(LoggingConfig(level="warning"), args.verbose)
    if autopilot.kind != "builtin":
        return _real_autopilot(args, autopilot)
    plan = LoopbackPlan(duration_s=args.duration, speedup=speedup, dialect=args.dialect,
                        seed=args.seed, imu_rate_hz=args.imu_rate, camera=not args.no_camera)
    try:
        result = run_loopback(plan, sys.stderr, mqtt=mqtt, record_dir=args.record,
                              handle_signals=True)
    except FileNotFoundError as exc:
        print(f"companion sim: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C while the flight was being prepared: nothing flown
        print("companion sim: interrupted before the flight started", file=sys.stderr)
        return 128 + signal.SIGINT.value
    _report(result, ROWS, args.json)
    if result.get("stopped_by"):
        print(f"companion sim: stopped by {result['stopped_by']} after "
              f"{result['duration_s']:.0f} s of {args.duration:.0f}: partial summary",
              file=sys.stderr)
        return 128 + signal.Signals[result["stopped_by"]].value
    if result["pace_problem"]:
        print(f"companion sim: WARNING: {result['pace_problem']}", file=sys.stderr)
        return EXIT_TOO_SLOW
    return 0


def _real_autopilot(args: argparse.Namespace, autopilot: object) -> int:
    """The mission on a real SITL (``companion.loopback.sitl_flight``)."""
    from companion.loopback.gcs import SitlTimeout
    from companion.loopback.sitl import SitlUnavailable
    from companion.loopback.sitl_flight import SitlPlan, run_sitl_flight

    if args.speedup not in (None, 1.0) or args.mqtt:
        print("companion sim: --autopilot flies in real time without --speedup or --mqtt",
              file=sys.stderr)
        return 2
    plan = SitlPlan(autopilot, camera=not args.no_camera, seed=args.seed,
                    record_dir=args.record)
    # SIGTERM unwinds like Ctrl-C, so the SITL's process group and the renderer are stopped
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    try:
        result = run_sitl_flight(plan, sys.stderr)
    except SitlUnavailable as exc:
        print(f"companion sim: {exc}", file=sys.stderr)
        return 2
    except SitlTimeout as exc:  # before the mission began
        print(f"companion sim: the flight failed: {exc}", file=sys.stderr)
        return 1
    _report(result, SITL_ROWS + ROWS, args.json)
    if result["mission_failure"]:
        print(f"companion sim: the mission failed: {result['mission_failure']}", file=sys.stderr)
        return 1
    return 0


def _report(result: dict, rows: tuple, json_path: str | None) -> None:
    """The summary table on stdout and, with ``json_path``, as JSON."""
    width = max(len(label) for _, label, _ in rows)
    for key, label, fmt in rows:
        if key in OPTIONAL and key not in result:
            continue
        print(f"{label:<{width}}  {_fmt(result.get(key), fmt)}")
    sys.stdout.flush()
    if json_path:
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                 for k, v in result.items()}
        with open(json_path, "w") as fh:
            json.dump(clean, fh, indent=2)
