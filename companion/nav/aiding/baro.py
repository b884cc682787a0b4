"""Barometric height aiding: h_baro = h + noise, so H = -1 on dp_D (dh = -dp_D); with a climb
rate as well, v_D = -climb, so H = +1 on dv_D (both true-minus-estimate errors).

The caller supplies the height already referenced to the WGS-84 ellipsoid (the offset learned
against GNSS by ``companion.nav.evidence.BaroWitness``).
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
    climb_mps: float = math.nan  # up; NaN: height only
    climb_var_m2ps2: float = math.nan
    realign_if_refused: bool = False  # the filter moves its height here if the gate refuses


def height_model(x: Nominal, z: HeightSample, params: NavParams) -> Measurement:
    if not math.isfinite(z.height_m) or abs(z.height_m) > 1e5:
        raise Rejected("baro_not_finite")
    if not valid_variance(z.var_m2):
        raise Rejected("baro_bad_variance")
    if not (math.isfinite(z.climb_mps) and valid_variance(z.climb_var_m2ps2)):
        h = np.zeros((1, N_STATES))
        h[0, 2] = -1.0
        return Measurement("baro", np.array([z.height_m - x.ins.h]), h, np.array([[z.var_m2]]))
    h = np.zeros((2, N_STATES))
    h[0, 2] = -1.0
    h[1, 5] = 1.0
    innov = np.array([z.height_m - x.ins.h, -z.climb_mps - x.ins.vel_ned()[2]])
    return Measurement("baro", innov, h, np.diag([z.var_m2, z.climb_var_m2ps2]))
