"""The work one late measurement costs is bounded, however dense the measurements are.

Every update resets the covariance clock; with one at every IMU sample (a telemetry log whose
wall-clock stamps squeeze the samples together) the history's epoch never closed and every late
fix replayed everything since the start: a replay of such a log did not finish in 300 s.
"""

from __future__ import annotations

import numpy as np

from companion.nav.filter import NavFilter
from companion.nav.history import EPOCH_MAX_EVENTS, HISTORY_MAX_EVENTS
from companion.nav.params import NavParams


def _started(flight) -> NavFilter:
    f = NavFilter(NavParams())
    llh, vel = flight.truth_at(0.0)
    f.initialize(0.0, llh[0], llh[1], llh[2], vel, flight.q_nb)
    return f


def test_updates_at_every_sample_replay_a_bounded_number_of_events(flight_120s) -> None:
    f = _started(flight_120s)
    history = f._history
    worst = 0
    for k in range(1500):
        imu = flight_120s.imu[k]
        f.predict(imu)
        before = history.replayed
        res = f.update_baro(imu.t_s - 0.004, 300.0, 1.0)  # late by less than a sample
        assert res.reason != "too_late"
        worst = max(worst, history.replayed - before)
    assert f.counters["baro_delayed"] == 1500
    assert 0 < worst <= EPOCH_MAX_EVENTS + 2
    assert np.isfinite(f.state().cov).all()


def test_stamp_far_back_replays_at_most_the_history_bound(flight_120s) -> None:
    f = _started(flight_120s)
    history = f._history
    for k in range(2000):
        f.predict(flight_120s.imu[k])
        for _ in range(3):  # dense updates fill the history by count before its time span
            f.update_baro(f.t, 300.0, 1.0)
    before = history.replayed
    res = f.update_baro(f.t - 0.45, 300.0, 1.0)  # inside max_delay_s: replayed, bounded
    assert history.replayed - before <= HISTORY_MAX_EVENTS + EPOCH_MAX_EVENTS
    assert res.reason in ("too_late", "") or res.accepted
