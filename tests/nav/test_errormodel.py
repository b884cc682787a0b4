"""Error-state model checked against the nonlinear mechanization, and the discretisations."""

import math

import numpy as np
import pytest
import scipy.linalg

from companion.nav import earth
from companion.nav.earth import geodetic_offset_ned_m
from companion.nav.errormodel import continuous_model, discretize, noise_psd
from companion.nav.params import NavParams
from companion.nav.rotations import euler_to_quat, quat_mult, quat_to_dcm, rotvec_to_quat, skew
from companion.nav.strapdown import Strapdown

LAT0, LON0, H0 = math.radians(50.45), math.radians(30.52), 500.0
VEL0 = np.array([20.0, -8.0, -1.5])
Q0 = euler_to_quat(0.05, 0.1, 0.7)
SCALE = np.array([1.0] * 3 + [0.1] * 3 + [1e-3] * 3 + [1e-2] * 3 + [1e-4] * 3)


def _perturbed(dx: np.ndarray) -> tuple[Strapdown, np.ndarray, np.ndarray]:
    """A 'true' INS = nominal + dx (errors are true minus estimate), and its true biases."""
    r_n, r_e = earth.radii_m(LAT0)
    q = quat_mult(rotvec_to_quat(dx[6:9]), Q0)
    ins = Strapdown(LAT0 + dx[0] / (r_n + H0), LON0 + dx[1] / ((r_e + H0) * math.cos(LAT0)),
                    H0 - dx[2], VEL0 + dx[3:6], q)
    return ins, dx[9:12], dx[12:15]


def _error(true: Strapdown, est: Strapdown) -> np.ndarray:
    dp = geodetic_offset_ned_m(true.lat, true.lon, true.h, (est.lat, est.lon, est.h))
    d = quat_to_dcm(true.q_nb()) @ quat_to_dcm(est.q_nb()).T
    phi = 0.5 * np.array([d[2, 1] - d[1, 2], d[0, 2] - d[2, 0], d[1, 0] - d[0, 1]])
    return np.concatenate([dp, true.vel_ned() - est.vel_ned(), phi])


def _fly(ins: Strapdown, ba: np.ndarray, bg: np.ndarray, f_b: np.ndarray, w_b: np.ndarray,
         dt: float, n: int) -> None:
    """Feed measured = true + bias; the estimate subtracts zero bias, the truth its bias."""
    for _ in range(n):
        ins.step(tuple((w_b - bg) * dt), tuple((f_b - ba) * dt), dt)


def test_transition_matches_nonlinear_error_propagation() -> None:
    """Product of expm(F_k dt) along the path vs central differences of the nonlinear INS.

    Over T = 2 s of a rotating, accelerating flight each column's error response
    (position, velocity, attitude rows) must match to 1 % of the column's largest entry
    plus a roundoff floor: that catches any sign error or missing dominant coupling.
    """
    params = NavParams()
    f_b = np.array([1.0, 0.3, -9.5])
    w_b = np.array([0.01, -0.02, 0.03])
    dt, n = 0.01, 200
    ref = Strapdown(LAT0, LON0, H0, VEL0, Q0)
    phi = np.eye(15)
    for _ in range(n):
        lat, h, v, c_nb = ref.lat, ref.h, ref.vel_ned(), ref.c_nb()
        f_ned = np.array(ref.step(tuple(w_b * dt), tuple(f_b * dt), dt)) / dt
        f_mat, _ = continuous_model(lat, h, v, c_nb, f_ned, params)
        phi = scipy.linalg.expm(f_mat * dt) @ phi
    for j in range(15):
        cols = []
        for sign in (1.0, -1.0):
            dx = np.zeros(15)
            dx[j] = sign * SCALE[j]
            true, ba, bg = _perturbed(dx)
            _fly(true, ba, bg, f_b, w_b, dt, n)
            cols.append(_error(true, ref))
        numeric = (cols[0] - cols[1]) / (2.0 * SCALE[j])
        model = phi[:9, j]
        tol = 0.01 * np.abs(model).max() + 1e-6
        assert np.abs(numeric - model).max() < tol, (j, numeric, model)


