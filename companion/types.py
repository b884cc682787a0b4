"""Typed samples and results that cross module boundaries.

Conventions used everywhere in companion:

* time ``t_s``: the companion's monotonic clock, seconds (autopilot stamps are mapped onto it);
* body frame FRD, navigation frame local-level NED, geodetic WGS-84;
* ``lat_deg``/``lon_deg`` geodetic degrees, ``height_m`` ellipsoidal height above WGS-84
  (GNSS MSL altitudes are converted at the I/O edge with a configured geoid undulation);
* quaternions are scalar-first ``[w, x, y, z]`` and ``q_nb`` rotates body vectors into NED;
* Euler angles are stored ``[roll, pitch, yaw]`` and applied in the ZYX sequence (yaw about z
  first, then pitch, then roll), radians unless the name says ``_deg``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(slots=True)
class ImuSample:
    """One IMU epoch: specific force and angular rate, body FRD.

    ``dt_s`` is the interval this sample represents (the time since the previous sample);
    the mechanization treats ``accel_mps2 * dt_s`` and ``gyro_radps * dt_s`` as increments.
    """

    t_s: float
    accel_mps2: np.ndarray
    gyro_radps: np.ndarray
    dt_s: float = 0.0


@dataclass(slots=True)
class GnssFix:
    """A GNSS receiver solution; velocity and sigmas are optional (NaN when unknown)."""

    t_s: float
    lat_deg: float
    lon_deg: float
    height_m: float
    vel_ned_mps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_h_m: float = float("nan")
    sigma_v_m: float = float("nan")
    sigma_vel_mps: float = float("nan")
    fix_type: int = 3
    satellites: int = 0
    # an error the fix is known to have at least (m; the barometer's witness of a glitch): the
    # filter keeps its horizontal position variance at least its square when it fuses the fix
    error_floor_m: float = 0.0


@dataclass(slots=True)
class BaroSample:
    """A barometric altitude (m, on the barometer's own datum: the autopilot's baro reference
    in a log, the standard-atmosphere pressure altitude over MAVLink)."""

    t_s: float
    alt_m: float


@dataclass(slots=True)
class SpeedSample:
    """A wheeled vehicle's measured forward speed (odometer, wheel speed), signed (negative when
    reversing), with its 1-sigma: fused as the no-slip point's velocity along the vehicle's x.
    The sigma must also carry any uncalibrated scale error unless the filter estimates it
    (``NavParams.vehicle_speed_scale_state``)."""

    t_s: float
    speed_mps: float
    sigma_mps: float


@dataclass(slots=True)
class Frame:
    """A camera frame stamped at capture (not at processing)."""

    t_s: float
    image: np.ndarray
    camera_id: str = "cam0"


@dataclass(slots=True)
class VisionFix:
    """A scene-matching result for one frame: a fix, or ``ok=False`` with ``reason``.

    ``cov_neh`` is the 3x3 covariance of (north m, east m, heading rad) of the camera.

    The camera position is the ground point the frame's optical axis was matched to, minus the
    line of sight computed with the *prior* attitude and height: ``los_ned_m`` is that line of
    sight (camera to ground point, NED m; its down part is the height above ground used) and
    ``los_body`` its unit direction in the body frame (the camera mount). With them and
    ``ground_height_m`` (ellipsoidal height of the flat ground) the filter fuses the ground point
    itself, which does not depend on the prior; NaN where unknown (then the camera position is
    fused as it is).
    """

    t_s: float
    ok: bool
    lat_deg: float = float("nan")
    lon_deg: float = float("nan")
    north_m: float = float("nan")
    east_m: float = float("nan")
    heading_rad: float = float("nan")
    cov_neh: np.ndarray = field(default_factory=lambda: np.full((3, 3), np.nan))
    quality: float = 0.0
    inliers: int = 0
    ms: float = 0.0
    reason: str = ""
    los_ned_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    los_body: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    ground_height_m: float = float("nan")


@dataclass(slots=True)
class NavState:
    """The fused navigation solution at ``t_s`` with its 15x15 error covariance."""

    t_s: float
    lat_deg: float
    lon_deg: float
    height_m: float
    vel_ned_mps: np.ndarray
    q_nb: np.ndarray
    euler_rad: np.ndarray
    accel_bias_mps2: np.ndarray
    gyro_bias_radps: np.ndarray
    cov: np.ndarray
    health: dict[str, str] = field(default_factory=dict)


@dataclass(slots=True)
class Event:
    """One pipeline input, as recorded for replay: imu, gnss, attitude, vision, reset, and the
    service's vision-based decisions reposition, block_gnss and unblock_gnss."""

    kind: str
    payload: Any
