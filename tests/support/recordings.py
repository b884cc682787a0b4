"""Shared fixtures: a short simulated flight and a small recorder configuration."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.nav.params import NavParams
from companion.recorder.config import RecorderConfig
from companion.sim import sensors
from companion.sim.run import Scenario, simulate
from companion.sim.trajectory import generate, turn_flight
from companion.types import NavState


@pytest.fixture(scope="session")
def flight_data():
    """40 s at 100 Hz with GNSS and position-carrying optical fixes (seeded)."""
    params = NavParams()
    flight = turn_flight()
    traj = generate(flight, 100.0)
    scenario = Scenario(flight=flight, imu_rate_hz=100.0,
                        gnss=sensors.GnssConfig.from_params(params, report_sigmas=True),
                        optical=sensors.OpticalConfig.from_params(params, pos_sigma_m=5.0,
                                                                  rate_hz=2.0))
    data = simulate(scenario, params, np.random.default_rng(7), traj)
    return params, data


@pytest.fixture
def small_cfg(tmp_path):
    """Fast polling-friendly settings in a temporary folder, no free-space floor."""
    return RecorderConfig(enabled=True, directory=str(tmp_path / "rec"), segment_mb=1.0,
                          budget_mb=8.0, min_free_mb=0.0, flush_s=0.2)


@pytest.fixture
def make_state():
    """A NavState at t_s with awkward numbers (a NaN, a full covariance)."""
    rng = np.random.default_rng(11)

    def make(t_s: float) -> NavState:
        a = rng.normal(size=15)
        return NavState(t_s, 47.0 + 1e-7 * t_s, 8.0, 500.123456789, a[:3], a[3:7], a[7:10],
                        a[10:13], np.array([a[13], a[14], math.nan]),
                        np.outer(a, a) + np.eye(15), {"filter": "ok", "gnss": "good"})

    return make