@pytest.mark.parametrize("method", ["euler", "taylor2"])
def test_discretisations_agree_with_van_loan(method: str) -> None:
    params = NavParams()
    c_nb = quat_to_dcm(Q0)
    f_mat, g = continuous_model(LAT0, H0, VEL0, c_nb, np.array([0.5, 0.2, -9.8]), params)
    qc = noise_psd(params)
    phi_ex, qd_ex = discretize(f_mat, g, qc, 0.02, "vanloan")
    phi, qd = discretize(f_mat, g, qc, 0.02, method)
    order = 1 if method == "euler" else 2
    # truncation error ~ (|F| dt)^(order+1): |F| ~ g = 9.8 s^-1 entries, dt = 0.02
    assert np.abs(phi - phi_ex).max() < 2.0 * (9.8 * 0.02) ** (order + 1)
    assert np.abs(qd - qd_ex).max() < 0.05 * np.abs(qd_ex).max()
    assert np.allclose(phi_ex, scipy.linalg.expm(f_mat * 0.02), rtol=0, atol=1e-12)
    assert np.allclose(qd_ex, qd_ex.T) and np.linalg.eigvalsh(qd_ex).min() > -1e-18


def test_unknown_discretisation_rejected() -> None:
    f_mat = np.zeros((15, 15))
    with pytest.raises(ValueError, match="discretization"):
        discretize(f_mat, np.zeros((15, 12)), np.eye(12), 0.01, "rk4")


def _reference_f(lat: float, h: float, v: np.ndarray, c_nb: np.ndarray, f_ned: np.ndarray,
                 params: NavParams) -> np.ndarray:
    """Groves 14.64-14.66 (signs flipped to true-minus-estimate) in readable block form."""
    r_n, r_e = earth.radii_m(lat)
    rn_h, re_h = r_n + h, r_e + h
    sl, cl, tl = math.sin(lat), math.cos(lat), math.tan(lat)
    om = earth.OMEGA_IE_RADPS
    w_ie = earth.earth_rate_ned_radps(lat)
    w_en = earth.transport_rate_ned_radps(lat, h, v)
    dwie_dp = np.zeros((3, 3))
    dwie_dp[:, 0] = np.array([-om * sl, 0.0, -om * cl]) / rn_h
    dwen_dp = np.zeros((3, 3))
    dwen_dp[2, 0] = -v[1] / cl**2 / re_h / rn_h
    dwen_dp[:, 2] = [v[1] / re_h**2, -v[0] / rn_h**2, -v[1] * tl / re_h**2]
    dwen_dv = np.array([[0, 1 / re_h, 0], [-1 / rn_h, 0, 0], [0, -tl / re_h, 0]])
    f = np.zeros((15, 15))
    f[0:3, 0:3] = -skew(w_en)
    f[0:3, 3:6] = np.eye(3)
    f[3:6, 0:3] = skew(v) @ (2 * dwie_dp + dwen_dp)
    f[5, 2] += 2 * earth.gravity_mps2(lat, h) / math.sqrt(r_n * r_e)
    f[3:6, 3:6] = -skew(2 * w_ie + w_en) + skew(v) @ dwen_dv
    f[3:6, 6:9] = -skew(f_ned)
    f[3:6, 9:12] = -c_nb
    f[6:9, 0:3] = -(dwie_dp + dwen_dp)
    f[6:9, 3:6] = -dwen_dv
    f[6:9, 6:9] = -skew(w_ie + w_en)
    f[6:9, 12:15] = -c_nb
    f[9:12, 9:12] = -np.eye(3) / params.accel_bias_tau_s
    f[12:15, 12:15] = -np.eye(3) / params.gyro_bias_tau_s
    return f


def test_f_matches_block_form_entry_by_entry() -> None:
    """The fast element-wise F against the block formulas, including the 1e-9 s^-1 terms."""
    params = NavParams()
    rng = np.random.default_rng(4)
    for _ in range(5):
        lat = rng.uniform(-1.3, 1.3)
        h = rng.uniform(-100, 5000)
        v = rng.normal(0, 30, 3)
        c_nb = quat_to_dcm(euler_to_quat(*rng.uniform(-1, 1, 3)))
        f_ned = rng.normal(0, 5, 3)
        f_mat, g = continuous_model(lat, h, v, c_nb, f_ned, params)
        ref = _reference_f(lat, h, v, c_nb, f_ned, params)
        assert np.abs(f_mat - ref).max() < 1e-15 + 1e-12 * np.abs(ref).max()
        assert np.array_equal(g[3:6, 0:3], -c_nb) and np.array_equal(g[9:15, 6:12], np.eye(6))
