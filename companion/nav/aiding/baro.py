"""Barometric height aiding: h_baro = h + noise, so H = -1 on dp_D (dh = -dp_D).

The caller supplies the height already referenced to the WGS-84 ellipsoid (baro offset
calibrated against GNSS at the I/O edge).
"""

from __future__ import annotations

import math

import numpy as np

from companion.nav.aiding import Measurement, valid_variance
from companion.nav.errormodel import N_STATES
from companion.nav.strapdown import Strapdown


def height_model(ins: Strapdown, height_m: float, var_m2: float) -> Measurement | str:
    if not math.isfinite(height_m) or abs(height_m) > 1e5:
        return "baro_not_finite"
    if not valid_variance(var_m2):
        return "baro_bad_variance"
    h = np.zeros((1, N_STATES))
    h[0, 2] = -1.0
    return Measurement("baro", np.array([height_m - ins.h]), h, np.array([[var_m2]]))
