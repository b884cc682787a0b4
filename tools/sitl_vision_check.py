"""A ``companion sim --autopilot ... --record DIR`` session against the simulator's truth
written beside it (``sitl_truth.json``), per phase of the mission (climb, before the jam, jam,
between, spoof, landing):

* the vision fixes: the camera position's error (moved by height x the prior's tilt error) and
  the error of the ground point on the optical axis, which is what the filter fuses and which
  does not depend on the prior (docs/vision.md): the matcher's own accuracy;
* companion's recorded states: horizontal error, tilt error (angle between the true and the
  estimated body z axes) and the filter's own roll/pitch 1-sigma;
* the IMU against the truth (``imu_*``): the gyro's per-axis noise PSD as companion measures it
  (``companion.nav.imunoise``, median over its windows) with and without its 16 ms blocks, and
  the accelerometer's horizontal error: its specific force turned to NED by the true attitude,
  minus the truth's own (the second derivative of a quadratic fitted to the true track over each
  4 s, less gravity), the median over the phase's windows. An error there the filter's bias
  model does not allow for shows as a tilt error (it cannot tell the two apart without one).

    python tools/sitl_vision_check.py REC/SESSION [--json out.json]     # a few seconds
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from companion.loopback.sitl_flight import TRUTH_FILE
from companion.nav.earth import offset_ne_m
from companion.nav.errormodel import ATT
from companion.nav.imunoise import ImuNoiseMonitor
from companion.nav.params import NavParams
from companion.replay.recording import pipeline_events, recorded_states

Z_BODY = np.array([0.0, 0.0, 1.0])


class Truth:
    """The positions and poses of ``sitl_truth.json`` (monotonic seconds)."""

    def __init__(self, doc: dict) -> None:
        self.t_s = np.array(doc["truth_t_s"])
        self.latlon_deg = np.array(doc["truth_latlon_deg"])
        poses = np.array(doc["poses"])  # t, lat, lon, alt AMSL, roll, pitch, yaw
        self.pose_t_s, self.pose_alt_m = poses[:, 0], poses[:, 3]
        self.rot_nb = Rotation.from_euler("xyz", poses[:, 4:7])

    def latlon_at(self, t_s: float) -> np.ndarray | None:
        i = int(np.searchsorted(self.t_s, t_s))
        if i == 0 or i >= len(self.t_s):
            return None
        w = (t_s - self.t_s[i - 1]) / (self.t_s[i] - self.t_s[i - 1])
        return self.latlon_deg[i - 1] + w * (self.latlon_deg[i] - self.latlon_deg[i - 1])

    def pose_index(self, t_s: float) -> int:
        return int(np.clip(np.searchsorted(self.pose_t_s, t_s), 0, len(self.pose_t_s) - 1))


def fix_errors_m(truth: Truth, fix: object) -> tuple[float, float] | None:
    """(camera position error, ground point error) of one fix, metres."""
    camera = truth.latlon_at(fix.t_s)
    if camera is None or not math.isfinite(fix.ground_height_m):
        return None
    k = truth.pose_index(fix.t_s)
    axis_ned = truth.rot_nb[k].apply(np.asarray(fix.los_body))
    agl_m = truth.pose_alt_m[k] - fix.ground_height_m
    true_ground_ne_m = axis_ned[:2] * agl_m / axis_ned[2]
    fix_camera_ne_m = offset_ne_m(fix.lat_deg, fix.lon_deg, *camera, 0.0)
    fix_ground_ne_m = fix_camera_ne_m + np.asarray(fix.los_ned_m)[:2]
    return (float(np.hypot(*fix_camera_ne_m)),
            float(np.hypot(*(fix_ground_ne_m - true_ground_ne_m))))


ACCEL_WINDOW_S = 4.0


def gyro_psd(imu: np.ndarray, block_s: float) -> list[float] | None:
    """Median per-axis gyro PSD (rad^2/s) of companion's IMU noise monitor over ``imu`` rows
    (t, ax, ay, az, gx, gy, gz)."""
    monitor = ImuNoiseMonitor(NavParams(imu_noise_block_s=block_s, gyro_noise_psd=1e-12))
    levels = [lv.gyro_psd for row in imu
              if (lv := monitor.push(row[0], tuple(row[1:4]), tuple(row[4:7]))) is not None]
    return [float(f"{v:.2g}") for v in np.median(levels, axis=0)] if levels else None


def accel_error_mps2(truth: Truth, imu: np.ndarray) -> list[float]:
    """Horizontal IMU specific-force error against the truth per ``ACCEL_WINDOW_S`` window."""
    out = []
    lat0, lon0 = truth.latlon_deg[0]
    ne = np.array([offset_ne_m(la, lo, lat0, lon0, 0.0) for la, lo in truth.latlon_deg])
    t = imu[0, 0] if len(imu) else math.inf
    while len(imu) and t + ACCEL_WINDOW_S <= imu[-1, 0]:
        w = (truth.t_s >= t) & (truth.t_s < t + ACCEL_WINDOW_S)
        rows = imu[(imu[:, 0] >= t) & (imu[:, 0] < t + ACCEL_WINDOW_S)]
        t += ACCEL_WINDOW_S
        if w.sum() < 10 or len(rows) < 10:
            continue
        tc = float(np.mean(truth.t_s[w]))
        a_ne = [2.0 * np.polyfit(truth.t_s[w] - tc, ne[w, k], 2)[0] for k in range(2)]
        k = np.clip(np.searchsorted(truth.pose_t_s, rows[:, 0]), 0, len(truth.pose_t_s) - 1)
        f_ned = truth.rot_nb[k].apply(rows[:, 1:4]).mean(axis=0)
        out.append(float(np.hypot(f_ned[0] - a_ne[0], f_ned[1] - a_ne[1])))
    return out


def phases(mission: dict) -> dict[str, tuple[float, float]]:
    end_s = mission["landed_s"]
    jam, spoof = mission["jam_s"] + [end_s], mission["spoof_s"] + [end_s]
    out = {"climb": (mission["armed_s"], mission["first_leg_s"]),
           "before jam": (mission["first_leg_s"], jam[0]), "jam": (jam[0], jam[1])}
    if mission["spoof_s"]:
        out["between"] = (jam[1], spoof[0])
        out["spoof"] = (spoof[0], spoof[1])
    if math.isfinite(mission["land_s"]):
        out["landing"] = (mission["land_s"], end_s)
    return out


def _rms(x: list[float]) -> float | None:
    return round(float(np.sqrt(np.mean(np.square(x)))), 2) if x else None


def _median(x: list[float]) -> float | None:
    return round(float(np.median(x)), 2) if x else None


def check(session: Path) -> dict[str, dict]:
    doc = json.loads((session / TRUTH_FILE).read_text())
    truth = Truth(doc)
    events = list(pipeline_events(session))
    fixes = [e.payload for e in events if e.kind == "vision" and e.payload.ok]
    imu = np.array([(e.payload.t_s, *e.payload.accel_mps2, *e.payload.gyro_radps)
                    for e in events if e.kind == "imu"]).reshape(-1, 7)
    fix_rows = [(f.t_s, e) for f in fixes if (e := fix_errors_m(truth, f)) is not None]
    state_rows = []
    for s in recorded_states(session):
        camera = truth.latlon_at(s.t_s)
        if camera is None:
            continue
        est_nb = Rotation.from_quat(np.asarray(s.q_nb)[[1, 2, 3, 0]])
        z_true = truth.rot_nb[truth.pose_index(s.t_s)].apply(Z_BODY)
        tilt_deg = math.degrees(math.acos(float(np.clip(z_true @ est_nb.apply(Z_BODY), -1, 1))))
        sigma_deg = math.degrees(math.sqrt(max(s.cov[ATT, ATT][0, 0], s.cov[ATT, ATT][1, 1])))
        state_rows.append((s.t_s, float(np.hypot(*offset_ne_m(s.lat_deg, s.lon_deg, *camera,
                                                                0.0))), tilt_deg, sigma_deg))
    out = {}
    for name, (a, b) in phases(doc["mission"]).items():
        f = [e for t, e in fix_rows if a <= t < b]
        st = [r for r in state_rows if a <= r[0] < b]
        out[name] = {
            "fixes": len(f),
            "camera_err_median_m": _median([e[0] for e in f]),
            "ground_point_err_median_m": _median([e[1] for e in f]),
            "position_rms_m": _rms([r[1] for r in st]),
            "tilt_err_rms_deg": _rms([r[2] for r in st]),
            "filter_tilt_sigma_median_deg": _median([r[3] for r in st]),
        }
        rows = imu[(imu[:, 0] >= a) & (imu[:, 0] < b)]
        out[name] |= {
            "imu_gyro_psd_single_radps2": gyro_psd(rows, 0.0),
            "imu_gyro_psd_blocks_radps2": gyro_psd(rows, NavParams().imu_noise_block_s),
            "imu_accel_horizontal_err_median_mps2": _median(accel_error_mps2(truth, rows)),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("session", help="the recording's session folder (holding sitl_truth.json)")
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    result = check(Path(args.session))
    for name, row in result.items():
        print(f"{name:10s} " + "  ".join(f"{k}={v}" for k, v in row.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
