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
from collections.abc import Sequence

import numpy as np
import scipy.linalg

from companion.nav import earth
from companion.nav.params import NavParams

N_STATES = 15
N_NOISE = 12
AxisPsd = float | Sequence[float]  # one PSD for the three body axes, or one per axis
POS, VEL, ATT, BA, BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def noise_psd(params: NavParams, accel_psd: AxisPsd | None = None,
              gyro_psd: AxisPsd | None = None) -> np.ndarray:
    """Diagonal continuous noise PSD matrix Qc (12x12), paper eq. 9 without its dt.

    A first-order Gauss-Markov process of variance D and correlation time tau is driven by
    white noise of PSD 2 D / tau (Brown & Hwang 2012, Table 2.1 / section 2.9). ``accel_psd``,
    ``gyro_psd``: white-noise PSDs measured from the data, in place of the configured ones, one
    for all axes or one per body axis (x, y, z).
    """
    q = np.empty(N_NOISE)
    q[0:3] = params.accel_noise_psd if accel_psd is None else accel_psd
    q[3:6] = params.gyro_noise_psd if gyro_psd is None else gyro_psd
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
    Built from floats into a template: this runs at the covariance rate (tens of Hz).
    """
    r_n, r_e = earth.radii_m(lat_rad)
    rn_h, re_h = r_n + height_m, r_e + height_m
    vn, ve, vd = (float(v) for v in vel_ned_mps)
    fn, fe, fd = (float(v) for v in f_ned_mps2)
    sl, cl = math.sin(lat_rad), math.cos(lat_rad)
    tl = sl / cl
    om = earth.OMEGA_IE_RADPS
    # Earth rate (Groves 2.123) and transport rate (Groves 5.44) in NED
    wie_n, wie_d = om * cl, -om * sl
    wen_n, wen_e, wen_d = ve / re_h, -vn / rn_h, -ve * tl / re_h
    # non-zero entries of d(omega_ie)/d(dp) (a), d(omega_en)/d(dp) (b), d(omega_en)/d(dv) (d)
    a00, a20 = -om * sl / rn_h, -om * cl / rn_h
    b02, b12 = ve / re_h**2, -vn / rn_h**2
    b20, b22 = -ve / (cl * cl) / re_h / rn_h, -ve * tl / re_h**2
    d01, d10, d21 = 1.0 / re_h, -1.0 / rn_h, -tl / re_h
    # m = 2 a + b, the position sensitivity of the Coriolis rate 2 w_ie + w_en
    m00, m20, m02, m12, m22 = 2.0 * a00, 2.0 * a20 + b20, b02, b12, b22
    # c = 2 w_ie + w_en, w_in = w_ie + w_en
    cn, ce, cd = 2.0 * wie_n + wen_n, wen_e, 2.0 * wie_d + wen_d
    wn, we, wd = wie_n + wen_n, wen_e, wie_d + wen_d

    # Written element by element: a few microseconds, against ~70 us for block algebra.
    f = _F_TEMPLATE.copy()
    # position: d(dp)/dt = dv - w_en x dp (Titterton & Weston 12.13); F[POS, VEL] = I
    f[0, 1], f[0, 2], f[1, 0] = wen_d, -wen_e, -wen_d
    f[1, 2], f[2, 0], f[2, 1] = wen_n, wen_e, -wen_n
    # velocity (Groves 14.65, true-minus-estimate): [v x] m dp + gravity gradient
    f[3, 0], f[4, 0], f[5, 0] = ve * m20, vd * m00 - vn * m20, -ve * m00
    f[3, 2], f[4, 2] = -vd * m12 + ve * m22, vd * m02 - vn * m22
    f[5, 2] = -ve * m02 + vn * m12 + 2.0 * earth.gravity_mps2(lat_rad, height_m) / math.sqrt(
        r_n * r_e)  # dg/dh = -2 g / R with dh = -dp_D
    # ... ([v x] d - [c x]) dv
    f[3, 3], f[3, 4], f[3, 5] = -vd * d10, ve * d21 + cd, -ce
    f[4, 3], f[4, 4], f[4, 5] = -cd, vd * d01 - vn * d21, cn
    f[5, 3], f[5, 4], f[5, 5] = vn * d10 + ce, -ve * d01 - cn, 0.0
    # ... -[f x] phi - C_nb dba
    f[3, 7], f[3, 8], f[4, 6], f[4, 8], f[5, 6], f[5, 7] = fd, -fe, -fd, fn, fe, -fn
    f[VEL, BA] = -c_nb
    # attitude (Groves 14.64, true-minus-estimate): -(a + b) dp - d dv - [w_in x] phi - C dbg
    f[6, 0], f[8, 0], f[6, 2], f[7, 2], f[8, 2] = -a00, -(a20 + b20), -b02, -b12, -b22
    f[6, 4], f[7, 3], f[8, 4] = -d01, -d10, -d21
    f[6, 7], f[6, 8], f[7, 6], f[7, 8], f[8, 6], f[8, 7] = wd, -we, -wd, wn, we, -wn
    f[ATT, BG] = -c_nb
    ka, kg = -1.0 / params.accel_bias_tau_s, -1.0 / params.gyro_bias_tau_s  # Gauss-Markov
    f[9, 9] = f[10, 10] = f[11, 11] = ka
    f[12, 12] = f[13, 13] = f[14, 14] = kg

    g = _G_TEMPLATE.copy()
    g[VEL, 0:3] = -c_nb
    g[ATT, 3:6] = -c_nb
    return f, g


_F_TEMPLATE = np.zeros((N_STATES, N_STATES))
_F_TEMPLATE[POS, VEL] = np.eye(3)
_G_TEMPLATE = np.zeros((N_STATES, N_NOISE))
_G_TEMPLATE[BA, 6:9] = np.eye(3)  # first-order Gauss-Markov bias and drift (Table 1)
_G_TEMPLATE[BG, 9:12] = np.eye(3)


def discretize(
    f: np.ndarray, g: np.ndarray, qc: np.ndarray, dt_s: float, method: str = "euler"
) -> tuple[np.ndarray, np.ndarray]:
    """Transition matrix Phi and discrete process noise Qd over ``dt_s``.

    * ``euler``: paper eq. 8, Phi = I + F dt, Qd = G Qc G^T dt (eq. 9 with PSDs);
    * ``taylor2``: Phi = I + F dt + F^2 dt^2 / 2, Qd with its first correction
      (F Q + Q F^T) dt^2 / 2 (Groves eqs. 3.34 and 3.46 truncated at second order);
    * ``vanloan``: exact for constant F, G (Van Loan 1978; Brown & Hwang eq. 3.9.22).
    """
    return discretize_q(f, g @ qc @ g.T, dt_s, method)


def discretize_q(
    f: np.ndarray, q: np.ndarray, dt_s: float, method: str = "euler"
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`discretize` given the continuous noise PSD in state space, Q = G Qc G^T."""
    n = f.shape[0]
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


def state_noise_psd(params: NavParams, accel_psd: AxisPsd | None = None,
                    gyro_psd: AxisPsd | None = None) -> np.ndarray:
    """Q = G Qc G^T (15x15) at a level attitude. With one PSD per noise block it holds at any
    attitude (C (q I) C^T = q I for orthonormal C); per-axis PSDs are body-frame noise, so
    C diag(q) C^T turns with the vehicle and the filter forms it from G at each step."""
    _, g = continuous_model(0.0, 0.0, np.zeros(3), np.eye(3), np.zeros(3), params)
    return g @ noise_psd(params, accel_psd, gyro_psd) @ g.T


def is_isotropic(psd: AxisPsd) -> bool:
    """One PSD for the three axes (Q then does not depend on the attitude)."""
    values = np.atleast_1d(np.asarray(psd, dtype=float))
    return bool(np.all(values == values[0]))
