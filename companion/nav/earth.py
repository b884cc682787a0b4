"""WGS-84 Earth model: radii of curvature, normal gravity, Earth rate, frame conversions.

References: NIMA TR8350.2 (WGS-84 constants, Somigliana normal gravity);
P. D. Groves, *Principles of GNSS, Inertial, and Multisensor Integrated Navigation
Systems*, 2nd ed. (2013), eqs. 2.105-2.106 (radii), 2.112-2.113 (geodetic<->ECEF),
2.119 (small offsets on the curvilinear grid), 2.123 (transport rate), 2.134 and 2.139 (gravity
with height).
Angles in radians, heights ellipsoidal in metres.
"""

from __future__ import annotations

import math

import numpy as np

A_M = 6378137.0  # semi-major axis
F = 1.0 / 298.257223563  # flattening
B_M = A_M * (1.0 - F)  # semi-minor axis
E2 = F * (2.0 - F)  # first eccentricity squared
OMEGA_IE_RADPS = 7.292115e-5  # Earth rotation rate
GM_M3PS2 = 3.986004418e14  # gravitational constant incl. atmosphere
GAMMA_E_MPS2 = 9.7803253359  # normal gravity at the equator
G0_MPS2 = 9.80665  # standard gravity (CGPM 1901): the g of accelerometer units
SOMIGLIANA_K = 0.00193185265241  # Somigliana's constant k = (b*gamma_p)/(a*gamma_e) - 1
M_RATIO = OMEGA_IE_RADPS**2 * A_M**2 * B_M / GM_M3PS2  # m = w^2 a^2 b / GM


def radii_m(lat_rad: float) -> tuple[float, float]:
    """Meridian (N-S) and prime-vertical (E-W) radii of curvature, Groves 2.105-2.106."""
    s2 = math.sin(lat_rad) ** 2
    d = 1.0 - E2 * s2
    r_n = A_M * (1.0 - E2) / d**1.5
    r_e = A_M / math.sqrt(d)
    return r_n, r_e


def gravity_mps2(lat_rad: float, height_m: float) -> float:
    """Magnitude of normal gravity: Somigliana on the ellipsoid with the WGS-84 height series.

    TR8350.2 eq. 4-1 (Somigliana) and 4-3 (second-order free-air correction).
    """
    s2 = math.sin(lat_rad) ** 2
    g0 = GAMMA_E_MPS2 * (1.0 + SOMIGLIANA_K * s2) / math.sqrt(1.0 - E2 * s2)
    h = height_m
    return g0 * (1.0 - 2.0 / A_M * (1.0 + F + M_RATIO - 2.0 * F * s2) * h + 3.0 * h * h / A_M**2)


def gravity_ned_mps2(lat_rad: float, height_m: float) -> np.ndarray:
    """Normal gravity vector in NED (down-positive; the small north deflection is neglected)."""
    return np.array([0.0, 0.0, gravity_mps2(lat_rad, height_m)])


def earth_rate_ned_radps(lat_rad: float) -> np.ndarray:
    """Earth rotation expressed in NED, Groves 2.123's omega_ie^n."""
    return np.array([OMEGA_IE_RADPS * math.cos(lat_rad), 0.0, -OMEGA_IE_RADPS * math.sin(lat_rad)])


def transport_rate_ned_radps(
    lat_rad: float, height_m: float, vel_ned_mps: np.ndarray
) -> np.ndarray:
    """Rotation of NED relative to the Earth caused by motion over the ellipsoid, Groves 5.44."""
    r_n, r_e = radii_m(lat_rad)
    vn, ve = float(vel_ned_mps[0]), float(vel_ned_mps[1])
    return np.array(
        [
            ve / (r_e + height_m),
            -vn / (r_n + height_m),
            -ve * math.tan(lat_rad) / (r_e + height_m),
        ]
    )


def geodetic_to_ecef(lat_rad: float, lon_rad: float, height_m: float) -> np.ndarray:
    """Geodetic to ECEF, Groves 2.112."""
    _, r_e = radii_m(lat_rad)
    cl, sl = math.cos(lat_rad), math.sin(lat_rad)
    return np.array(
        [
            (r_e + height_m) * cl * math.cos(lon_rad),
            (r_e + height_m) * cl * math.sin(lon_rad),
            ((1.0 - E2) * r_e + height_m) * sl,
        ]
    )


