"""Scoring a real-SITL flight against the simulator's truth: the autopilot's own estimate
(GLOBAL_POSITION_INT) and what companion sent, with the keys of ``companion sim`` plus
``autopilot``, ``ekf_source_switches``, ``landing_error_m`` (touchdown) and ``landing_stop_error_m``
(at rest).

Truth is the simulator's position as it arrived at the ground station (SIMSTATE, PX4's
HIL_STATE_QUATERNION), on the monotonic clock the service also runs on; an estimate of time
``t`` is compared with truth interpolated at ``t`` (the service's states) or with the latest
truth (the autopilot's, paired on arrival: up to one stream period apart).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from companion.core.pipeline import PipelineOptions
from companion.loopback.flight import ServiceLog, in_window, offline_errors, recorded_inputs, rms
from companion.loopback.gcs import Track
from companion.loopback.sitl_mission import MissionLog, MissionPlan, from_landing_point_m
from companion.nav.earth import horizontal_distance_m
from companion.service.service import Service

NOT_GOOD = ("lost", "spoof_suspected")
MAX_POSE_GAP_S = 0.1  # a state further than this from a true pose is not scored for attitude


class TrackTruth:
    """The ground station's truth with the interface ``offline_errors`` scores against."""

    def __init__(self, track: Track) -> None:
        self.track = track
        self._pose_t_s = np.array([p.t_s for p in track.poses])
        self._rot_nb = (Rotation.from_euler("xyz", [(p.roll_rad, p.pitch_rad, p.yaw_rad)
                                                    for p in track.poses])
                        if track.poses else None)

    def horizontal_error_m(self, t_s: float, lat_deg: float, lon_deg: float) -> float:
        truth = self.track.truth_at(t_s)
        if truth is None or not (math.isfinite(lat_deg) and math.isfinite(lon_deg)):
            return math.nan
        return horizontal_distance_m(*truth, lat_deg, lon_deg)


    def attitude_errors_deg(self, t_s: float, q_nb: np.ndarray) -> tuple[float, float]:
        """(whole rotation, tilt) between the true attitude nearest ``t_s`` and ``q_nb``
        (w, x, y, z, body to NED); the tilt is the angle between the two body z axes, what
        moves a down-looking camera's fix, matched at that attitude, by height x tan(tilt)."""
        if self._rot_nb is None:
            return math.nan, math.nan
        k = int(np.clip(np.searchsorted(self._pose_t_s, t_s), 0, len(self._pose_t_s) - 1))
        if k > 0 and t_s - self._pose_t_s[k - 1] < self._pose_t_s[k] - t_s:
            k -= 1
        if abs(self._pose_t_s[k] - t_s) > MAX_POSE_GAP_S:
            return math.nan, math.nan
        true_nb = self._rot_nb[k]
        est_nb = Rotation.from_quat(np.asarray(q_nb)[[1, 2, 3, 0]])
        z_true, z_est = true_nb.apply([0.0, 0.0, 1.0]), est_nb.apply([0.0, 0.0, 1.0])
        tilt_rad = math.acos(float(np.clip(np.dot(z_true, z_est), -1.0, 1.0)))
        return math.degrees((true_nb * est_nb.inv()).magnitude()), math.degrees(tilt_rad)


def window(times: list[float], end_s: float) -> tuple[float, float] | None:
    """(start, end) of an attack from its logged times; one still on when the mission ended
    (it failed before clearing it) runs to ``end_s``."""
    if not times:
        return None
    return times[0], times[1] if len(times) >= 2 else end_s


Moved = Callable[[float, bool], float | None]  # (after_s, to_vision): when the autopilot said


def source_switches(observed: ServiceLog, log: MissionLog, moved: Moved
                    ) -> list[dict[str, Any]]:
    """Each EKF source set the service commanded: when, after which GNSS verdict, and when the
    autopilot said it moved (ArduPilot: EKF3's "is using external nav" / "is using GPS"; PX4:
    EKF2_GPS_CTRL echoed 0 / back on)."""
    out = []
    for t_s, source_set in log.source_sets[1:]:
        verdicts = [(t, h.gnss) for t, h in observed.health_changes if t <= t_s]
        verdict_t, verdict = verdicts[-1] if verdicts else (math.nan, "")
        ack = moved(t_s - 1.0, verdict in NOT_GOOD)
        ack = math.nan if ack is None else ack
        out.append({"t_s": round(t_s - log.first_leg_s, 1), "source_set": source_set,
                    "gnss": verdict,
                    "after_verdict_s": round(t_s - verdict_t, 2),
                    "autopilot_moved_after_verdict_s": round(ack - verdict_t, 2)})
    return out


