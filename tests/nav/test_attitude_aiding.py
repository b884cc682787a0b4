"""The autopilot's attitude as a measurement: H against finite differences, trim, refusals, and
the consistency of its NIS in an aided flight."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from companion.nav.aiding import Nominal, Rejected
from companion.nav.aiding.attitude import (
    AttitudeFix,
    attitude_model,
    measurement_variances,
)
from companion.nav.filter import NavFilter
from companion.nav.params import NavParams
from companion.nav.rotations import (
    dcm_to_euler,
    euler_to_dcm,
    euler_to_quat,
    quat_mult,
    quat_to_euler,
    rotvec_to_quat,
)
from companion.nav.strapdown import Strapdown

LAT, LON, H = math.radians(50.45), math.radians(30.52), 300.0
ATTITUDES = [(0.2, -0.15, 2.0), (-0.6, 0.5, -2.5), (0.0, 0.0, 0.0), (1.2, -1.1, 0.7)]


def _ins(q: np.ndarray) -> Strapdown:
    return Strapdown(LAT, LON, H, [3.0, -1.0, 0.5], q)


@pytest.mark.parametrize("euler", ATTITUDES)
@pytest.mark.parametrize("aiding", ["roll_pitch", "roll_pitch_yaw"])
def test_h_matches_finite_differences(euler: tuple[float, float, float], aiding: str) -> None:
    """Rotate the INS by a small phi (C_true = (I + [phi x]) C): nu falls by H phi."""
    params = NavParams(attitude_aiding=aiding)
    q = euler_to_quat(*euler)
    z = AttitudeFix(0.0, (euler[0] + 0.01, euler[1] - 0.02, euler[2] + 0.03))
    m0 = attitude_model(Nominal(_ins(q)), z, params)
    assert m0.h.shape == ((3 if aiding == "roll_pitch_yaw" else 2), 15)
    assert np.allclose(m0.innovation, [0.01, -0.02, 0.03][:len(m0.innovation)], atol=1e-12)
    eps = 1e-6
    for j in range(3):
        phi = np.zeros(3)
        phi[j] = eps
        m1 = attitude_model(Nominal(_ins(quat_mult(rotvec_to_quat(phi), q))), z, params)
        numeric = (m0.innovation - m1.innovation) / eps
        assert np.allclose(numeric, m0.h[:, 6 + j], atol=1e-5), (euler, j)
    assert np.all(m0.h[:, :6] == 0.0) and np.all(m0.h[:, 9:] == 0.0)
    assert np.all(m0.h[:2, 8] == 0.0)  # tilt does not depend on the heading error


def test_trim_turns_the_vehicle_attitude_into_the_imu_frame() -> None:
    """ArduPilot's ATT is of the vehicle frame, the IMU frame turned by AHRS_TRIM: with the trim
    given, an INS in the IMU frame sees no innovation; without it, the trim itself."""
    trim = (0.012, -0.017, 0.0)
    c_imu = euler_to_dcm(0.1, 0.05, 1.0)
    vehicle = dcm_to_euler(c_imu @ euler_to_dcm(*trim).T)
    x = Nominal(_ins(euler_to_quat(*dcm_to_euler(c_imu))))
    with_trim = attitude_model(x, AttitudeFix(0.0, vehicle), NavParams(attitude_trim_rad=trim))
    assert np.abs(with_trim.innovation).max() < 1e-12
    without = attitude_model(x, AttitudeFix(0.0, vehicle), NavParams())
    assert np.abs(without.innovation - [-0.012, 0.017]).max() < 2e-3


@pytest.mark.parametrize(("euler", "reason"), [
    ((math.nan, 0.0, 0.0), "attitude_not_finite"),
    ((0.0, 2.0, 0.0), "attitude_out_of_range"),
    ((0.0, 1.5, 0.0), "attitude_singular_pitch"),
])
def test_bad_attitude_is_refused_with_its_reason(euler: tuple, reason: str) -> None:
    with pytest.raises(Rejected, match=reason):
        attitude_model(Nominal(_ins(euler_to_quat(0.0, 0.0, 0.0))), AttitudeFix(0.0, euler),
                       NavParams())


def test_attitude_nis_is_consistent_in_an_aided_flight(flight_120s) -> None:
    """Autopilot attitude = truth + white noise of the per-sample variance the model states
    (the white equivalent it assumes): the mean NIS per degree of freedom is inside the
    chi-square interval of that many samples, and the tilt sigma is held near the sample's."""
    params = NavParams(attitude_aiding="roll_pitch_yaw")
    rng = np.random.default_rng(5)
    f = NavFilter(params)
    llh, vel = flight_120s.truth_at(0.0)
    f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight_120s.q_nb)
    var_tilt, var_yaw = measurement_variances(params)
    sd = np.sqrt([var_tilt, var_tilt, var_yaw])
    truth = quat_to_euler(flight_120s.q_nb)
    every = round(params.attitude_interval_s * 100)
    nis, dof = 0.0, 0
    for k, imu in enumerate(flight_120s.imu):
        assert f.predict(imu)
        if (k + 1) % 20 == 0:
            f.update_gnss(flight_120s.gnss(imu.t_s, rng, params))
        if (k + 1) % every == 0:
            r = f.update_attitude(imu.t_s, truth + rng.normal(0.0, sd))
            assert r.accepted or r.reason == "attitude_gate"
            nis += r.nis
            dof += r.dof
    lo, hi = chi2.ppf([0.005, 0.995], dof) / dof
    assert lo < nis / dof < hi, nis / dof
    assert f.counters["attitude_accepted"] > 0.99 * dof / 3
