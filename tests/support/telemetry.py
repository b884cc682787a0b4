"""Shared inputs for the monitor tests: a navigation state to publish."""

from __future__ import annotations

import math

import numpy as np

from companion.types import NavState

LAT0, LON0 = 47.02, -99.155  # inside the monitor tests' synthetic map


def nav_state(t_s: float, lat: float = LAT0, lon: float = LON0) -> NavState:
    return NavState(
        t_s=t_s, lat_deg=lat, lon_deg=lon, height_m=900.0,
        vel_ned_mps=np.array([12.0, 0.0, 0.0]), q_nb=np.array([1.0, 0.0, 0.0, 0.0]),
        euler_rad=np.array([0.0, 0.0, math.pi / 2]), accel_bias_mps2=np.zeros(3),
        gyro_bias_radps=np.zeros(3), cov=np.eye(15) * 4.0, health={"gnss": "ok"},
    )