def ecef_to_geodetic(xyz_m: np.ndarray) -> tuple[float, float, float]:
    """ECEF to geodetic by fixed-point iteration on latitude (< 1e-12 rad within 5 steps)."""
    x, y, z = (float(v) for v in xyz_m)
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - E2))
    h = 0.0
    for _ in range(8):
        _, r_e = radii_m(lat)
        cl = math.cos(lat)
        h = p / cl - r_e if abs(cl) > 1e-9 else abs(z) - B_M
        lat_new = math.atan2(z, p * (1.0 - E2 * r_e / (r_e + h)))
        if abs(lat_new - lat) < 1e-14:
            lat = lat_new
            break
        lat = lat_new
    return lat, lon, h


def dcm_ecef_to_ned(lat_rad: float, lon_rad: float) -> np.ndarray:
    """Rotation matrix C_e^n taking ECEF vectors to local NED, Groves 2.150."""
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    so, co = math.sin(lon_rad), math.cos(lon_rad)
    return np.array(
        [
            [-sl * co, -sl * so, cl],
            [-so, co, 0.0],
            [-cl * co, -cl * so, -sl],
        ]
    )


def geodetic_to_ned(
    lat_rad: float, lon_rad: float, height_m: float, origin: tuple[float, float, float]
) -> np.ndarray:
    """Local tangent-plane NED of a point relative to a geodetic origin (rad, rad, m)."""
    lat0, lon0, h0 = origin
    d = geodetic_to_ecef(lat_rad, lon_rad, height_m) - geodetic_to_ecef(lat0, lon0, h0)
    return dcm_ecef_to_ned(lat0, lon0) @ d


def ned_to_geodetic(
    ned_m: np.ndarray, origin: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Inverse of :func:`geodetic_to_ned`."""
    lat0, lon0, h0 = origin
    xyz = geodetic_to_ecef(lat0, lon0, h0) + dcm_ecef_to_ned(lat0, lon0).T @ np.asarray(ned_m)
    return ecef_to_geodetic(xyz)


def geodetic_offset_ned_m(
    lat_rad: float, lon_rad: float, height_m: float, ref: tuple[float, float, float]
) -> np.ndarray:
    """NED offset (m) of a point from ``ref`` (lat, lon, h) on the local curvilinear grid.

    dN = dlat (R_N + h), dE = dlon (R_E + h) cos(lat), dD = -dh: the first-order relation
    of Groves eq. 2.119, adequate for the metres-to-hundreds-of-metres offsets that reach
    the gate (error ~ d^2 / R, 0.16 m at 1 km).
    """
    lat0, lon0, h0 = ref
    r_n, r_e = radii_m(lat0)
    dlon = (lon_rad - lon0 + math.pi) % (2.0 * math.pi) - math.pi
    return np.array(
        [(lat_rad - lat0) * (r_n + h0), dlon * (r_e + h0) * math.cos(lat0), h0 - height_m]
    )


def offset_ne_m(lat_deg: float, lon_deg: float, ref_lat_deg: float, ref_lon_deg: float,
                ref_height_m: float) -> np.ndarray:
    """(north, east) m of a point from a reference, both in degrees: the horizontal part of
    ``geodetic_offset_ned_m`` at the reference's height."""
    return geodetic_offset_ned_m(
        math.radians(lat_deg), math.radians(lon_deg), ref_height_m,
        (math.radians(ref_lat_deg), math.radians(ref_lon_deg), ref_height_m))[:2]


def horizontal_distance_m(lat_deg: float, lon_deg: float, ref_lat_deg: float,
                          ref_lon_deg: float, ref_height_m: float = 0.0) -> float:
    """Horizontal distance (m) of a point from a reference: the length of ``offset_ne_m``."""
    return float(np.hypot(*offset_ne_m(lat_deg, lon_deg, ref_lat_deg, ref_lon_deg,
                                       ref_height_m)))


def offset_geodetic(lat_rad: float, lon_rad: float, height_m: float,
                    d_ned_m: np.ndarray) -> tuple[float, float, float]:
    """Geodetic point displaced by a small NED vector (curvilinear, Groves 2013 eq. 2.119):
    the inverse of ``geodetic_offset_ned_m``."""
    r_n, r_e = radii_m(lat_rad)
    return (lat_rad + d_ned_m[0] / (r_n + height_m),
            lon_rad + d_ned_m[1] / ((r_e + height_m) * math.cos(lat_rad)),
            height_m - d_ned_m[2])
