"""Measurement models of the aiding sources: one module per source (GNSS, optical, baro, vehicle).

Every model has one signature, ``model(x, z, params) -> Measurement``: the nominal state ``x``
it linearises about, the measurement ``z`` (a typed sample carrying its stamp ``t_s``) and the
parameters. It returns the innovation nu = z - h(x_est), H with nu ~ H dx + noise, and R over
the 15 INS error states of :mod:`companion.nav.errormodel` (true minus estimate), or raises
:class:`Rejected` with the reason, which the filter counts under that name.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.nav import earth
from companion.nav.params import NavParams
from companion.nav.strapdown import Strapdown


@dataclass(slots=True)
class Measurement:
    kind: str
    innovation: np.ndarray
    h: np.ndarray
    r: np.ndarray


class Rejected(Exception):
    """The measurement cannot be used (bad input or geometry); ``reason`` is its counter key."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True, slots=True)
class Nominal:
    """The estimated state a model linearises about: the INS, and the estimates beyond it that
    a measurement also depends on (ZARU on the gyro bias, a wheel speed on its scale error)."""

    ins: Strapdown
    gyro_bias_radps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    speed_scale: float = 0.0


Model = Callable[[Nominal, Any, NavParams], Measurement]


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
