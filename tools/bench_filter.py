"""Throughput and memory of mechanization + filter: a 1-hour 200 Hz flight with 5 Hz GNSS.

The IMU stream is generated one second at a time (perfect IMU of a straight, level,
constant-velocity flight from a closed-form truth, plus Table 1 noise and biases), so
nothing of the hour is kept in memory; only the filter calls are timed, by this process's
CPU time (the machine is shared, wall time is also printed). RSS is sampled every
simulated minute to show it stays flat.

    python tools/bench_filter.py [--minutes 60] [--json PATH] [--profile]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # one core, as on a busy companion
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import cProfile
import json
import math
import pstats
import resource
import time

import numpy as np

from companion.nav import earth
from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.filter import NavFilter
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_quat, quat_to_dcm
from companion.types import GnssFix, ImuSample

IMU_HZ, GNSS_HZ = 200, 5
LAT0, LON0, H0 = math.radians(50.45), math.radians(30.52), 300.0
VEL = np.array([15.0, 5.0, 0.0])
YAW = math.atan2(VEL[1], VEL[0])


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def run(minutes: float, params: NavParams, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    dt = 1.0 / IMU_HZ
    q = euler_to_quat(0.0, 0.0, YAW)
    c_bn = quat_to_dcm(q).T
    ba = rng.normal(0.0, math.sqrt(params.accel_bias_var_m2ps4), 3)
    bg = rng.normal(0.0, math.sqrt(params.gyro_bias_var_rad2ps2), 3)
    sa, sg = math.sqrt(params.accel_noise_psd / dt), math.sqrt(params.gyro_noise_psd / dt)
    sig_pos = np.sqrt(params.gnss_pos_var_ned_m2)
    sig_vel = math.sqrt(params.gnss_vel_var_m2ps2)
    f = NavFilter(params)
    f.initialize(0.0, LAT0, LON0, H0, VEL, q)
    lat, lon, h = LAT0, LON0, H0
    busy_s = cpu_s = 0.0
    n_imu = 0
    rss = [rss_mb()]
    seconds = round(minutes * 60)
    for sec in range(seconds):
        # perfect IMU for this second (Groves 5.54 inverted at the block's position)
        w_ie = earth.earth_rate_ned_radps(lat)
        w_in = w_ie + earth.transport_rate_ned_radps(lat, h, VEL)
        f_n = -earth.gravity_ned_mps2(lat, h) + np.cross(w_in + w_ie, VEL)
        acc = c_bn @ f_n + ba + rng.normal(0.0, sa, (IMU_HZ, 3))
        gyr = c_bn @ w_in + bg + rng.normal(0.0, sg, (IMU_HZ, 3))
        imu = [ImuSample(sec + (k + 1) * dt, acc[k], gyr[k], dt) for k in range(IMU_HZ)]
        r_n, r_e = earth.radii_m(lat)
        dlat, dlon = VEL[0] / (r_n + h), VEL[1] / ((r_e + h) * math.cos(lat))
        fixes = {}
        for j in range(1, GNSS_HZ + 1):
            frac = j / GNSS_HZ
            e = rng.normal(0.0, sig_pos)
            fixes[j * (IMU_HZ // GNSS_HZ) - 1] = GnssFix(
                sec + frac,
                math.degrees(lat + dlat * frac + e[0] / (r_n + h)),
                math.degrees(lon + dlon * frac + e[1] / ((r_e + h) * math.cos(lat))),
                h - e[2], VEL + rng.normal(0.0, sig_vel, 3))
        t0, c0 = time.perf_counter(), time.process_time()
        for k, sample in enumerate(imu):
            f.predict(sample)
            fix = fixes.get(k)
            if fix is not None:
                f.update_gnss(fix)
        busy_s += time.perf_counter() - t0
        cpu_s += time.process_time() - c0
        n_imu += IMU_HZ
        lat, lon = lat + dlat, lon + dlon
        if (sec + 1) % 60 == 0:
            rss.append(rss_mb())
    s = f.state()
    err = geodetic_offset_ned_m(math.radians(s.lat_deg), math.radians(s.lon_deg), s.height_m,
                                (lat, lon, h))
    return {
        "imu_samples_per_s": n_imu / cpu_s,  # CPU time of this process: the one-core cost
        "imu_samples_per_s_wall": n_imu / busy_s,  # includes waiting for the shared cores
        "us_per_imu_sample_incl_gnss": 1e6 * cpu_s / n_imu,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3,
        "rss_mb_per_minute": [round(x, 1) for x in rss],
        "imu_samples": n_imu,
        "gnss_fixes": n_imu // (IMU_HZ // GNSS_HZ),
        "cov_interval_s": params.cov_interval_s,
        "final_pos_error_m": [round(float(x), 2) for x in err],
        "counters": f.counters,
        "integrity": f.integrity.status,
        "integrity_flags": f.integrity.flags,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=60.0)
    ap.add_argument("--cov-interval", type=float, default=None,
                    help="override NavParams.cov_interval_s")
    ap.add_argument("--json", type=str, default=None)
    ap.add_argument("--profile", action="store_true", help="cProfile the run, print top 15")
    a = ap.parse_args()
    params = NavParams() if a.cov_interval is None else NavParams(cov_interval_s=a.cov_interval)
    if a.profile:
        prof = cProfile.Profile()
        res = prof.runcall(run, a.minutes, params)
        pstats.Stats(prof).sort_stats("tottime").print_stats(15)
    else:
        res = run(a.minutes, params)
    print(f"{'quantity':32s} value   (one core; machine shared, timings noisy)")
    for key in ("imu_samples_per_s", "imu_samples_per_s_wall", "us_per_imu_sample_incl_gnss",
                "peak_rss_mb", "imu_samples", "gnss_fixes", "cov_interval_s",
                "final_pos_error_m", "integrity", "integrity_flags"):
        v = res[key]
        print(f"{key:32s} {v:.4g}" if isinstance(v, float) else f"{key:32s} {v}")
    print(f"{'rss_mb_per_minute':32s} {res['rss_mb_per_minute']}")
    print(f"{'counters':32s} {res['counters']}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(res, fh, indent=2)


if __name__ == "__main__":
    main()
