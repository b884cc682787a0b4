"""The steady-state Riccati bound is the covariance the filter converges to in level flight."""

from __future__ import annotations

import numpy as np
import pytest

from companion.nav.params import NavParams
from companion.sim import riccati, sensors
from companion.sim import trajectory as tr
from companion.sim.run import Scenario, run


def test_filter_converges_to_the_riccati_solution() -> None:
    params = NavParams()
    ss = riccati.steady_state(params, gnss_rate_hz=5.0, heading_rate_hz=5.0, speed_mps=20.0,
                              lat_deg=50.45, height_m=600.0)
    # 20 Hz IMU keeps it fast; height converges slowest (~0.8 % off after 480 s)
    sc = Scenario(flight=tr.Flight((tr.Straight(600.0),), height_m=600.0), imu_rate_hz=20.0,
                  gnss=sensors.GnssConfig(rate_hz=5.0), optical=sensors.OpticalConfig(
                      rate_hz=5.0, latency_s=0.0), record_hz=1.0)
    sigma = run(sc, params, seed=0).sigma[-1]
    np.testing.assert_allclose(sigma, np.sqrt(np.diag(ss.cov)), rtol=0.02)


def test_faster_gnss_tightens_the_bound() -> None:
    params = NavParams()
    slow, fast = (riccati.steady_state(params, hz, 1.0) for hz in (1.0, 10.0))
    assert (fast.pos_sigma_ned_m < slow.pos_sigma_ned_m).all()
    assert fast.vel_sigma_mps < slow.vel_sigma_mps < np.sqrt(params.gnss_vel_var_m2ps2)


def test_rate_for_sigma_inverts_the_bound() -> None:
    params = NavParams()
    rate = riccati.rate_for_sigma(params, "vel_mps", 0.0119, 1.0)
    assert rate == pytest.approx(10.0, rel=0.05)
    assert riccati.rate_for_sigma(params, "vel_mps", 1e-6, 1.0) is None
