"""Linear error-state model of the NED strapdown INS (paper eqs. 4-5, 7-9).

State order (paper eq. 5), errors defined as *true minus estimate*::

    0:3   position error NED, m         (dp_N = (R_N+h) dlat, dp_E = (R_E+h) cos(lat) dlon,
                                          dp_D = -dh)
    3:6   velocity error NED, m/s
    6:9   attitude error phi, rad, NED: C_nb_true = (I + [phi x]) C_nb_est
    9:12  accelerometer bias error, m/s^2 (measured f = f_true + b_a + w_a)
    12:15 gyro drift error, rad/s         (measured w = w_true + b_g + w_g)

Noise vector order (paper eq. 9): accel white noise, gyro white noise, accel bias driving
noise, gyro drift driving noise; ``noise_psd`` gives the diagonal PSDs (see params).

The dynamics follow Groves (2013) eqs. 14.64-14.66 with the sign of every error flipped
(Groves uses estimate-minus-truth), and Titterton & Weston (2004) eq. 12.13 for the
position error kept in metres (d(dp)/dt = dv - omega_en x dp).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from companion.nav import earth
from companion.nav.params import NavParams
from companion.nav.rotations import skew

N_STATES = 15
N_NOISE = 12
POS, VEL, ATT, BA, BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def noise_psd(params: NavParams) -> np.ndarray:
    """Diagonal continuous noise PSD matrix Qc (12x12), paper eq. 9 without its dt.

    A first-order Gauss-Markov process of variance D and correlation time tau is driven by
    white noise of PSD 2 D / tau (Brown & Hwang 2012, Table 2.1 / section 2.9).
    """
    q = np.empty(N_NOISE)
    q[0:3] = params.accel_noise_psd
    q[3:6] = params.gyro_noise_psd
    q[6:9] = 2.0 * params.accel_bias_var_m2ps4 / params.accel_bias_tau_s
    q[9:12] = 2.0 * params.gyro_bias_var_rad2ps2 / params.gyro_bias_tau_s
    return np.diag(q)


def continuous_model(
    lat_rad: float,
    height_m: float,
    vel_ned_mps: np.ndarray,
    c_nb: np.ndarray,
    f_ned_mps2: np.ndarray,
    params: NavParams,
) -> tuple[np.ndarray, np.ndarray]:
    """System matrix F (15x15) and noise input G (15x12) of paper eq. 4 at one nominal state.

    ``f_ned_mps2`` is the specific force resolved in NED (bias-corrected), ``c_nb`` the DCM.
    """
    r_n, r_e = earth.radii_m(lat_rad)
    rn_h, re_h = r_n + height_m, r_e + height_m
    vn, ve, _ = (float(v) for v in vel_ned_mps)
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    tl = sl / cl
    w_ie = earth.earth_rate_ned_radps(lat_rad)
    w_en = earth.transport_rate_ned_radps(lat_rad, height_m, vel_ned_mps)
    om = earth.OMEGA_IE_RADPS

    # d(omega_ie)/d(dp) and d(omega_en)/d(dp), d(omega_en)/d(dv): Groves 14.64-14.65 terms
    dwie_dp = np.zeros((3, 3))
    dwie_dp[:, 0] = np.array([-om * sl, 0.0, -om * cl]) / rn_h
    dwen_dp = np.zeros((3, 3))
    dwen_dp[2, 0] = -ve / (cl * cl) / re_h / rn_h
    dwen_dp[:, 2] = [ve / re_h**2, -vn / rn_h**2, -ve * tl / re_h**2]
    dwen_dv = np.array([[0.0, 1.0 / re_h, 0.0], [-1.0 / rn_h, 0.0, 0.0], [0.0, -tl / re_h, 0.0]])

    v_skew = skew(np.asarray(vel_ned_mps, dtype=float))
    f = np.zeros((N_STATES, N_STATES))
    # position: d(dp)/dt = dv - omega_en x dp (Titterton & Weston 12.13)
    f[POS, POS] = -skew(w_en)
    f[POS, VEL] = np.eye(3)
    # velocity: Groves 14.65 with true-minus-estimate errors
    g_m = earth.gravity_mps2(lat_rad, height_m)
    f[VEL, POS] = v_skew @ (2.0 * dwie_dp + dwen_dp)
    f[5, 2] += 2.0 * g_m / math.sqrt(r_n * r_e)  # gravity gradient, dh = -dp_D
    f[VEL, VEL] = -skew(2.0 * w_ie + w_en) + v_skew @ dwen_dv
    f[VEL, ATT] = -skew(np.asarray(f_ned_mps2, dtype=float))
    f[VEL, BA] = -c_nb
    # attitude: Groves 14.64 with true-minus-estimate errors
    f[ATT, POS] = -(dwie_dp + dwen_dp)
    f[ATT, VEL] = -dwen_dv
    f[ATT, ATT] = -skew(w_ie + w_en)
    f[ATT, BG] = -c_nb
    # first-order Gauss-Markov bias and drift (paper, Table 1)
    f[BA, BA] = -np.eye(3) / params.accel_bias_tau_s
    f[BG, BG] = -np.eye(3) / params.gyro_bias_tau_s

    g = np.zeros((N_STATES, N_NOISE))
    g[VEL, 0:3] = -c_nb
    g[ATT, 3:6] = -c_nb
    g[BA, 6:9] = np.eye(3)
    g[BG, 9:12] = np.eye(3)
    return f, g


def discretize(
    f: np.ndarray, g: np.ndarray, qc: np.ndarray, dt_s: float, method: str = "euler"
) -> tuple[np.ndarray, np.ndarray]:
    """Transition matrix Phi and discrete process noise Qd over ``dt_s``.

    * ``euler``: paper eq. 8, Phi = I + F dt, Qd = G Qc G^T dt (eq. 9 with PSDs);
    * ``taylor2``: Phi = I + F dt + F^2 dt^2 / 2, Qd with its first correction
      (F Q + Q F^T) dt^2 / 2 (Groves eqs. 3.34 and 3.46 truncated at second order);
    * ``vanloan``: exact for constant F, G (Van Loan 1978; Brown & Hwang eq. 3.9.22).
    """
    n = f.shape[0]
    q = g @ qc @ g.T
    if method == "euler":
        return np.eye(n) + f * dt_s, q * dt_s
    if method == "taylor2":
        fdt = f * dt_s
        phi = np.eye(n) + fdt + 0.5 * (fdt @ fdt)
        fq = f @ q
        qd = q * dt_s + 0.5 * dt_s * dt_s * (fq + fq.T)
        return phi, 0.5 * (qd + qd.T)
    if method == "vanloan":
        a = np.zeros((2 * n, 2 * n))
        a[:n, :n] = -f
        a[:n, n:] = q
        a[n:, n:] = f.T
        b = scipy.linalg.expm(a * dt_s)
        phi = b[n:, n:].T
        qd = phi @ b[:n, n:]
        return phi, 0.5 * (qd + qd.T)
    raise ValueError(f"discretization: {method!r} is not one of euler, taylor2, vanloan")
