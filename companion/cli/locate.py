"""``companion locate``: one camera frame in, one scene-matching fix (or a reason) out.

Exit status: 0 with a fix, 1 when the matcher gives no fix (the reason is printed), 2 for
unusable arguments or files. Write negative values with ``=``: ``--attitude=-1.5,2,90``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "locate", help="match one camera frame against a map",
        description=__doc__.splitlines()[0], epilog=" ".join(__doc__.splitlines()[2:]),
    )
    p.add_argument("image", help="frame image file (any format OpenCV reads)")
    p.add_argument("--map", required=True, help="GeoTIFF or tile folder (maps/naip2020)")
    p.add_argument("--camera", required=True, help="OpenCV calibration YAML/XML")
    p.add_argument("--height-agl", required=True, type=float, metavar="M",
                   help="camera height above the ground, m")
    p.add_argument("--attitude", required=True, metavar="ROLL,PITCH,YAW",
                   help="INS body attitude, degrees (yaw from true north)")
    p.add_argument("--prior", required=True, metavar="LAT,LON,SIGMA_M",
                   help="prior position (WGS-84 degrees) and its 1-sigma horizontal error, m")
    p.add_argument("--attitude-sigma", type=float, default=0.2, metavar="DEG",
                   help="1-sigma roll/pitch error of the attitude, added to the fix covariance")
    p.add_argument("--time", type=float, default=0.0, help="frame capture time t_s")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{what} needs {n} comma-separated numbers, got {text!r}")
    return vals


def run(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from companion.types import Frame
    from companion.vision.camera import load_calibration
    from companion.vision.config import MatcherConfig
    from companion.vision.mapstore import MapStore
    from companion.vision.matcher import SceneMatcher

    try:
        roll, pitch, yaw = (math.radians(v) for v in _floats(args.attitude, 3, "--attitude"))
        lat, lon, sigma_m = _floats(args.prior, 3, "--prior")
        if sigma_m <= 0:
            raise ValueError("--prior sigma must be > 0")
        camera = load_calibration(args.camera)
        store = MapStore.open(args.map)
        image = cv2.imread(args.image, cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"cannot read image {args.image}")
        config = MatcherConfig(attitude_sigma_deg=args.attitude_sigma)
    except (OSError, ValueError) as exc:
        print(f"companion locate: {exc}", file=sys.stderr)
        return 2
    fix = SceneMatcher(store, camera, config).match(
        Frame(args.time, image), (roll, pitch, yaw), args.height_agl, lat, lon,
        np.eye(2) * sigma_m**2,
    )
    out = {
        "ok": fix.ok,
        "lat_deg": fix.lat_deg if fix.ok else None,
        "lon_deg": fix.lon_deg if fix.ok else None,
        "heading_deg": math.degrees(fix.heading_rad) % 360.0 if fix.ok else None,
        "sigma_n_m": math.sqrt(fix.cov_neh[0, 0]) if fix.ok else None,
        "sigma_e_m": math.sqrt(fix.cov_neh[1, 1]) if fix.ok else None,
        "sigma_heading_deg": math.degrees(math.sqrt(fix.cov_neh[2, 2])) if fix.ok else None,
        "quality": fix.quality,
        "inliers": fix.inliers,
        "ms": fix.ms,
        "reason": fix.reason,
    }
    if args.json:
        print(json.dumps(out))
    elif fix.ok:
        print(f"fix {out['lat_deg']:.7f} {out['lon_deg']:.7f} heading {out['heading_deg']:.2f} deg"
              f" sigma N/E {out['sigma_n_m']:.1f}/{out['sigma_e_m']:.1f} m heading "
              f"{out['sigma_heading_deg']:.2f} deg quality {fix.quality:.2f} ({fix.ms:.0f} ms)")
    else:
        print(f"no fix: {fix.reason} ({fix.ms:.0f} ms)")
    return 0 if fix.ok else 1
