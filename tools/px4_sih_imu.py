"""PX4 SIH alone (no companion): is its truth attitude the attitude its IMU measures?

Runs the PX4 SIH quad (``COMPANION_PX4`` or ../shared/sitl), takes off to 30 m, hovers, flies a
leg north, and reads PX4's own ULog (every topic with its sample time, no MAVLink pairing):

* the truth quaternion (``vehicle_attitude_groundtruth``, what HIL_STATE_QUATERNION carries)
  against the true body rates (``vehicle_angular_velocity_groundtruth``) integrated over 5 s
  windows: whether the truth is one consistent motion;
* the raw gyro (``sensor_gyro``, logged at ~1 Hz) minus the true rate, on the ground and in
  flight: SIH's IMU noise; its angle random walk at SIH's step (IMU_INTEG_RATE);
* EKF2's attitude (``vehicle_attitude``) against the truth: tilt (body z axes) RMS and its
  accelerometer bias estimate (``estimator_sensor_bias``), on the ground, hovering, on the leg.

    flock /tmp/sitl.lock python tools/px4_sih_imu.py [--json out.json]   # about 2 minutes
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from pyulog import ULog
from scipy.spatial.transform import Rotation

from companion.loopback.gcs import Gcs
from companion.loopback.sitl import binary, free_px4_instance, px4_tree, started
from companion.mavlink._pymavlink import mavlink

TAKEOFF_AGL_M = 30.0
LEG_NORTH_DEG = 0.0018  # 200 m
WINDOW_S = 5.0


def fly(px4_path: str | None, work: Path, hover_s: float, leg_s: float) -> Path:
    """The SIH quad's flight; its ULog."""
    px4, etc = px4_tree(binary("COMPANION_PX4", "px4/bin/px4", px4_path), work)
    instance = free_px4_instance()
    env = {"PX4_SIM_MODEL": "sihsim_quadx", "PX4_SIMULATOR": "sihsim",
           "PATH": f"{px4.parent}:/usr/bin:/bin", "PX4_PARAM_COM_RC_IN_MODE": "4"}
    argv = [str(px4), "-d", "-i", str(instance), "-w", str(work / "w"), str(etc)]
    with started(argv, work, env):
        gcs = Gcs(f"udpout:127.0.0.1:{18570 + instance}")
        try:
            gcs.wait("PX4's position", lambda: gcs.get("GLOBAL_POSITION_INT") is not None, 60.0)
            time.sleep(15.0)  # on the ground: EKF2 settles, the ground figures
            gcs.arm()
            here = gcs.get("GLOBAL_POSITION_INT")
            home_amsl_m = here.alt * 1e-3
            gcs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                        home_amsl_m + TAKEOFF_AGL_M)
            gcs.wait("30 m up", lambda: gcs.track.estimate is not None
                     and gcs.track.estimate[2] > TAKEOFF_AGL_M - 3.0, 60.0)
            time.sleep(hover_s)
            gcs.goto(here.lat * 1e-7 + LEG_NORTH_DEG, here.lon * 1e-7,
                     home_amsl_m + TAKEOFF_AGL_M)
            time.sleep(leg_s)
        finally:
            gcs.close()
    return next((work / "w").rglob("*.ulg"))


def _topic(log: ULog, name: str) -> dict[str, np.ndarray]:
    return next(d.data for d in log.data_list if d.name == name and d.multi_id == 0)


def _rot(d: dict[str, np.ndarray]) -> Rotation:
    """PX4's q (w, x, y, z, body to NED) as scipy's."""
    return Rotation.from_quat(np.c_[d["q[1]"], d["q[2]"], d["q[3]"], d["q[0]"]])


def _tilt_deg(a: Rotation, b: Rotation) -> np.ndarray:
    za, zb = a.apply([0.0, 0.0, 1.0]), b.apply([0.0, 0.0, 1.0])
    return np.degrees(np.arccos(np.clip(np.sum(za * zb, axis=1), -1.0, 1.0)))


def _rounded(x: np.ndarray, digits: int) -> list[float]:
    return [round(float(v), digits) for v in x]


