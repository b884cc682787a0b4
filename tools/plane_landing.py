#!/usr/bin/env python3
"""ArduPlane's landing alone, on real ArduPlane SITL: the mission's landing
(``companion.loopback.sitl_plane.landing_items``: down in circles 1.1 km south of home to 40 m,
the final approach from 600 m out, NAV_LAND on home heading north) straight after the takeoff,
with the mission's ArduPlane parameters (``sitl_flight.ARDUPLANE``) plus the ones under test.

No companion and no attack: EKF3 on GNSS alone (source set 1; ``VISO_TYPE 0`` and no
ExternalNav source, or ArduPlane will not arm without a vision stream), so what it measures is
the landing's geometry, in about two minutes instead of the mission's eight and a half.
Prints ArduPlane's landing texts (glide slope, flare) and where the wheels touched and where
the plane came to rest from the planned point, along the approach (north, + past the point)
and across it (east)::

    PYTHONPATH=. python tools/plane_landing.py [--param NAME=VALUE ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from companion.loopback.autopilot import free_udp_port
from companion.loopback.gcs import Gcs, connect_tcp, error_m
from companion.loopback.sitl import ardupilot_argv, binary, free_ardupilot_instance, started
from companion.loopback.sitl_flight import ARDUPLANE
from companion.loopback.sitl_mission import HOME_AMSL_M, armed
from companion.loopback.sitl_plane import (
    PLANE_AUTO,
    PLANE_MISSION,
    SIM_TOUCHDOWN,
    landing_items,
    takeoff_items,
    touchdown_and_rest,
)
from companion.mavlink._pymavlink import mavlink
from companion.nav.earth import offset_ne_m

# GNSS alone: no ExternalNav in any source set, so no vision stream is needed to arm
GNSS_ONLY = {"VISO_TYPE": 0, "EK3_SRC2_POSXY": 0}
LANDING_TEXTS = ("Landing", "Flare", "SIM Hit ground", "Distance from LAND")
TIMEOUT_S = 420.0


def parse_param(text: str) -> tuple[str, float]:
    name, sep, value = text.partition("=")
    if not sep:
        raise argparse.ArgumentTypeError(f"{text!r}: expected NAME=VALUE")
    return name.strip().upper(), float(value)


def from_point_ne_m(point: tuple[float, float] | None) -> list[float] | None:
    """(north, east) m of ``point`` from the planned landing point."""
    if point is None:
        return None
    land = PLANE_MISSION.point(PLANE_MISSION.legs_ne_m[-1])
    return [round(float(v), 1) for v in offset_ne_m(*point, *land, 0.0)]


def fly_landing(gcs: Gcs) -> dict[str, Any]:
    """Takeoff, then the mission's landing; where it touched and where it rested."""
    gcs.wait("ArduPilot's HEARTBEAT", lambda: gcs.get("HEARTBEAT") is not None, 30.0)
    for msg_id in (mavlink.MAVLINK_MSG_ID_SIMSTATE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
        gcs.stream(msg_id, 25.0)
    gcs.wait("EKF3 using GPS", lambda: gcs.said("is using GPS") is not None, 90.0)
    gcs.wait("EKF3 settled", lambda: error_m(gcs) < 2.0, 60.0)
    gcs.upload_mission([*takeoff_items(PLANE_MISSION), *landing_items(PLANE_MISSION)])
    gcs.arm()
    gcs.set_mode(PLANE_AUTO)
    t0_s = time.monotonic()
    gcs.wait("the touchdown", lambda: gcs.said(SIM_TOUCHDOWN, after_s=t0_s) is not None
             or not armed(gcs), TIMEOUT_S)
    touchdown, rest = touchdown_and_rest(gcs, t0_s, lambda: time.sleep(0.2))
    flare_s, hit_s = gcs.said("Flare", after_s=t0_s), gcs.said(SIM_TOUCHDOWN, after_s=t0_s)
    texts = [text for t, text in gcs.texts if t > t0_s and text.startswith(LANDING_TEXTS)]
    touchdown_ne_m, rest_ne_m = from_point_ne_m(touchdown), from_point_ne_m(rest)
    return {
        "texts": texts,
        "flare_to_touchdown_s": (round(hit_s - flare_s, 2)
                                 if flare_s is not None and hit_s is not None else None),
        "touchdown_ne_m": touchdown_ne_m,
        "rest_ne_m": rest_ne_m,
        "touchdown_m": round(math.hypot(*touchdown_ne_m), 1) if touchdown_ne_m else None,
        "rest_m": round(math.hypot(*rest_ne_m), 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--param", action="append", type=parse_param, default=[],
                    help="an ArduPlane parameter for this landing, NAME=VALUE (repeatable)")
    ap.add_argument("--arduplane", default=None,
                    help="the binary (default: $COMPANION_ARDUPLANE, else ../shared/sitl)")
    ap.add_argument("--json", default=None, help="write the result there")
    args = ap.parse_args(argv)
    params = {**ARDUPLANE.params, **GNSS_ONLY, **dict(args.param)}
    sitl = binary(ARDUPLANE.env_var, ARDUPLANE.shared_relpath, args.arduplane)
    home = f"{PLANE_MISSION.home_lat_deg},{PLANE_MISSION.home_lon_deg},{HOME_AMSL_M},0"
    with tempfile.TemporaryDirectory(prefix="plane-landing-") as work:
        instance = free_ardupilot_instance()
        argv_sitl = ardupilot_argv(sitl, ARDUPLANE.model, ARDUPLANE.parm_name, params,
                                   Path(work), instance, home,
                                   f"udpclient:127.0.0.1:{free_udp_port()}")
        with started(argv_sitl, Path(work)):
            gcs = connect_tcp(5760 + 10 * instance)
            try:
                result = fly_landing(gcs)
            finally:
                gcs.close()
    result = {"params": dict(args.param), **result}
    print(json.dumps(result, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
