"""Origin-relative north/east offsets with ArduPilot's own spherical convention.

ArduPilot's ``Location`` (libraries/AP_Common/Location.cpp) converts lat/lon to metres with
LOCATION_SCALING_FACTOR = 0.011131884502 m per 1e-7 deg (sphere of radius 6 378 100 m) and
scales longitude by cos of the *mean* latitude of the two points (``get_distance_NE``,
``offset_latlng``). A fix sent in these coordinates lands exactly where we mean it in the
autopilot; a WGS-84 tangent plane would differ by metres a few km out. Heights are plain
differences (down = origin height - height).
"""

from __future__ import annotations

import math

import numpy as np

LOCATION_SCALING_FACTOR_M = 0.011131884502  # m per 1e-7 degree
M_PER_DEG = LOCATION_SCALING_FACTOR_M * 1e7


def _longitude_scale(lat_deg: float) -> float:
    """cos(lat), floored at 0.01 as ArduPilot's ``Location::longitude_scale`` does."""
    return max(math.cos(math.radians(lat_deg)), 0.01)


def _wrap_180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


def ned_from_geodetic(
    origin_lat_deg: float,
    origin_lon_deg: float,
    origin_height_m: float,
    lat_deg: float,
    lon_deg: float,
    height_m: float,
) -> np.ndarray:
    """[north, east, down] m of a point relative to the EKF origin (ArduPilot convention)."""
    north_m = (lat_deg - origin_lat_deg) * M_PER_DEG
    scale = _longitude_scale(0.5 * (lat_deg + origin_lat_deg))
    east_m = _wrap_180(lon_deg - origin_lon_deg) * M_PER_DEG * scale
    return np.array([north_m, east_m, origin_height_m - height_m])


def geodetic_from_ned(
    origin_lat_deg: float, origin_lon_deg: float, origin_height_m: float, ned_m: np.ndarray
) -> tuple[float, float, float]:
    """Inverse of ``ned_from_geodetic`` (ArduPilot's ``offset_latlng``): lat, lon deg, height m."""
    lat_deg = origin_lat_deg + float(ned_m[0]) / M_PER_DEG
    scale = _longitude_scale(0.5 * (lat_deg + origin_lat_deg))
    lon_deg = _wrap_180(origin_lon_deg + float(ned_m[1]) / (M_PER_DEG * scale))
    return lat_deg, lon_deg, origin_height_m - float(ned_m[2])
