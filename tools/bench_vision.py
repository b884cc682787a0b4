"""Scene-matching benchmark: cross-year synthetic frames and real drone photos.

    python tools/bench_vision.py [--frames N] [--negatives N] [--seed S] [--json PATH]

Synthetic: frames rendered (``companion.sim.camera``) from the NAIP 2009, 2014 and 2017 images
in ``../shared/data/naip`` with seeded photometric change, matched against the shipped 2020 map
(``maps/naip2020``) at 600-1200 m above ground, random headings, tilt up to 10 deg, INS attitude
errors (roll/pitch +/-0.25 deg, yaw +/-2 deg), height error +/-1 % and prior errors up to 100 m
(prior sigma 40 m). ``--negatives`` frames are matched with a prior 0.6-1.5 km from the truth
(the true place is outside the search window): any fix accepted there is a false fix.
Real: the Brighton Beach photos against their 10 cm map, truth from ``poses.csv``, prior 5 m
off with sigma 5 m, height searched +/-20 %. OpenCV runs on one thread, so ``ms_per_frame``
(wall clock, noisy on a shared machine) and ``cpu_ms_per_frame`` are one-core figures.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from companion.nav.rotations import euler_to_dcm
from companion.sim.camera import Photometric, render_view
from companion.types import Frame
from companion.vision.camera import CameraModel, load_calibration
from companion.vision.config import MatcherConfig
from companion.vision.mapstore import MapStore
from companion.vision.matcher import SceneMatcher

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT / ".." / "shared" / "data"
YEARS = ("20090818", "20140720", "20170827")
NAIP = "m_4709963_se_14_1_{}.tif"


def _offset_latlon(store: MapStore, lat: float, lon: float, d_ne_m: np.ndarray) -> tuple:
    col, row = store.latlon_to_pixel(lat, lon)
    dpx = store.jacobian_px_per_ne(lat, lon) @ d_ne_m
    return store.pixel_to_latlon(col + dpx[0], row + dpx[1])


def _error_m(store: MapStore, lat: float, lon: float, lat_t: float, lon_t: float) -> float:
    c, r = store.latlon_to_pixel(lat, lon)
    ct, rt = store.latlon_to_pixel(lat_t, lon_t)
    ne = np.linalg.solve(store.jacobian_px_per_ne(lat_t, lon_t), [c - ct, r - rt])
    return float(np.hypot(*ne)), ne


def _summary(errors: list[float], oks: list[bool], ms: list[float]) -> dict:
    n = len(oks)
    err_ok = np.array([e for e, ok in zip(errors, oks, strict=True) if ok])
    return {
        "frames": n,
        "accepted": int(sum(oks)),
        "success_rate": float(np.sum(err_ok < 10.0) / n) if n else 0.0,
        "median_err_m": float(np.median(err_ok)) if err_ok.size else math.nan,
        "p95_err_m": float(np.percentile(err_ok, 95)) if err_ok.size else math.nan,
        "false_fix_rate": float(np.sum(err_ok > 30.0) / n) if n else 0.0,
        "ms_per_frame": float(np.mean(ms)) if ms else math.nan,
        "ms_p95": float(np.percentile(ms, 95)) if ms else math.nan,
    }


def bench_synthetic(frames_per_year: int, negatives: int, seed: int) -> dict:
    map_store = MapStore.open(ROOT / "maps" / "naip2020")
    camera = load_calibration(ROOT / "maps" / "sim_camera_640x480.yaml")
    # The matcher is told the INS attitude accuracy the bench simulates (uniform +/-0.25 deg).
    matcher = SceneMatcher(map_store, camera, MatcherConfig(attitude_sigma_deg=0.25 / math.sqrt(3)))
    photo = Photometric()
    rng = np.random.default_rng(seed)
    per_year, all_err, all_ok, all_ms, nees, hdg_err, cpu = {}, [], [], [], [], [], []
    ground_err: list[float] = []
    neg_accepted, neg_ms = 0, []
    for year in YEARS:
        source = MapStore.open(SHARED / "naip" / NAIP.format(year))
        errs, oks, mss, cpus = [], [], [], []
        n_total = frames_per_year + (negatives // len(YEARS))
        for k in range(n_total):
            negative = k >= frames_per_year
            h = rng.uniform(600.0, 1200.0)
            yaw = rng.uniform(-math.pi, math.pi)
            tilt, tilt_dir = math.radians(rng.uniform(0.0, 10.0)), rng.uniform(-math.pi, math.pi)
            roll, pitch = tilt * math.cos(tilt_dir), tilt * math.sin(tilt_dir)
            lat, lon = _random_pose(map_store, camera, rng, h, roll, pitch, yaw)
            image = render_view(source, camera, lat, lon, h, roll, pitch, yaw, photo, rng)
            if negative:
                dist, ang = rng.uniform(600.0, 1500.0), rng.uniform(0, 2 * math.pi)
            else:
                dist, ang = 100.0 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
            plat, plon = _offset_latlon(map_store, lat, lon,
                                        dist * np.array([math.cos(ang), math.sin(ang)]))
            att = (roll + math.radians(rng.uniform(-0.25, 0.25)),
                   pitch + math.radians(rng.uniform(-0.25, 0.25)),
                   yaw + math.radians(rng.uniform(-2.0, 2.0)))
            h_ins = h * (1.0 + rng.uniform(-0.01, 0.01))
            cpu0 = time.thread_time()
            fix = matcher.match(Frame(float(k), image), att, h_ins, plat, plon,
                                np.eye(2) * 40.0**2)
            cpu.append((time.thread_time() - cpu0) * 1e3)
            if negative:
                neg_ms.append(fix.ms)
                if fix.ok and _error_m(map_store, fix.lat_deg, fix.lon_deg, lat, lon)[0] > 30:
                    neg_accepted += 1
                continue
            err = math.inf
            if fix.ok:
                err, ne = _error_m(map_store, fix.lat_deg, fix.lon_deg, lat, lon)
                e3 = np.array([ne[0], ne[1], math.remainder(fix.heading_rad - yaw, math.tau)])
                if err < 30:
                    nees.append(float(e3[:2] @ np.linalg.solve(fix.cov_neh[:2, :2], e3[:2])))
                    hdg_err.append(abs(math.degrees(e3[2])))
                    # the ground point on the optical axis (what the filter fuses) against the
                    # true one: free of the INS attitude and height errors fed to the matcher
                    axis = euler_to_dcm(roll, pitch, yaw) @ camera.c_bc[:, 2]
                    ground_err.append(float(np.hypot(*(ne + fix.los_ned_m[:2]
                                                       - axis[:2] * h / axis[2]))))
            errs.append(err)
            oks.append(fix.ok)
            mss.append(fix.ms)
            cpus.append(cpu[-1])
        per_year[year[:4]] = _summary(errs, oks, mss)
        per_year[year[:4]]["cpu_ms_per_frame"] = float(np.mean(cpus))
        all_err += errs
        all_ok += oks
        all_ms += mss
    out = _summary(all_err, all_ok, all_ms)
    out["per_year"] = per_year
    out["cpu_ms_per_frame"] = float(np.mean(cpu))  # one thread's CPU time: robust to load
    out["cpu_ms_p95"] = float(np.percentile(cpu, 95))
    out["heading_err_deg_median"] = float(np.median(hdg_err)) if hdg_err else math.nan
    out["heading_err_deg_p95"] = float(np.percentile(hdg_err, 95)) if hdg_err else math.nan
    out["position_nees_mean"] = float(np.mean(nees)) if nees else math.nan  # 2.0 if consistent
    out["ground_point_median_err_m"] = float(np.median(ground_err)) if ground_err else math.nan
    out["ground_point_p95_err_m"] = (float(np.percentile(ground_err, 95)) if ground_err
                                     else math.nan)
    n_neg = (negatives // len(YEARS)) * len(YEARS)
    out["negatives"] = n_neg
    out["negative_false_fix_rate"] = neg_accepted / n_neg if n_neg else math.nan
    out["rejections"] = dict(matcher.rejections)
    return out


def _random_pose(store: MapStore, camera: CameraModel, rng, h, roll, pitch, yaw) -> tuple:
    """A camera position whose whole footprint lies on the map."""
    for _ in range(1000):
        col, row = rng.uniform(0, store.width), rng.uniform(0, store.height)
        lat, lon = store.pixel_to_latlon(col, row)
        fp_px = camera.footprint_ne(roll, pitch, yaw, h) @ store.jacobian_px_per_ne(lat, lon).T
        c, r = fp_px[:, 0] + col, fp_px[:, 1] + row
        if min(c.min(), r.min()) >= 2 and c.max() < store.width - 2 and r.max() < store.height - 2:
            return lat, lon
    raise RuntimeError("map too small for the footprint")


def bench_real(seed: int) -> dict:
    root = SHARED / "brighton"
    map_store = MapStore.open(root / "map_10cm.tif")
    camera = CameraModel(1000, 562, 585.0, 585.0, 499.5, 280.5)
    # Heights in poses.csv are above take-off, not above the ground under each photo: search
    # +/-20 % of image scale, as a caller would when its height above ground is that uncertain.
    # The map was built from the same flight's GPS-tagged photos: about 1 m georeferencing.
    matcher = SceneMatcher(map_store, camera,
                           MatcherConfig(height_search_frac=0.2, map_sigma_m=1.0))
    rng = np.random.default_rng(seed)
    rows = list(csv.DictReader((root / "poses.csv").open()))
    errs, oks, mss, frames = [], [], [], []
    for row in rows:
        image = cv2.imread(str(root / "frames" / row["filename"]), cv2.IMREAD_COLOR)
        lat, lon = float(row["lat_deg_wgs84"]), float(row["lon_deg_wgs84"])
        yaw = math.radians(float(row["image_up_heading_deg_effective"]))
        h = float(row["rel_alt_m_above_takeoff"])
        ang = rng.uniform(0, 2 * math.pi)
        plat, plon = _offset_latlon(map_store, lat, lon, 5.0 * np.array([math.cos(ang),
                                                                          math.sin(ang)]))
        fix = matcher.match(Frame(0.0, image), (0.0, 0.0, yaw), h, plat, plon, np.eye(2) * 25.0)
        err = _error_m(map_store, fix.lat_deg, fix.lon_deg, lat, lon)[0] if fix.ok else math.inf
        errs.append(err)
        oks.append(fix.ok)
        mss.append(fix.ms)
        frames.append({"file": row["filename"], "ok": fix.ok, "err_m": err, "reason": fix.reason,
                       "heading_err_deg": math.degrees(math.remainder(fix.heading_rad - yaw,
                                                                      math.tau)),
                       "sigma_m": float(np.sqrt(np.trace(fix.cov_neh[:2, :2]))),
                       "quality": fix.quality, "ms": fix.ms})
    out = _summary(errs, oks, mss)
    out["frames_detail"] = frames
    return out


def _print_table(res: dict) -> None:
    cols = ("frames", "accepted", "success_rate", "median_err_m", "p95_err_m", "false_fix_rate",
            "ms_per_frame", "ms_p95")
    print(f"{'set':<14}" + "".join(f"{c:>15}" for c in cols))
    rows = []
    if "synthetic" in res:
        rows += [("synthetic", res["synthetic"])]
        rows += [(f"  {y}", r) for y, r in res["synthetic"]["per_year"].items()]
    if "real" in res:
        rows += [("real", res["real"])]
    for name, r in rows:
        print(f"{name:<14}" + "".join(
            f"{r[c]:>15.3f}" if isinstance(r[c], float) else f"{r[c]:>15}" for c in cols))
    if "synthetic" in res:
        s = res["synthetic"]
        print(f"CPU time per frame (one thread): mean {s['cpu_ms_per_frame']:.1f} ms, "
              f"p95 {s['cpu_ms_p95']:.1f} ms (positives and negatives); per year (positives) "
              + ", ".join(f"{y} {r['cpu_ms_per_frame']:.1f} ms" for y, r in s["per_year"].items()))
        print(f"heading error median {s['heading_err_deg_median']:.2f} deg, "
              f"p95 {s['heading_err_deg_p95']:.2f} deg; position NEES mean "
              f"{s['position_nees_mean']:.2f} (2 = consistent); negatives {s['negatives']}, "
              f"false-fix rate {s['negative_false_fix_rate']:.3f}; rejections {s['rejections']}")
        print(f"ground point on the optical axis (fix + line of sight, what the filter fuses): "
              f"median error {s['ground_point_median_err_m']:.2f} m, "
              f"p95 {s['ground_point_p95_err_m']:.2f} m (the camera fix's includes the INS "
              "attitude and height errors fed to the matcher)")
    if "real" in res:
        for f in res["real"]["frames_detail"]:
            print(f"  {f['file']}: ok={f['ok']} err={f['err_m']:.2f} m heading err "
                  f"{f['heading_err_deg']:.2f} deg sigma {f['sigma_m']:.2f} m {f['reason']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60, help="synthetic frames per source year")
    ap.add_argument("--negatives", type=int, default=90, help="frames with a wrong prior")
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--json", type=Path, help="write the results as JSON")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    res = {}
    if (SHARED / "naip").is_dir():
        res["synthetic"] = bench_synthetic(args.frames, args.negatives, args.seed)
    else:
        print(f"skipping synthetic: {SHARED / 'naip'} absent", file=sys.stderr)
    if (SHARED / "brighton").is_dir():
        res["real"] = bench_real(args.seed)
    else:
        print(f"skipping real: {SHARED / 'brighton'} absent", file=sys.stderr)
    _print_table(res)
    if args.json:
        args.json.write_text(json.dumps(res, indent=1, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
