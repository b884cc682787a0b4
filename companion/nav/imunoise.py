"""The IMU's white-noise level measured from the samples themselves (windowed).

A log's IMU is rarely the one the tuning assumed: 25-50 Hz filtered point samples of a vibrating
airframe carry per-sample spreads of 0.2-1.5 m/s^2 and 5-15 deg/s (the rrc CUAV quads), four
orders of magnitude above Table 1's PSDs, and the point-sample integration cannot follow what
changes between two samples. Both show in the first differences of consecutive samples: for a
white sequence of variance s^2, E[(x_k - x_(k-1))^2] = 2 s^2, while a motion that is smooth at
the sample rate contributes (w' dt)^2, which is the rectangle-rule integration error's own
scale (it grows as the rate falls). So the per-sample variance is taken as half the mean
squared first difference over a window, the PSD as that times the sample interval (the inverse
of docs/filter.md's "per-sample variance psd / dt"), the largest axis (Q's blocks are
isotropic), and never below the configured PSD: the filter's process noise then follows the
data it is given, and stays Table 1 on an IMU that is as good as Table 1 says.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.nav.params import NavParams


@dataclass(frozen=True, slots=True)
class NoiseLevel:
    """PSDs for the filter (accel (m/s^2)^2/Hz, gyro rad^2/s) and the sample rate seen."""

    accel_psd: float
    gyro_psd: float
    rate_hz: float


class ImuNoiseMonitor:
    """Feed every IMU sample; ``push`` returns a new ``NoiseLevel`` at the end of each window.

    The level applied is the larger of this window's and the previous one's, so a rise in
    vibration (throttle up) is covered from the window it shows in, and a fall is believed one
    window later."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self.level = NoiseLevel(params.accel_noise_psd, params.gyro_noise_psd, 0.0)
        self._prev: tuple[float, float] = (params.accel_noise_psd, params.gyro_noise_psd)
        self._last: tuple[float, tuple[float, ...], tuple[float, ...]] | None = None
        self._reset_window(None)

    @property
    def rate_hz(self) -> float:
        """The sample rate of the window so far (of the last window before 10 samples; 0 before
        any): what the strapdown-rate floor is checked against."""
        if self._n >= 10:
            return self._n / self._dt_sum
        return self.level.rate_hz

    def _reset_window(self, t_s: float | None) -> None:
        self._t0 = t_s
        self._n = 0
        self._dt_sum = 0.0
        self._sq_a = [0.0, 0.0, 0.0]
        self._sq_g = [0.0, 0.0, 0.0]

    def push(self, t_s: float, accel_mps2: tuple[float, ...], gyro_radps: tuple[float, ...]
             ) -> NoiseLevel | None:
        last, self._last = self._last, (t_s, tuple(accel_mps2), tuple(gyro_radps))
        if last is None or self._t0 is None:
            self._reset_window(t_s)
            return None
        dt = t_s - last[0]
        if not 0.0 < dt <= self.params.max_imu_gap_s:  # a gap or a repeat: no difference
            return None
        for i in range(3):
            self._sq_a[i] += (accel_mps2[i] - last[1][i]) ** 2
            self._sq_g[i] += (gyro_radps[i] - last[2][i]) ** 2
        self._n += 1
        self._dt_sum += dt
        if t_s - self._t0 < self.params.imu_noise_window_s or self._n < 10:
            return None
        mean_dt = self._dt_sum / self._n
        est = (0.5 * sum(self._sq_a) / 3.0 / self._n * mean_dt,
               0.5 * sum(self._sq_g) / 3.0 / self._n * mean_dt)
        p = self.params
        self.level = NoiseLevel(max(p.accel_noise_psd, est[0], self._prev[0]),
                                max(p.gyro_noise_psd, est[1], self._prev[1]), 1.0 / mean_dt)
        self._prev = est
        self._reset_window(t_s)
        return self.level
