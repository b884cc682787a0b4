"""Autopilot messages to SI values and ``companion.types``: units, invalid markers, sanity bounds.

Pure functions (no sockets, no clocks) so the unit scaling is tested against hand-computed values.
Times returned are the autopilot's time since boot in seconds; the link maps them onto the
companion clock (``companion.mavlink.timesync``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.nav.earth import G0_MPS2
from companion.types import GnssFix

UINT16_MAX = 65535
INT32_MAX = 2**31 - 1
UNIX_EPOCH_THRESHOLD_US = 10**15  # ≈ 31.7 years: a larger time_usec is Unix time, not boot time
IMU_MESSAGES = ("RAW_IMU", "HIGHRES_IMU", "SCALED_IMU")


class Rejected(ValueError):
    """A message that decodes but must not be used; ``reason`` is a short counter key."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class ImuLimits:
    """Sanity bounds: a typical MEMS IMU saturates at 16 g and 2000 deg/s (≈ 34.9 rad/s)."""

    max_accel_mps2: float = 16.0 * G0_MPS2
    max_gyro_radps: float = 35.0


@dataclass(frozen=True, slots=True)
class ImuReading:
    """An IMU epoch on the autopilot's clock, before time mapping."""

    time_boot_s: float
    accel_body_mps2: np.ndarray
    gyro_radps: np.ndarray
    source: str


def _checked_imu(
    time_boot_s: float, accel: np.ndarray, gyro: np.ndarray, source: str, limits: ImuLimits
) -> ImuReading:
    if not (np.all(np.isfinite(accel)) and np.all(np.isfinite(gyro))):
        raise Rejected("imu_not_finite", source)
    if float(np.linalg.norm(accel)) > limits.max_accel_mps2:
        raise Rejected("imu_accel_out_of_range", f"|a|={np.linalg.norm(accel):.1f} m/s^2")
    if float(np.linalg.norm(gyro)) > limits.max_gyro_radps:
        raise Rejected("imu_gyro_out_of_range", f"|w|={np.linalg.norm(gyro):.1f} rad/s")
    return ImuReading(time_boot_s, accel, gyro, source)


def decode_imu(msg: object, limits: ImuLimits = ImuLimits()) -> ImuReading:
    """RAW_IMU / SCALED_IMU (mG, mrad/s, ArduPilot's scaling) or HIGHRES_IMU (SI), body FRD.

    ArduPilot fills RAW_IMU with the scaled values of IMU 1 (``GCS_Common::send_raw_imu``:
    accel × 1000 / g, gyro × 1000), not raw counts; SCALED_IMU uses the same units.
    """
    name = msg.get_type()
    if name == "HIGHRES_IMU":
        accel = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float)
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float)
        return _checked_imu(msg.time_usec * 1e-6, accel, gyro, name, limits)
    if name in ("RAW_IMU", "SCALED_IMU"):
        accel = np.array([msg.xacc, msg.yacc, msg.zacc], dtype=float) * (G0_MPS2 / 1000.0)
        gyro = np.array([msg.xgyro, msg.ygyro, msg.zgyro], dtype=float) * 1e-3
        t_s = msg.time_usec * 1e-6 if name == "RAW_IMU" else msg.time_boot_ms * 1e-3
        return _checked_imu(t_s, accel, gyro, name, limits)
    raise Rejected("not_an_imu_message", name)


@dataclass(frozen=True, slots=True)
class GnssOptions:
    """How GPS_RAW_INT is completed: geoid undulation N (ellipsoidal = MSL + N) and a UERE.

    With no geoid grid offline (PROJ ships none) N is configured; 0 leaves heights MSL.
    ``uere_m`` turns HDOP/VDOP into a sigma when the receiver reports no h_acc/v_acc.
    """

    geoid_undulation_m: float = 0.0
    uere_m: float = 3.0
    min_fix_type: int = 3


def _sigma_m(acc_mm: int, dop_x100: int, uere_m: float) -> float:
    if 0 < acc_mm < 2**32 - 1:
        return acc_mm * 1e-3
    if 0 < dop_x100 < UINT16_MAX:
        return dop_x100 * 1e-2 * uere_m
    return math.nan


def gps_time_boot_s(time_usec: int, unix_minus_boot_us: int | None) -> float | None:
    """GPS_RAW_INT ``time_usec`` as time since boot: it may be boot time or Unix time, or 0 when
    the autopilot has no time for the fix (PX4 sends the receiver's UTC time, 0 under SIH):
    None then, and the link stamps the fix on arrival."""
    if time_usec <= 0:
        return None
    if time_usec < UNIX_EPOCH_THRESHOLD_US:
        return time_usec * 1e-6
    if unix_minus_boot_us is None:
        return None
    return (time_usec - unix_minus_boot_us) * 1e-6


