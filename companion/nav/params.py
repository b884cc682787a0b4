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
from dataclasses import asdict, dataclass, fields
from typing import Any

from companion.nav.earth import G0_MPS2

DEG_PER_H_TO_RADPS = math.pi / 180.0 / 3600.0
DISCRETIZATIONS = ("euler", "taylor2", "vanloan")
_NON_NEGATIVE = ("cov_interval_s", "gnss_error_tau_s")
_SIGNED = ("vehicle_imu_mount_rpy_rad",)  # any finite value (lever arms too, by prefix)
_SWITCHES = ("vehicle_nhc", "vehicle_zupt", "vehicle_zaru", "vehicle_speed_scale_state",
             "gnss_error_states")


@dataclass
class NavParams:
    """Tuning of the 15-state error-state filter; ``NavParams()`` is Table 1 of the paper."""

    # measurement noise (Table 1, v1..v7)
    gnss_pos_var_ned_m2: tuple[float, float, float] = (25.0, 36.0, 100.0)
    gnss_vel_var_m2ps2: float = 2.5e-3
    optical_heading_var_rad2: float = 1.225e-5
    optical_pos_var_m2: float = 25.0  # used only when a VisionFix carries no finite covariance
    baro_var_m2: float = 4.0
    # IMU white noise as PSDs (Table 1 q_eta, see module docstring)
    accel_noise_psd: float = 9e-6
    gyro_noise_psd: float = 6e-8
    # Gauss-Markov bias / drift (Table 1)
    accel_bias_var_m2ps4: float = 1e-4
    accel_bias_tau_s: float = 1e4
    gyro_bias_var_rad2ps2: float = 1.3e5 * DEG_PER_H_TO_RADPS**2
    gyro_bias_tau_s: float = 2000.0
    # discretisation of the error model ("euler" is paper eq. 8; see docs/filter.md)
    discretization: str = "taylor2"
    cov_interval_s: float = 0.05  # P propagated at this interval (0: each IMU sample)
    # innovation gate: chi-square probability per measurement type
    gate_probability: float = 0.9995
    # lever arms, body FRD, m (from the IMU to the antenna / camera centre)
    lever_arm_gnss_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lever_arm_camera_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # initial 1-sigma uncertainties
    init_pos_sigma_ned_m: tuple[float, float, float] = (5.0, 6.0, 10.0)
    init_vel_sigma_mps: float = 0.1
    init_level_sigma_rad: float = 0.01
    init_heading_sigma_rad: float = 0.1
    init_accel_bias_sigma_mps2: float = 1e-2
    init_gyro_bias_sigma_radps: float = 360.0 * DEG_PER_H_TO_RADPS
    # input limits
    max_imu_gap_s: float = 0.1
    max_accel_mps2: float = 16.0 * G0_MPS2
    max_gyro_radps: float = 35.0
    max_delay_s: float = 0.5  # history kept for late measurements
    max_pos_sigma_m: float = 1e5  # diverged beyond this
    # GNSS integrity monitor (companion.nav.integrity)
    integrity_window: int = 10  # GNSS epochs in the windowed NIS test
    integrity_false_alarm: float = 1e-6  # per-epoch probability of the windowed test
    integrity_reject_limit: int = 5  # consecutive gate rejections that flag spoofing
    integrity_recover_epochs: int = 10  # consistent epochs needed to trust GNSS again
    integrity_lost_s: float = 2.0  # no fix for this long: "lost"
    integrity_max_sigma_h_m: float = 10.0  # receiver sigma above this: "degraded"
    # largest unmodelled INS upset between two fixes (1 sigma, added to P at the onset of an
    # inconsistency to tell a step/spoof from INS drift) and the largest P scale a drift
    # re-admission may apply (companion.nav.integrity)
    integrity_disturbance_att_rad: float = math.radians(0.5)
    integrity_disturbance_vel_mps: float = 0.1
    integrity_max_inflation: float = 100.0
    # correlation time of the GNSS position error (0: white, Table 1); the integrity sums then
    # use the scaled chi-square of correlated terms (docs/filter.md)
    gnss_error_tau_s: float = 0.0
    # opt-in: the correlated GNSS position error as 3 first-order Gauss-Markov states (NED) of
    # steady-state sigma below and correlation time gnss_error_tau_s (> 0), fused with the
    # receiver's white noise only (fix sigmas or gnss_pos_var_ned_m2); docs/filter.md
    gnss_error_states: bool = False
    gnss_error_sigma_ned_m: tuple[float, float, float] = (2.0, 2.0, 4.0)
    # ground-vehicle constraints (companion.nav.aiding.vehicle, docs/filter.md): wheeled
    # ground handling and drive tests only, never in flight; all off by default
    vehicle_nhc: bool = False  # zero lateral and vertical velocity of the constrained point
    vehicle_zupt: bool = False  # zero velocity when the IMU says the vehicle is at rest
    vehicle_zaru: bool = False  # zero angular rate (gyro bias) at rest
    vehicle_update_interval_s: float = 0.1  # constraint rate, and the IMU averaging interval
    # white-equivalent 1-sigma at that rate: ~0.1 m/s of slip/suspension motion correlated over
    # ~1 s is sigma sqrt((1 + phi) / (1 - phi)) = 0.44 m/s at 10 Hz, phi = exp(-0.1 / 1)
    vehicle_nhc_lateral_sigma_mps: float = 0.5
    vehicle_nhc_vertical_sigma_mps: float = 0.5
    vehicle_zupt_sigma_mps: float = 0.02  # body shake of a vehicle at rest with its engine on
    # gyro noise of a 0.1 s mean at rest, per body axis: engine vibration differs by axis (the
    # drive's roof IMU: 0.13, 0.21, 0.04 deg/s), so one number would be wrong on two of them
    vehicle_zaru_sigma_body_radps: tuple[float, float, float] = (0.01, 0.01, 0.01)
    # wheel speed (NavFilter.update_speed): measured = (1 + k) v_forward, k an extra
    # Gauss-Markov state when on (a tyre's radius error: steady 1-sigma, slow drift); off, the
    # sample sigmas must carry the scale error
    vehicle_speed_scale_state: bool = False
    vehicle_speed_scale_sigma: float = 0.01
    vehicle_speed_scale_tau_s: float = 3600.0
    # IMU mounting angles relative to the vehicle (ZYX roll, pitch, yaw; C_vb) and the lever arm
    # from the IMU to the point without side-slip (rear-axle centre), body FRD
    vehicle_imu_mount_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    lever_arm_nhc_body_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    # stationarity: spread of the interval means over the window below both thresholds
    vehicle_rest_window_s: float = 1.0
    vehicle_rest_accel_std_mps2: float = 0.04
    vehicle_rest_gyro_std_radps: float = math.radians(0.25)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first bad field and why."""
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "discretization":
                if value not in DISCRETIZATIONS:
                    raise ValueError(f"{f.name}: {value!r} is not one of {DISCRETIZATIONS}")
                continue
            if f.name in _SWITCHES:
                if not isinstance(value, bool):
                    raise ValueError(f"{f.name}: {value!r} must be true or false")
                continue
            values = value if isinstance(value, tuple) else (value,)
            if isinstance(value, tuple) and len(value) != 3:
                raise ValueError(f"{f.name}: needs 3 values, got {len(value)}")
            for v in values:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise ValueError(f"{f.name}: {v!r} is not a number")
                if not math.isfinite(v):
                    raise ValueError(f"{f.name}: {v!r} is not finite")
                if f.name.startswith("lever_arm") or f.name in _SIGNED + _NON_NEGATIVE:
                    if f.name in _NON_NEGATIVE and v < 0.0:
                        raise ValueError(f"{f.name}: {v!r} must be >= 0")
                    continue
                if v <= 0.0:
                    raise ValueError(f"{f.name}: {v!r} must be > 0")
        if not 0.5 < self.gate_probability < 1.0:
            raise ValueError(f"gate_probability: {self.gate_probability!r} must be in (0.5, 1)")
        if not 0.0 < self.integrity_false_alarm < 0.5:
            raise ValueError(
                f"integrity_false_alarm: {self.integrity_false_alarm!r} must be in (0, 0.5)"
            )
        if self.vehicle_rest_window_s < 2.0 * self.vehicle_update_interval_s:
            raise ValueError(
                f"vehicle_rest_window_s: {self.vehicle_rest_window_s!r} must span at least two "
                f"constraint intervals ({self.vehicle_update_interval_s!r} s)"
            )
        if self.gnss_error_states and self.gnss_error_tau_s <= 0.0:
            raise ValueError(
                f"gnss_error_tau_s: {self.gnss_error_tau_s!r} must be > 0 with gnss_error_states"
            )
        for name in ("integrity_window", "integrity_reject_limit", "integrity_recover_epochs"):
            if not isinstance(getattr(self, name), int):
                raise ValueError(f"{name}: {getattr(self, name)!r} must be an integer")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> NavParams:
        """Build from a plain mapping (e.g. a TOML table); unknown keys are errors."""
        known = {f.name: f for f in fields(cls)}
        kwargs: dict[str, Any] = {}
        for key, value in d.items():
            if key not in known:
                raise ValueError(f"{key}: unknown navigation parameter")
            if isinstance(getattr(cls, key, None), tuple):
                try:
                    value = tuple(float(v) for v in value)
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"{key}: {value!r} is not a list of 3 numbers") from exc
            kwargs[key] = value
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain mapping with lists for vectors; ``from_dict(to_dict())`` round-trips."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
