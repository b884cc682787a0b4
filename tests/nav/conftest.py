"""Shared test flight: straight, level, constant-velocity, truth from the verified mechanization.

The truth INS is fed a perfect IMU computed from its own state (Groves 5.54 inverted); the
sensed IMU adds Table 1 white noise (PSD convention, per-sample variance psd / dt) and
constant biases drawn from the Gauss-Markov steady state (tau >> the test duration).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from companion.nav import earth
from companion.nav.earth import offset_geodetic
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_quat, quat_to_dcm
from companion.nav.strapdown import Strapdown
from companion.types import GnssFix, ImuSample

LAT0, LON0, H0 = math.radians(50.45), math.radians(30.52), 300.0


@dataclass
class Flight:
    imu: list[ImuSample]
    truth_t: np.ndarray
    truth_llh: np.ndarray  # (N, 3) lat rad, lon rad, h m
    truth_vel: np.ndarray  # (N, 3)
    q_nb: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray

    def truth_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        k = round(t_s / (self.truth_t[1] - self.truth_t[0]))
        return self.truth_llh[k], self.truth_vel[k]

    def gnss(self, t_s: float, rng: np.random.Generator, params: NavParams,
             offset_ned_m: np.ndarray | None = None, vel_offset_mps: np.ndarray | None = None
             ) -> GnssFix:
        llh, vel = self.truth_at(t_s)
        err = rng.normal(0.0, np.sqrt(params.gnss_pos_var_ned_m2))
        if offset_ned_m is not None:
            err = err + offset_ned_m
        lat, lon, h = offset_geodetic(llh[0], llh[1], llh[2], err)
        v = vel + rng.normal(0.0, math.sqrt(params.gnss_vel_var_m2ps2), 3)
        if vel_offset_mps is not None:
            v = v + vel_offset_mps
        return GnssFix(t_s, math.degrees(lat), math.degrees(lon), h, v)


def make_flight(duration_s: float, rate_hz: float = 100.0, vel_ned=(15.0, 5.0, 0.0),
                yaw_rad: float = 0.3, seed: int = 0, noisy: bool = True,
                params: NavParams | None = None) -> Flight:
    params = params or NavParams()
    rng = np.random.default_rng(seed)
    dt = 1.0 / rate_hz
    q = euler_to_quat(0.0, 0.0, yaw_rad)
    c_bn = quat_to_dcm(q).T
    truth = Strapdown(LAT0, LON0, H0, vel_ned, q)
    n = round(duration_s * rate_hz)
    ba = rng.normal(0.0, math.sqrt(params.accel_bias_var_m2ps4), 3) if noisy else np.zeros(3)
    bg = rng.normal(0.0, math.sqrt(params.gyro_bias_var_rad2ps2), 3) if noisy else np.zeros(3)
    sa = math.sqrt(params.accel_noise_psd / dt) if noisy else 0.0
    sg = math.sqrt(params.gyro_noise_psd / dt) if noisy else 0.0
    noise_a = rng.normal(0.0, sa, (n, 3))
    noise_g = rng.normal(0.0, sg, (n, 3))
    llh = np.empty((n + 1, 3))
    vel = np.empty((n + 1, 3))
    llh[0], vel[0] = (LAT0, LON0, H0), vel_ned
    imu = []
    v0 = np.asarray(vel_ned, dtype=float)
    for k in range(n):
        w_in = earth.earth_rate_ned_radps(truth.lat) + earth.transport_rate_ned_radps(
            truth.lat, truth.h, v0)
        f_n = -earth.gravity_ned_mps2(truth.lat, truth.h) + np.cross(
            w_in + earth.earth_rate_ned_radps(truth.lat), v0)
        f_b, w_b = c_bn @ f_n, c_bn @ w_in
        truth.step(tuple(w_b * dt), tuple(f_b * dt), dt)
        truth.v = list(v0)  # hold the commanded velocity exactly (removes rounding drift)
        llh[k + 1] = truth.lat, truth.lon, truth.h
        vel[k + 1] = truth.v
        imu.append(ImuSample((k + 1) * dt, f_b + ba + noise_a[k], w_b + bg + noise_g[k], dt))
    return Flight(imu, np.arange(n + 1) * dt, llh, vel, q, ba, bg)


def circle_flight(speed_mps: float, turn_radps: float, climb_mps: float, psi0: float,
                  duration_s: float, dt_s: float):
    """Level-attitude climbing circle on the ellipsoid: yaw = course = psi0 + turn * t.

    Returns the dense truth solution (lat, lon, h), the velocity function, and the exact
    IMU increments (4-point Gauss-Legendre integrals of the closed-form rates) per interval.
    """

    def vel(t):
        psi = psi0 + turn_radps * t
        return np.array([speed_mps * np.cos(psi), speed_mps * np.sin(psi),
                         -climb_mps * np.ones_like(psi)])

    def rhs(t, y):
        lat, _, h = y
        r_n, r_e = earth.radii_m(lat)
        vn, ve, vd = vel(t)
        return [vn / (r_n + h), ve / ((r_e + h) * math.cos(lat)), -vd]

    sol = solve_ivp(rhs, (0.0, duration_s), [LAT0, LON0, H0], method="DOP853", rtol=1e-13,
                    atol=1e-15, dense_output=True)

    def imu(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body specific force and angular rate, (N, 3) each (Groves 5.54 and 5.44 inverted)."""
        lat, _, h = sol.sol(t)
        psi = psi0 + turn_radps * t
        v = vel(t).T
        vdot = np.stack([-speed_mps * turn_radps * np.sin(psi),
                         speed_mps * turn_radps * np.cos(psi), np.zeros_like(t)], axis=1)
        w_ie = np.stack([earth.earth_rate_ned_radps(x) for x in lat])
        w_en = np.stack([earth.transport_rate_ned_radps(x, y, z) for x, y, z in zip(lat, h, v,
                                                                                    strict=True)])
        g = np.stack([earth.gravity_ned_mps2(x, y) for x, y in zip(lat, h, strict=True)])
        f_n = vdot - g + np.cross(2.0 * w_ie + w_en, v)
        w_n = w_ie + w_en
        c, s = np.cos(psi), np.sin(psi)
        # C_bn = Rz(psi)^T applied row-wise
        f_b = np.stack([c * f_n[:, 0] + s * f_n[:, 1], -s * f_n[:, 0] + c * f_n[:, 1],
                        f_n[:, 2]], axis=1)
        w_b = np.stack([c * w_n[:, 0] + s * w_n[:, 1], -s * w_n[:, 0] + c * w_n[:, 1],
                        w_n[:, 2] + turn_radps], axis=1)
        return f_b, w_b

    nodes, weights = np.polynomial.legendre.leggauss(4)
    n = round(duration_s / dt_s)
    t_a = np.arange(n) * dt_s
    dth, dv = np.zeros((n, 3)), np.zeros((n, 3))
    for x, w in zip(nodes, weights, strict=True):
        fb, wb = imu(t_a + 0.5 * dt_s * (x + 1.0))
        dv += 0.5 * dt_s * w * fb
        dth += 0.5 * dt_s * w * wb
    return sol, vel, dth, dv


@pytest.fixture(scope="session")
def flight_120s() -> Flight:
    return make_flight(120.0, seed=7)


@pytest.fixture(scope="session")
def circle():
    return circle_flight
