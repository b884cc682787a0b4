"""The IMU noise measured from the data: white noise of a known PSD is measured as that PSD at
any rate, the configured PSD is a floor, and a slow IMU's rate is measured although every one of
its intervals is a gap to the filter."""

from __future__ import annotations

import numpy as np
import pytest

from companion.nav.imunoise import ImuNoiseMonitor
from companion.nav.params import NavParams


def _levels(monitor: ImuNoiseMonitor, rate_hz: float, seconds: float, accel_sd: float,
            gyro_sd: float, seed: int = 1) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(seconds * rate_hz)):
        a = np.array([0.0, 0.0, -9.81]) + rng.normal(0.0, accel_sd, 3)
        g = rng.normal(0.0, gyro_sd, 3)
        level = monitor.push(k / rate_hz, tuple(a), tuple(g))
        if level is not None:
            out.append(level)
    return out


@pytest.mark.parametrize("rate_hz", [25.0, 200.0])
def test_white_noise_is_measured_as_its_psd(rate_hz: float) -> None:
    accel_psd, gyro_psd = 4e-3, 2e-4  # a vibrating airframe: far above Table 1
    dt = 1.0 / rate_hz
    levels = _levels(ImuNoiseMonitor(NavParams()), rate_hz, 40.0, (accel_psd / dt) ** 0.5,
                     (gyro_psd / dt) ** 0.5)
    assert len(levels) >= 15
    # per axis from a 2 s window (50 squared differences at 25 Hz), the larger of two windows':
    # each level scatters by tens of percent, their median by a few; a factor 2 off (the 1/2 of
    # the difference's variance, dt, or the block length) would fail
    for measured, true in ((np.array([lv.accel_psd for lv in levels[2:]]), accel_psd),
                           (np.array([lv.gyro_psd for lv in levels[2:]]), gyro_psd)):
        ratio = measured / true
        assert np.all((0.85 < np.median(ratio, axis=0)) & (np.median(ratio, axis=0) < 1.3))
        assert np.all((0.6 < ratio) & (ratio < 2.0))
    for lv in levels[2:]:
        assert lv.rate_hz == pytest.approx(rate_hz, rel=1e-6)


def test_configured_psd_is_a_floor() -> None:
    params = NavParams()
    levels = _levels(ImuNoiseMonitor(params), 100.0, 10.0, 1e-4, 1e-6)
    assert levels and all(lv.accel_psd == (params.accel_noise_psd,) * 3
                          and lv.gyro_psd == (params.gyro_noise_psd,) * 3 for lv in levels)


def test_slow_imu_rate_is_measured() -> None:
    monitor = ImuNoiseMonitor(NavParams())  # 8 Hz: every interval is above max_imu_gap_s
    levels = _levels(monitor, 8.0, 10.0, 0.01, 0.001)
    assert levels and levels[-1].rate_hz == pytest.approx(8.0)
    assert monitor.rate_hz == pytest.approx(8.0)


def test_a_logging_gap_is_not_a_slow_imu() -> None:
    """25 Hz with a 0.5 s gap: the window's count over its span said 18.5 Hz, below the 20 Hz
    strapdown floor, and reset the filter (``imu_rate_low``); the gap is an outage the filter
    coasts over. An IMU whose intervals are mostly long is still measured as slow."""
    monitor = ImuNoiseMonitor(NavParams())
    times = [k * 0.04 for k in range(40)] + [2.06 + k * 0.04 for k in range(40)]
    for t in times:
        monitor.push(t, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0))
    assert monitor.rate_hz == pytest.approx(25.0)
    gappy = ImuNoiseMonitor(NavParams())  # 5 Hz bursts: most intervals 0.2 s
    for k in range(60):
        gappy.push(0.2 * k, (0.0, 0.0, -9.8), (0.0, 0.0, 0.0))
    assert gappy.rate_hz == pytest.approx(5.0)


def _pushed(monitor: ImuNoiseMonitor, rate_hz: float, accel: np.ndarray, gyro: np.ndarray
            ) -> list:
    out = []
    for k in range(len(accel)):
        level = monitor.push(k / rate_hz, tuple(accel[k] + (0.0, 0.0, -9.81)), tuple(gyro[k]))
        if level is not None:
            out.append(level)
    return out


def test_noise_shared_by_neighbouring_samples_counts_at_its_low_frequency_level() -> None:
    """PX4 SIH's SCALED_IMU at 250 Hz: each message shares raw samples with the next (lag-1
    autocorrelation 0.5, none beyond; docs/sitl.md). Its attitude random walk is set by the
    low-frequency PSD, which single-sample differences put at a quarter."""
    rate_hz, dt, n = 250.0, 1.0 / 250.0, 250 * 40
    rng = np.random.default_rng(3)
    raw_sd = np.array([0.14, 0.07, 0.03])  # rad/s per raw sample, SIH's in-flight gyro
    raw = rng.normal(0.0, 1.0, (n + 1, 3)) * raw_sd
    gyro = 0.5 * (raw[1:] + raw[:-1])  # MA(1): each message the mean of two raw samples
    accel = np.zeros((n, 3))
    lowfreq_psd = raw_sd**2 * dt  # the PSD of the sum: var(sum of N messages) = N raw_sd^2
    ratio = np.median([lv.gyro_psd for lv in _pushed(ImuNoiseMonitor(NavParams()), rate_hz,
                                                     accel, gyro)[2:]], axis=0) / lowfreq_psd
    # 16 ms blocks of 4 samples: (m - 3/4) / m = 0.81 of it; single samples: 0.25
    assert np.all((0.65 < ratio) & (ratio < 1.1))
    single = np.median([lv.gyro_psd for lv in _pushed(
        ImuNoiseMonitor(NavParams(imu_noise_block_s=0.0)), rate_hz, accel, gyro)[2:]], axis=0)
    assert np.all(single / lowfreq_psd < 0.35)


def test_each_body_axis_has_its_own_level() -> None:
    """SIH's roll gyro is 2x its pitch and 5x its yaw: the mean of the three axes gave roll a
    third of its variance."""
    rate_hz, dt, n = 100.0, 0.01, 100 * 30
    rng = np.random.default_rng(4)
    sd = np.array([0.14, 0.07, 0.03])
    levels = _pushed(ImuNoiseMonitor(NavParams()), rate_hz, rng.normal(0.0, 0.05, (n, 3)),
                     rng.normal(0.0, 1.0, (n, 3)) * sd)
    ratio = np.median([lv.gyro_psd for lv in levels[2:]], axis=0) / (sd**2 * dt)
    assert np.all((0.85 < ratio) & (ratio < 1.3))