def analyse(path: Path) -> dict[str, object]:
    log = ULog(str(path))
    truth, rates = _topic(log, "vehicle_attitude_groundtruth"), _topic(
        log, "vehicle_angular_velocity_groundtruth")
    est, gyro = _topic(log, "vehicle_attitude"), _topic(log, "sensor_gyro")
    bias, status = _topic(log, "estimator_sensor_bias"), _topic(log, "vehicle_status")
    t_truth_s, r_truth = truth["timestamp_sample"] * 1e-6, _rot(truth)
    t_rate_s = rates["timestamp_sample"] * 1e-6
    w_body = np.c_[rates["xyz[0]"], rates["xyz[1]"], rates["xyz[2]"]]
    armed_s = status["timestamp"][np.argmax(status["arming_state"] == 2)] * 1e-6
    end_s = t_truth_s[-1]
    # the truth integrated from itself (the Earth's rate, 0.004 deg/s, left out)
    drift_deg = []
    for start_s in np.arange(armed_s + 10.0, end_s - WINDOW_S, WINDOW_S):
        k0, k1 = np.searchsorted(t_truth_s, [start_s, start_s + WINDOW_S])
        r, t_prev = r_truth[k0], t_truth_s[k0]
        for k in range(k0 + 1, k1):
            j = max(int(np.searchsorted(t_rate_s, t_truth_s[k])) - 1, 0)
            r, t_prev = r * Rotation.from_rotvec(w_body[j] * (t_truth_s[k] - t_prev)), t_truth_s[k]
        drift_deg.append(math.degrees((r_truth[k1 - 1].inv() * r).magnitude()))
    t_gyro_s = gyro["timestamp_sample"] * 1e-6
    j = np.clip(np.searchsorted(t_rate_s, t_gyro_s), 0, len(t_rate_s) - 1)
    gyro_err = np.c_[gyro["x"], gyro["y"], gyro["z"]] - w_body[j]
    step_s = 1.0 / float(log.initial_parameters.get("IMU_INTEG_RATE", 250))
    t_est_s = est["timestamp_sample"] * 1e-6
    k = np.clip(np.searchsorted(t_truth_s, t_est_s), 0, len(t_truth_s) - 1)
    tilt = _tilt_deg(r_truth[k], _rot(est))
    t_bias_s = bias["timestamp"] * 1e-6
    accel_bias = np.c_[bias["accel_bias[0]"], bias["accel_bias[1]"]]
    phases = {"ground": (armed_s - 10.0, armed_s), "flight": (armed_s + 10.0, end_s)}
    out: dict[str, object] = {"ulog": str(path),
                              "truth_vs_integrated_rates_max_deg": round(max(drift_deg), 3)}
    for name, (a, b) in phases.items():
        g = gyro_err[(t_gyro_s > a) & (t_gyro_s < b)]
        sigma = g.std(axis=0)
        m = (t_est_s > a) & (t_est_s < b)
        mb = (t_bias_s > a) & (t_bias_s < b)
        out[name] = {
            "gyro_minus_true_rate_std_radps": _rounded(sigma, 4),
            "gyro_samples": len(g),
            "angle_random_walk_deg_per_sqrt_s": _rounded(np.degrees(sigma * math.sqrt(step_s)),
                                                         3),
            "ekf2_tilt_vs_truth_rms_deg": round(float(np.sqrt(np.mean(tilt[m] ** 2))), 2),
            "ekf2_tilt_vs_truth_max_deg": round(float(tilt[m].max()), 2),
            "ekf2_accel_bias_xy_mean_mps2": _rounded(accel_bias[mb].mean(axis=0), 3),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--px4", help="PX4 binary (default $COMPANION_PX4 or ../shared/sitl)")
    p.add_argument("--ulog", help="analyse this ULog instead of flying")
    p.add_argument("--hover-s", type=float, default=30.0)
    p.add_argument("--leg-s", type=float, default=25.0)
    p.add_argument("--json", help="write the figures here")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="px4-sih-imu-") as work:
        path = Path(args.ulog) if args.ulog else fly(args.px4, Path(work), args.hover_s,
                                                     args.leg_s)
        result = analyse(path)
    json.dump(result, sys.stdout, indent=1)
    print()
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
