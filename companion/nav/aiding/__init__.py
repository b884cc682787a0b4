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


def valid_variance(v: float) -> bool:
    return math.isfinite(v) and v > 0.0
