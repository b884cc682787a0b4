"""Measurement models of the aiding sources: one module per source (GNSS, optical, baro).

Each model maps a measurement and the nominal INS state to a :class:`Measurement`
(innovation nu = z - h(x_est), H with nu ~ H dx + noise, R) or returns a rejection reason.
The error state is that of :mod:`companion.nav.errormodel` (true minus estimate).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.nav import earth


@dataclass(slots=True)
class Measurement:
    kind: str
    innovation: np.ndarray
    h: np.ndarray
    r: np.ndarray


def geodetic_offset_ned_m(
    lat_rad: float, lon_rad: float, height_m: float, ref: tuple[float, float, float]
) -> np.ndarray:
    """NED offset (m) of a point from ``ref`` (lat, lon, h) on the local curvilinear grid.

    dN = dlat (R_N + h), dE = dlon (R_E + h) cos(lat), dD = -dh: the first-order relation
    of Groves eq. 2.119, adequate for the metres-to-hundreds-of-metres offsets that reach
    the gate (error ~ d^2 / R, 0.16 m at 1 km).
    """
    lat0, lon0, h0 = ref
    r_n, r_e = earth.radii_m(lat0)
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


def valid_variance(v: float) -> bool:
    return math.isfinite(v) and v > 0.0
