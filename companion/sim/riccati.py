"""Steady-state accuracy bound of the error-state filter under the paper's own assumptions.

For straight, level, constant-speed flight the linearised error model (companion.nav.errormodel)
is time-invariant, so the filter covariance converges to the solution of the discrete algebraic
Riccati equation (Anderson & Moore 1979, eq. 4.4-1) of Phi = exp(F T), Qd (Van Loan) and the
GNSS position/velocity + optical heading measurement every GNSS interval T. The a-posteriori
P+ = P- - P- H^T (H P- H^T + R)^-1 H P- is the best covariance any filter can reach with white
Table 1 errors at that rate; manoeuvres only improve attitude and bias observability.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from companion.nav import earth
from companion.nav.aiding.optical import heading_row
from companion.nav.errormodel import (
    ATT,
    N_STATES,
    POS,
    VEL,
    continuous_model,
    discretize,
    noise_psd,
)
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_dcm


@dataclass(frozen=True)
class SteadyState:
    """1-sigma after a GNSS update in steady state: position NED (m), velocity per axis,
    attitude total angle (rad) and the full a-posteriori covariance."""

    pos_sigma_ned_m: np.ndarray
    vel_sigma_mps: float
    att_sigma_rad: float
    cov: np.ndarray


def steady_state(params: NavParams, gnss_rate_hz: float, heading_rate_hz: float | None,
                 speed_mps: float = 20.0, lat_deg: float = 50.45,
                 height_m: float = 600.0) -> SteadyState:
    """DARE bound for northbound level flight. A heading fix every 1/heading_rate_hz is
    spread over the GNSS epochs with its variance scaled by gnss_rate/heading_rate (same
    information per unit time), which is exact in the limit of slow error dynamics."""
    lat = math.radians(lat_deg)
    c_nb = euler_to_dcm(0.0, 0.0, 0.0)
    vel = np.array([speed_mps, 0.0, 0.0])
    f_ned = np.array([0.0, 0.0, -earth.gravity_mps2(lat, height_m)])
    f, g = continuous_model(lat, height_m, vel, c_nb, f_ned, params)
    t = 1.0 / gnss_rate_hz
    phi, qd = discretize(f, g, noise_psd(params), t, "vanloan")
    rows = [np.eye(N_STATES)[POS], np.eye(N_STATES)[VEL]]
    r_diag = list(params.gnss_pos_var_ned_m2) + [params.gnss_vel_var_m2ps2] * 3
    if heading_rate_hz:
        rows.append(heading_row(c_nb))
        r_diag.append(params.optical_heading_var_rad2 * gnss_rate_hz / heading_rate_hz)
    h = np.vstack(rows)
    r = np.diag(r_diag)
    p_prior = scipy.linalg.solve_discrete_are(phi.T, h.T, qd, r)
    s = h @ p_prior @ h.T + r
    p_post = p_prior - p_prior @ h.T @ np.linalg.solve(s, h @ p_prior)
    d = np.diag(p_post)
    return SteadyState(np.sqrt(d[POS]), math.sqrt(d[VEL].mean()), math.sqrt(d[ATT].sum()),
                       p_post)


def rate_for_sigma(params: NavParams, quantity: str, target: float, heading_rate_hz: float | None,
                   lo_hz: float = 0.05, hi_hz: float = 1000.0) -> float | None:
    """GNSS rate (Hz) at which the steady-state sigma of ``quantity`` ("lat_m", "lon_m",
    "alt_m", "vel_mps", "att_rad") equals ``target``; None if outside [lo_hz, hi_hz]."""

    def value(rate_hz: float) -> float:
        ss = steady_state(params, rate_hz, heading_rate_hz)
        return {"lat_m": ss.pos_sigma_ned_m[0], "lon_m": ss.pos_sigma_ned_m[1],
                "alt_m": ss.pos_sigma_ned_m[2], "vel_mps": ss.vel_sigma_mps,
                "att_rad": ss.att_sigma_rad}[quantity]

    def f(log_rate: float) -> float:
        return math.log(value(math.exp(log_rate)) / target)

    a, b = math.log(lo_hz), math.log(hi_hz)
    if f(a) * f(b) > 0.0:
        return None
    return math.exp(scipy.optimize.brentq(f, a, b, xtol=1e-3))
