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
    for lv in levels[2:]:
        # per-sample variance psd / dt from a 2 s window (150 squared differences at 25 Hz,
        # ~12 % scatter), the larger of two windows': a factor 2 off (the 1/2 of the
        # difference's variance, or dt) would fail
        assert 0.75 < lv.accel_psd / accel_psd < 1.45
        assert 0.75 < lv.gyro_psd / gyro_psd < 1.45
        assert lv.rate_hz == pytest.approx(rate_hz, rel=1e-6)


def test_configured_psd_is_a_floor() -> None:
    params = NavParams()
    levels = _levels(ImuNoiseMonitor(params), 100.0, 10.0, 1e-4, 1e-6)
    assert levels and all(lv.accel_psd == params.accel_noise_psd
                          and lv.gyro_psd == params.gyro_noise_psd for lv in levels)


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