def decode_gps_raw_int(msg: object, options: GnssOptions = GnssOptions()) -> GnssFix:
    """GPS_RAW_INT → GnssFix (``t_s`` left NaN for the link to set).

    lat/lon degE7, alt mm MSL, vel cm/s with cog cdeg (NED velocity from speed and course;
    the vertical is not in the message → NaN), h_acc/v_acc mm (else HDOP/VDOP × UERE),
    vel_acc mm/s. UINT16_MAX marks unknown eph/epv/vel/cog.
    """
    if msg.fix_type < options.min_fix_type:
        raise Rejected("gnss_no_fix", f"fix_type={msg.fix_type}")
    lat_deg = msg.lat * 1e-7
    lon_deg = msg.lon * 1e-7
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
        raise Rejected("gnss_bad_position", f"lat={lat_deg} lon={lon_deg}")
    if msg.lat == 0 and msg.lon == 0:
        raise Rejected("gnss_bad_position", "lat=lon=0")
    height_m = msg.alt * 1e-3 + options.geoid_undulation_m
    vel_ned_mps = np.full(3, math.nan)
    if msg.vel != UINT16_MAX and msg.cog != UINT16_MAX:
        speed_mps = msg.vel * 1e-2
        course_rad = math.radians(msg.cog * 1e-2)
        vel_ned_mps[0] = speed_mps * math.cos(course_rad)
        vel_ned_mps[1] = speed_mps * math.sin(course_rad)
    vel_acc = getattr(msg, "vel_acc", 0)
    return GnssFix(
        t_s=math.nan,
        lat_deg=lat_deg,
        lon_deg=lon_deg,
        height_m=height_m,
        vel_ned_mps=vel_ned_mps,
        sigma_h_m=_sigma_m(getattr(msg, "h_acc", 0), msg.eph, options.uere_m),
        sigma_v_m=_sigma_m(getattr(msg, "v_acc", 0), msg.epv, options.uere_m),
        sigma_vel_mps=vel_acc * 1e-3 if 0 < vel_acc < 2**32 - 1 else math.nan,
        fix_type=int(msg.fix_type),
        satellites=int(msg.satellites_visible) if msg.satellites_visible != 255 else 0,
    )


@dataclass(frozen=True, slots=True)
class AutopilotAttitude:
    """The autopilot's own attitude estimate (ATTITUDE), roll/pitch/yaw rad, on our clock."""

    t_s: float
    euler_rad: np.ndarray


def decode_attitude(msg: object) -> tuple[float, np.ndarray]:
    """ATTITUDE → (time_boot_s, [roll, pitch, yaw] rad); the rates are not used."""
    euler = np.array([msg.roll, msg.pitch, msg.yaw], dtype=float)
    if not np.all(np.isfinite(euler)):
        raise Rejected("attitude_not_finite")
    return msg.time_boot_ms * 1e-3, euler


ISA_P0_HPA = 1013.25  # standard-atmosphere sea-level pressure
ISA_T0_OVER_L_M = 44330.8  # T0 / L = 288.15 K / 0.0065 K/m
ISA_EXPONENT = 0.190263  # R L / (g M), US Standard Atmosphere 1976, troposphere


def decode_scaled_pressure(msg: object) -> tuple[float, float]:
    """SCALED_PRESSURE → (time_boot_s, pressure altitude m): h = T0/L (1 - (p/p0)^(RL/gM)),
    the troposphere of the US Standard Atmosphere 1976; its datum is the standard one, the
    filter learns the offset to the ellipsoid (``evidence.BaroWitness``)."""
    p_hpa = float(msg.press_abs)
    if not (math.isfinite(p_hpa) and 100.0 <= p_hpa <= 1100.0):
        raise Rejected("baro_bad_pressure", f"press_abs={p_hpa} hPa")
    return msg.time_boot_ms * 1e-3, ISA_T0_OVER_L_M * (1.0 - (p_hpa / ISA_P0_HPA) ** ISA_EXPONENT)


@dataclass(frozen=True, slots=True)
class GlobalOrigin:
    """The autopilot's EKF origin (GPS_GLOBAL_ORIGIN); ``height_m`` ellipsoidal (MSL + N)."""

    lat_deg: float
    lon_deg: float
    height_m: float


def decode_global_origin(msg: object, geoid_undulation_m: float = 0.0) -> GlobalOrigin:
    """GPS_GLOBAL_ORIGIN: latitude/longitude degE7, altitude mm MSL."""
    lat_deg, lon_deg = msg.latitude * 1e-7, msg.longitude * 1e-7
    if not (-90.0 <= lat_deg <= 90.0 and -180.0 <= lon_deg <= 180.0):
        raise Rejected("origin_bad_position", f"lat={lat_deg} lon={lon_deg}")
    return GlobalOrigin(lat_deg, lon_deg, msg.altitude * 1e-3 + geoid_undulation_m)
