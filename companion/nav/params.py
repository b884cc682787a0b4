"""Filter tuning and limits: one validated dataclass whose defaults are the paper's Table 1.

Conventions (documented in docs/filter.md and shared with companion.sim):

* every field is SI; the paper's gyro drift variance 1.3e5 (deg/h)^2 is stored in (rad/s)^2;
* ``accel_noise_psd`` and ``gyro_noise_psd`` (Table 1 q_eta) are **power spectral densities**,
  (m/s^2)^2/Hz and rad^2/s, so the tuning does not depend on the IMU rate: a sampled white
  noise at interval dt has per-sample variance psd / dt (accel 9e-6 -> 0.18 m/s/sqrt(h) VRW,
  gyro 6e-8 -> 0.84 deg/sqrt(h) ARW);
* bias/drift are first-order Gauss-Markov with steady-state variance D and correlation time
  tau, driving-noise PSD 2 D / tau (paper eq. 9 without its dt).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, get_type_hints

from companion.config import ConfigError, check_section, check_type, option
from companion.nav.earth import G0_MPS2

DEG_PER_H_TO_RADPS = math.pi / 180.0 / 3600.0
DISCRETIZATIONS = ("euler", "taylor2", "vanloan")
ATTITUDE_AIDING = ("off", "roll_pitch", "roll_pitch_yaw")
_GROUND_ONLY = "ground vehicles only (handling, drive tests), never in flight: "


@dataclass
class NavParams:
    """Tuning of the 15-state error-state filter; ``NavParams()`` is Table 1 of the paper.

    Every field is an option of the configuration kit: its documentation and range are in its
    metadata (a vector's range holds for each component; lever arms and mounting angles are
    any finite value), so ``companion config --print-default`` documents the ``[nav]`` table.
    """

    # measurement noise (Table 1, v1..v7)
    gnss_pos_var_ned_m2: tuple[float, float, float] = option(
        (25.0, 36.0, 100.0), "GNSS position noise variance north, east, down (m^2; Table 1 "
                             "v1-v3), where the receiver reports no finite sigma", gt=0)
    gnss_vel_var_m2ps2: float = option(2.5e-3, "GNSS velocity noise variance per axis ((m/s)^2; "
                                               "Table 1), where the receiver reports no finite "
                                               "sigma", gt=0)
    gnss_receiver_vel_sigma: bool = option(True, "use the receiver's own velocity accuracy "
                                                 "(GPS_RAW_INT vel_acc, DataFlash GPA SAcc) where "
                                                 "it reports one; false: gnss_vel_var_m2ps2 "
                                                 "always, for a receiver (or simulator) whose "
                                                 "report is known to be wrong")
    optical_heading_var_rad2: float = option(1.225e-5, "optical heading noise variance (rad^2; "
                                                       "Table 1 v7), for a vision fix that carries "
                                                       "no finite covariance", gt=0)
    optical_pos_var_m2: float = option(25.0, "optical position noise variance per horizontal axis "
                                             "(m^2), for a vision fix that carries no finite "
                                             "covariance", gt=0)
    baro_var_m2: float = option(4.0, "barometric height noise variance (m^2; Table 1): the "
                                     "barometer's witness of GNSS height and its height aid "
                                     "while GNSS height is de-weighted (NavFilter.baro)", gt=0)
    baro_offset_tau_s: float = option(30.0, "time constant of the barometer's offset from the "
                                            "ellipsoid, learned from the GNSS fixes it agrees "
                                            "with (s; companion.nav.evidence.BaroWitness)", gt=0)
    # IMU white noise as PSDs (Table 1 q_eta, see module docstring)
    accel_noise_psd: float = option(9e-6, "accelerometer white noise PSD ((m/s^2)^2/Hz; Table 1 "
                                          "q_eta): per-sample variance psd / dt, 0.18 m/s/sqrt(h) "
                                          "VRW", gt=0)
    gyro_noise_psd: float = option(6e-8, "gyro white noise PSD (rad^2/s; Table 1 q_eta): 0.84 "
                                         "deg/sqrt(h) ARW", gt=0)
    # the IMU noise measured from the data (companion.nav.imunoise, docs/filter.md)
    imu_noise_from_data: bool = option(True, "raise the accel and gyro PSDs above to the white "
                                             "noise level measured from the IMU samples "
                                             "themselves (vibration, and the change between "
                                             "point samples), never below the configured PSDs")
    imu_noise_window_s: float = option(2.0, "window of that measurement (s)", gt=0)
    imu_noise_block_s: float = option(0.016, "samples are averaged over blocks at least this "
                                             "long before differencing, so noise correlated "
                                             "over a few samples (an autopilot's averaged "
                                             "IMU messages) counts at its low-frequency level "
                                             "(s; one sample at 62 Hz and slower)", min=0)
    strapdown_min_rate_hz: float = option(20.0, "an IMU slower than this is not integrated: "
                                                "the filter does not start and says why (Hz)",
                                          min=0)
    # Gauss-Markov bias / drift (Table 1)
    accel_bias_var_m2ps4: float = option(1e-4, "accelerometer bias steady-state variance "
                                               "((m/s^2)^2; Table 1), first-order Gauss-Markov",
                                         gt=0)
    accel_bias_tau_s: float = option(1e4, "accelerometer bias correlation time (s; Table 1)",
                                     gt=0)
    gyro_bias_var_rad2ps2: float = option(1.3e5 * DEG_PER_H_TO_RADPS**2,
                                          "gyro drift steady-state variance ((rad/s)^2; Table 1's "
                                          "1.3e5 (deg/h)^2), first-order Gauss-Markov", gt=0)
    gyro_bias_tau_s: float = option(2000.0, "gyro drift correlation time (s; Table 1)", gt=0)
    # discretisation of the error model (see docs/filter.md)
    discretization: str = option("taylor2", "discretisation of the error model: euler = paper "
                                            "eq. 8 (Phi = I + F dt), taylor2 adds the second-order "
                                            "terms, vanloan is exact for a constant F",
                                 choices=DISCRETIZATIONS)
    cov_interval_s: float = option(0.05, "the covariance is propagated at this interval (s; 0 = "
                                         "at every IMU sample)", min=0)
    gate_probability: float = option(0.9995, "innovation gate: chi-square probability that a "
                                             "consistent measurement passes (per measurement "
                                             "type)", gt=0.5, lt=1)
    # lever arms, body FRD
    lever_arm_gnss_body_m: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0), "lever arm from the IMU to the GNSS antenna, body FRD (m)", finite=True)
    lever_arm_camera_body_m: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0), "lever arm from the IMU to the camera centre, body FRD (m)", finite=True)
    # initial 1-sigma uncertainties
    init_pos_sigma_ned_m: tuple[float, float, float] = option(
        (5.0, 6.0, 10.0), "initial position 1-sigma north, east, down (m)", gt=0)
    init_vel_sigma_mps: float = option(0.1, "initial velocity 1-sigma per axis (m/s)", gt=0)
    init_level_sigma_rad: float = option(0.01, "initial roll and pitch 1-sigma (rad)", gt=0)
    init_heading_sigma_rad: float = option(0.1, "initial heading 1-sigma (rad)", gt=0)
    init_accel_bias_sigma_mps2: float = option(1e-2, "initial accelerometer bias 1-sigma (m/s^2)",
                                               gt=0)
    init_gyro_bias_sigma_radps: float = option(360.0 * DEG_PER_H_TO_RADPS,
                                               "initial gyro bias 1-sigma (rad/s; 360 deg/h)",
                                               gt=0)
    # input limits
    max_imu_gap_s: float = option(0.1, "a longer IMU gap resets the time base (the gap is "
                                       "coasted); a measurement further ahead of the INS is "
                                       "rejected (s)", gt=0)
    imu_gap_hold_max_s: float = option(1.0, "an IMU gap longer than max_imu_gap_s but up to "
                                            "this is bridged holding the last rates and "
                                            "specific force; a longer one is coasted at "
                                            "constant velocity and attitude (s)", min=0)
    imu_gap_rate_sigma_radps: float = option(0.2, "1-sigma change of the body rates during a "
                                                  "bridged gap: the held rotation's error "
                                                  "(rad/s)", min=0)
    imu_gap_accel_sigma_mps2: float = option(1.0, "1-sigma change of the specific force during "
                                                  "a bridged gap (m/s^2)", min=0)
    max_accel_mps2: float = option(16.0 * G0_MPS2, "IMU samples with a specific force component "
                                                   "above this are rejected (m/s^2; 16 g)", gt=0)
    max_gyro_radps: float = option(35.0, "IMU samples with an angular rate component above this "
                                         "are rejected (rad/s; about 2000 deg/s)", gt=0)
    max_delay_s: float = option(0.5, "history kept for late measurements (s): a later one is "
                                     "fused at its time and the filter re-run, an older one "
                                     "rejected", gt=0)
    max_pos_sigma_m: float = option(1e5, "position 1-sigma above this: the filter has diverged "
                                         "(m)", gt=0)
    # GNSS integrity monitor (companion.nav.integrity)
    integrity_window: int = option(10, "GNSS epochs in the integrity monitor's windowed NIS test",
                                   gt=0)
    integrity_false_alarm: float = option(1e-6, "per-epoch false-alarm probability of the "
                                                "windowed NIS test", gt=0, lt=0.5)
    integrity_reject_limit: int = option(5, "consecutive gate rejections that flag GNSS spoofing",
                                         gt=0)
    integrity_recover_epochs: int = option(10, "consistent epochs needed to trust GNSS again",
                                           gt=0)
    integrity_lost_s: float = option(2.0, "no usable GNSS fix for this long: GNSS 'lost' (s)",
                                     gt=0)
    integrity_max_sigma_h_m: float = option(10.0, "receiver horizontal sigma above this: GNSS "
                                                  "'degraded' (m)", gt=0)
    integrity_disturbance_att_rad: float = option(
        math.radians(0.5), "largest unmodelled INS attitude upset between two fixes (1-sigma, "
                           "rad): added to P at the onset of an inconsistency, it tells a GNSS "
                           "step or spoof from INS drift", gt=0)
    integrity_disturbance_vel_mps: float = option(0.1, "the same upset's velocity (1-sigma, m/s)",
                                                  gt=0)
    integrity_max_inflation: float = option(100.0, "largest covariance scale a re-admission of "
                                                   "GNSS after INS drift may apply", gt=0)
    # the verdict on an inconsistency: GNSS or INS at fault? (companion.nav.evidence)
    integrity_credible_imu_hz: float = option(
        40.0, "IMU sample rate below which the INS cannot outvote GNSS (Hz): point samples "
               "slower than this carry coning/sculling errors the model does not hold", gt=0)
    integrity_credible_vibration_mps2: float = option(
        3.0, "vibration (RMS specific force about its 1 s mean) above which the INS cannot "
             "outvote GNSS (m/s^2)", gt=0)
    integrity_clip_accel_mps2: float = option(
        0.95 * 16.0 * G0_MPS2, "a specific-force component at or above this is clipping: the "
                               "INS cannot outvote GNSS for integrity_evidence_s (m/s^2)", gt=0)
    integrity_credible_coast_s: float = option(
        120.0, "time without an accepted GNSS or vision fix after which the INS cannot "
               "outvote GNSS (s)", gt=0)
    integrity_evidence_s: float = option(
        5.0, "how long a GNSS self-contradiction or an IMU clip counts as evidence (s)", gt=0)
    integrity_sat_drop: int = option(4, "satellites lost between two fixes that count as the "
                                        "receiver changing its story", gt=0)
    # correlated GNSS error (docs/filter.md)
    gnss_error_tau_s: float = option(0.0, "correlation time of the GNSS position error (s; 0 = "
                                          "white, Table 1); the integrity sums then use the "
                                          "scaled chi-square of correlated terms", min=0)
    gnss_error_states: bool = option(False, "model that correlated error as 3 first-order "
                                            "Gauss-Markov states (NED) of the sigma below and "
                                            "correlation time gnss_error_tau_s (> 0), fused with "
                                            "the receiver's white noise only (fix sigmas or "
                                            "gnss_pos_var_ned_m2)")
    gnss_error_sigma_ned_m: tuple[float, float, float] = option(
        (2.0, 2.0, 4.0), "steady-state 1-sigma of those GNSS error states north, east, down (m)",
        gt=0)
    # the autopilot's attitude as a measurement (companion.nav.aiding.attitude, docs/filter.md)
    attitude_aiding: str = option("roll_pitch", "fuse the autopilot's own attitude (MAVLink "
                                                "ATTITUDE; DataFlash ATT, ULog vehicle_attitude, "
                                                "tlog ATTITUDE in replay): its roll and pitch, "
                                                "also its yaw, or off", choices=ATTITUDE_AIDING)
    attitude_sigma_rad: float = option(math.radians(0.3), "1-sigma of the autopilot's roll and "
                                                          "pitch error (rad), correlated over "
                                                          "attitude_error_tau_s", gt=0)
    attitude_yaw_sigma_rad: float = option(math.radians(5.0), "1-sigma of the autopilot's yaw "
                                                              "error (rad; compass-based)", gt=0)
    attitude_error_tau_s: float = option(2.0, "correlation time of the autopilot's attitude "
                                              "error (s): each fused sample gets the white "
                                              "variance of that correlated error's "
                                              "low-frequency power", gt=0)
    attitude_trim_rad: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0), "the autopilot's attitude is of its vehicle frame: the IMU frame turned "
                         "by this roll, pitch, yaw trim (rad, ZYX; ArduPilot AHRS_TRIM_X, _Y, _Z; "
                         "a replay of a DataFlash log takes the log's own when this is zero)",
        finite=True)
    attitude_interval_s: float = option(0.2, "the autopilot's attitude is fused at most this "
                                             "often (s)", gt=0)
    # vision fixes refused by an overconfident INS (companion.nav.readmission, docs/filter.md)
    vision_readmit_fixes: int = option(
        5, "refused vision fixes that must agree with one another (after the INS's own drift "
           "between them) before the INS is judged off: its position and velocity variance is "
           "opened and the fix fused (0 = never)", min=0)
    vision_readmit_max_gap_s: float = option(
        5.0, "refused vision fixes further apart than this (s) start a new run: the drift "
             "model over the run holds for seconds", gt=0)
    # ground-vehicle constraints (companion.nav.aiding.vehicle, docs/filter.md); all off
    vehicle_nhc: bool = option(False, _GROUND_ONLY + "zero lateral and vertical velocity of the "
                                                     "constrained point (non-holonomic)")
    vehicle_zupt: bool = option(False, _GROUND_ONLY + "zero velocity when the IMU says the "
                                                      "vehicle is at rest")
    vehicle_zaru: bool = option(False, _GROUND_ONLY + "zero angular rate (the gyro bias) at rest")
    vehicle_update_interval_s: float = option(0.1, "interval of the vehicle constraints, and the "
                                                   "IMU averaging interval (s)", gt=0)
    vehicle_nhc_lateral_sigma_mps: float = option(
        0.5, "lateral constraint 1-sigma at that interval (m/s): white-equivalent of ~0.1 m/s of "
             "slip correlated over ~1 s, sigma sqrt((1 + phi) / (1 - phi)) = 0.44 m/s at 10 Hz, "
             "phi = exp(-0.1 / 1)", gt=0)
    vehicle_nhc_vertical_sigma_mps: float = option(0.5, "vertical constraint 1-sigma at that "
                                                        "interval (m/s; suspension motion)", gt=0)
    vehicle_zupt_sigma_mps: float = option(0.02, "zero-velocity 1-sigma (m/s): body shake of a "
                                                 "vehicle at rest with its engine on", gt=0)
    vehicle_zaru_sigma_body_radps: tuple[float, float, float] = option(
        (0.01, 0.01, 0.01), "zero-rate 1-sigma per body axis (rad/s): gyro noise of an interval "
                            "mean at rest; engine vibration differs by axis (the drive's roof IMU: "
                            "0.13, 0.21, 0.04 deg/s)", gt=0)
    vehicle_speed_scale_state: bool = option(
        False, "wheel speed (NavFilter.update_speed), measured = (1 + k) v_forward: estimate k as "
               "an extra Gauss-Markov state; off, the samples' sigmas must carry the scale error")
    vehicle_speed_scale_sigma: float = option(0.01, "steady-state 1-sigma of k (a tyre's radius "
                                                    "error)", gt=0)
    vehicle_speed_scale_tau_s: float = option(3600.0, "correlation time of k (s; a slow drift)",
                                              gt=0)
    vehicle_imu_mount_rpy_rad: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0), "IMU mounting angles relative to the vehicle, ZYX roll, pitch, yaw (rad; "
                         "C_vb)", finite=True)
    lever_arm_nhc_body_m: tuple[float, float, float] = option(
        (0.0, 0.0, 0.0), "lever arm from the IMU to the point without side-slip (rear-axle "
                         "centre), body FRD (m)", finite=True)
    vehicle_rest_window_s: float = option(1.0, "rest detection window (s), at least two "
                                               "constraint intervals", gt=0)
    vehicle_rest_accel_std_mps2: float = option(0.04, "at rest: the spread of the interval-mean "
                                                      "specific forces over the window is below "
                                                      "this on every axis (m/s^2)", gt=0)
    vehicle_rest_gyro_std_radps: float = option(math.radians(0.25), "and that of the "
                                                                    "interval-mean angular rates "
                                                                    "below this (rad/s)", gt=0)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ConfigError naming the first bad field (relative to ``[nav]``) and why."""
        check_section("", self)
        if self.vehicle_rest_window_s < 2.0 * self.vehicle_update_interval_s:
            raise ConfigError(
                "vehicle_rest_window_s",
                f"{self.vehicle_rest_window_s!r} must span at least two constraint intervals "
                f"({self.vehicle_update_interval_s!r} s)",
            )
        if self.gnss_error_states and self.gnss_error_tau_s <= 0.0:
            raise ConfigError("gnss_error_tau_s",
                              f"{self.gnss_error_tau_s!r} must be > 0 with gnss_error_states")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NavParams:
        """Build from a plain mapping (e.g. a TOML table); unknown keys are errors.

        Errors are ``ConfigError`` naming the key within the table (the service prefixes
        ``nav.``)."""
        hints = get_type_hints(cls)
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in hints:
                raise ConfigError(key, "unknown navigation parameter")
            kwargs[key] = check_type(key, value, hints[key])
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping with lists for vectors; ``from_dict(to_dict())`` round-trips."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
