#!/usr/bin/env python3
"""How much of the loopback flight's position error is the matcher, and how much the INS tilt.

Flies ``companion sim``'s default flight once (the real service over UDP), then replays the
service's recorded pipeline inputs offline through the same ``Pipeline`` with the vision fixes
replaced:

* ``recorded``: the matcher's own fixes (the live run, replayed);
* ``ideal ground point``: each fix's ground point on the optical axis made exact (truth), at the
  same epochs with the same covariance: a perfect matcher. The filter still predicts the ground
  point from its own attitude, so a tilt error still moves the solution by height x tilt;
* ``ideal, 10 Hz``: the same at five times the frame rate;
* ``ideal, attitude-free``: the true camera position fused with no line of sight, as if the
  filter's attitude were exact: what the flight would give without the tilt coupling;
* ``no vision``: INS and GNSS alone.

If ``recorded`` is close to ``ideal ground point`` the matcher is not what limits the flight; the
gap to ``attitude-free`` is the price of tilt (Table 1's gyro drift integrated between fixes,
times the height above ground). Prints a table; ``--json PATH`` writes it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Iterable, Iterator
from dataclasses import replace

import numpy as np

from companion.core.pipeline import PipelineOptions
from companion.loopback.flight import (
    GROUND_HEIGHT_M,
    LoopbackPlan,
    LoopbackRun,
    fly_loopback,
    in_window,
    offline_errors,
    recorded_inputs,
    rms,
)
from companion.types import Event, VisionFix

FIX_LATENCY_S = 0.1  # a synthetic fix is delivered this long after its capture


def ideal_fix(run: LoopbackRun, like: VisionFix, t_s: float, line_of_sight: bool
              ) -> VisionFix | None:
    """A perfect fix at companion time ``t_s``: the true camera position and heading, with the
    true line of sight to flat ground (or none); the covariance is ``like``'s."""
    pose = run.truth.pose_at(t_s - run.t0_s)
    if pose is None:
        return None
    lat_deg, lon_deg, _, euler = pose
    fix = replace(like, t_s=t_s, lat_deg=lat_deg, lon_deg=lon_deg, heading_rad=float(euler[2]))
    if not line_of_sight:
        fix.los_ned_m = np.full(3, np.nan)
        return fix
    fix.los_ned_m = run.truth.line_of_sight_ned_m(t_s - run.t0_s, like.los_body, GROUND_HEIGHT_M)
    fix.ground_height_m = GROUND_HEIGHT_M
    return fix


def with_fixes(run: LoopbackRun, mode: str, rate_hz: float | None = None) -> Iterator[Event]:
    """The recorded inputs with each ok vision fix replaced (``mode``: recorded, ground, free,
    none); ``rate_hz`` replaces them by synthetic fixes at that rate instead."""
    events = recorded_inputs(run.service)
    template = next(e.payload for e in events if e.kind == "vision" and e.payload.ok)
    due: list[float] = []
    if rate_hz is not None:
        t_imu = [e.payload.t_s for e in events if e.kind == "imu"]
        due = list(np.arange(t_imu[0] + 1.0, t_imu[-1], 1.0 / rate_hz))[::-1]
    for ev in events:
        if ev.kind == "vision" and ev.payload.ok:
            if mode == "recorded":
                yield ev
            elif mode != "none" and rate_hz is None:
                fix = ideal_fix(run, ev.payload, ev.payload.t_s, mode == "ground")
                if fix is not None:
                    yield Event("vision", fix)
            continue
        yield ev
        if ev.kind == "imu":
            while due and due[-1] + FIX_LATENCY_S <= ev.payload.t_s:
                fix = ideal_fix(run, template, due.pop(), mode == "ground")
                if fix is not None:
                    yield Event("vision", fix)


def score(run: LoopbackRun, plan: LoopbackPlan, events: Iterable[Event]) -> dict[str, float]:
    cfg = run.service.cfg
    t, e = offline_errors(run.service, run.truth, run.t0_s, events,
                          PipelineOptions(diverged_sigma_m=cfg.health.diverged_sigma_m))
    return {"pos_rms_m": rms(e), "denied_pos_rms_m": rms(e[in_window(t, plan.denied_s)]),
            "spoof_pos_rms_m": rms(e[in_window(t, plan.spoof_s)]),
            "pos_max_m": float(np.nanmax(e))}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--dialect", choices=("ardupilot", "px4"), default="ardupilot")
    ap.add_argument("--agl", type=float, default=LoopbackPlan.agl_m, help="height above ground")
    ap.add_argument("--json", help="write the table as JSON")
    args = ap.parse_args(argv)
    plan = LoopbackPlan(seed=args.seed, dialect=args.dialect, agl_m=args.agl)
    run = fly_loopback(plan, progress_stream=None)
    cases = {"recorded": ("recorded", None), "ideal ground point": ("ground", None),
             "ideal ground point, 10 Hz": ("ground", 10.0),
             "ideal, attitude-free": ("free", None), "no vision": ("none", None)}
    table = {name: score(run, plan, with_fixes(run, mode, rate))
             for name, (mode, rate) in cases.items()}
    table["live (companion sim)"] = {k: run.result[k] for k in ("pos_rms_m", "denied_pos_rms_m",
                                                                "pos_max_m")}
    print(f"loopback flight, seed {plan.seed}, {plan.dialect}, {plan.agl_m:.0f} m above ground, "
          f"denied {plan.denied_s}, spoofed {plan.spoof_s}")
    # a loaded machine starves the live flight (IMU gaps, resets): its fixes, and every row
    # replayed from its inputs, are then not this flight's figures
    degraded = {"imu_gaps": run.service.counters.get("link_imu_gap", 0),
                "resets": run.result["resets"]}
    if any(degraded.values()):
        print(f"WARNING: the live flight was degraded ({degraded}): figures not representative; "
              "re-run on a quieter machine")
    print(f"{'vision fixes':28s} {'pos RMS':>8s} {'denied':>8s} {'spoofed':>8s} {'max':>8s}")
    for name, row in table.items():
        print(f"{name:28s} {row['pos_rms_m']:8.2f} {row['denied_pos_rms_m']:8.2f} "
              f"{row.get('spoof_pos_rms_m', math.nan):8.2f} {row['pos_max_m']:8.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seed": plan.seed, "dialect": plan.dialect, "agl_m": plan.agl_m,
                       "degraded": degraded, "cases": table}, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