def score(autopilot: str, plan: MissionPlan, log: MissionLog, track: Track, moved: Moved,
          service: Service, observed: ServiceLog, wall_s: float) -> dict[str, Any]:
    """The summary of one real-SITL flight (times relative to the first leg)."""
    truth = TrackTruth(track)
    jam = window(log.jam_s, log.landed_s)
    spoof = window(log.spoof_s, log.landed_s)
    sent = observed.states
    t_sent = np.array([s.t_s for s in sent])
    e_sent = np.array([truth.horizontal_error_m(s.t_s, s.lat_deg, s.lon_deg) for s in sent])
    att_sent = np.array([truth.attitude_errors_deg(s.t_s, s.q_nb) for s in sent]).reshape(-1, 2)
    flying = in_window(t_sent, (log.armed_s, log.landed_s))
    t_ap, e_ap = np.array(track.times_s), np.array(track.errors_m)
    cfg = service.cfg
    t_nv, e_nv = offline_errors(service, truth, 0.0, recorded_inputs(service), PipelineOptions(
        use_vision=False, diverged_sigma_m=cfg.health.diverged_sigma_m))
    spoof_flags = [t for t, h in observed.health_changes if h.gnss == "spoof_suspected"]
    fix_err = [truth.horizontal_error_m(f.t_s, f.lat_deg, f.lon_deg)
               for f, _ in observed.fixes if f.ok]
    summary = service.summary()
    duration_s = log.landed_s - log.armed_s
    imu_rx = sum(v for k, v in service.link.counters.items()
                 if k in ("rx_RAW_IMU", "rx_HIGHRES_IMU", "rx_SCALED_IMU"))

    def rel(window: tuple[float, float] | None) -> list[float] | None:
        return None if window is None else [round(t - log.first_leg_s, 1) for t in window]

    def worst(e: np.ndarray) -> float:
        e = e[np.isfinite(e)]
        return float(e.max()) if len(e) else math.nan

    return {
        "autopilot": autopilot,
        "mission_failure": log.failure or None,
        "dialect": autopilot.split(":", 1)[0],
        "imu_message": summary["imu_source"],
        "duration_s": round(duration_s, 1),
        "speedup": 1.0,
        "wall_s": round(wall_s, 1),
        "imu_rate_hz": round(imu_rx / max(log.landed_s - log.armed_s, 1e-9), 1),
        "mission_path_m": round(plan.path_m()),
        "agl_m": plan.agl_m,
        "vpe_sent": summary["vpe_sent"],
        "vpe_received": None,  # a real autopilot does not say
        "vision_fixes_accepted": summary["vision_accepted"],
        "vision_fixes_rejected": summary["vision_rejected"],
        "vision_no_fix": summary["vision_nofix"],
        "frames_dropped": summary.get("frames_dropped_stale", 0),
        "vision_fix_median_err_m": float(np.nanmedian(fix_err)) if fix_err else math.nan,
        "vision_ground_point_median_err_m": None,  # needs the true attitude at each fix
        "pos_rms_m": rms(e_sent[flying]),
        "pos_max_m": worst(e_sent[flying]),
        "denied_pos_rms_m": rms(e_sent[in_window(t_sent, jam)]),
        "denied_pos_max_m": worst(e_sent[in_window(t_sent, jam)]),
        "denied_pos_rms_without_vision_m": rms(e_nv[in_window(t_nv, jam)]),
        "spoof_detected_s": (round(min(t for t in spoof_flags if t >= spoof[0]) - spoof[0], 1)
                             if spoof and any(t >= spoof[0] for t in spoof_flags)
                             else math.nan),
        "spoof_false_alarms": sum(1 for t in spoof_flags if spoof is None or t < spoof[0]),
        "vel_rms_mps": None,
        "att_rms_deg": rms(att_sent[flying, 0]),
        "tilt_rms_deg": rms(att_sent[flying, 1]),
        "denied_tilt_rms_deg": rms(att_sent[in_window(t_sent, jam), 1]),
        "resets": summary["resets"],
        "vision_repositions": summary["vision_repositions"],
        "gnss_rejected": sum(v for k, v in service.pipeline.counters.items()
                             if k.startswith("gnss_rejected")),
        "denied_window_s": rel(jam),
        "spoof_window_s": rel(spoof),
        "autopilot_pos_rms_m": rms(e_ap),
        "autopilot_pos_max_m": worst(e_ap),
        "autopilot_denied_pos_rms_m": rms(e_ap[in_window(t_ap, jam)]),
        "autopilot_denied_pos_max_m": worst(e_ap[in_window(t_ap, jam)]),
        "autopilot_spoof_pos_max_m": worst(e_ap[in_window(t_ap, spoof)]),
        "ekf_source_switches": source_switches(observed, log, moved),
        "landing_error_m": from_landing_point_m(plan, log.landing_point),
        "landing_stop_error_m": from_landing_point_m(plan, log.stop_point),
    }
