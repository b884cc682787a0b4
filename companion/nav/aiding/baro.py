"""Barometric height aiding: h_baro = h + noise, so H = -1 on dp_D (dh = -dp_D).

The caller supplies the height already referenced to the WGS-84 ellipsoid (baro offset
calibrated against GNSS at the I/O edge).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.nav.aiding import Measurement, Nominal, Rejected, valid_variance
from companion.nav.errormodel import N_STATES
from companion.nav.params import NavParams


@dataclass(frozen=True, slots=True)
class HeightSample:
    """A barometric height (ellipsoidal, m) and its variance at ``t_s``."""

    t_s: float
    height_m: float
    var_m2: float


def height_model(x: Nominal, z: HeightSample, params: NavParams) -> Measurement:
    if not math.isfinite(z.height_m) or abs(z.height_m) > 1e5:
        raise Rejected("baro_not_finite")
    if not valid_variance(z.var_m2):
        raise Rejected("baro_bad_variance")
    h = np.zeros((1, N_STATES))
    h[0, 2] = -1.0
    return Measurement("baro", np.array([z.height_m - x.ins.h]), h, np.array([[z.var_m2]]))
