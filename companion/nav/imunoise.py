"""The IMU's white-noise level measured from the samples themselves (windowed).

A log's IMU is rarely the one the tuning assumed: 25-50 Hz filtered point samples of a vibrating
airframe carry per-sample spreads of 0.2-1.5 m/s^2 and 5-15 deg/s (the rrc CUAV quads), four
orders of magnitude above Table 1's PSDs, and the point-sample integration cannot follow what
changes between two samples. Both show in the first differences of consecutive samples: for a
white sequence of variance s^2, E[(x_k - x_(k-1))^2] = 2 s^2, while a motion that is smooth at
the sample rate contributes (w' dt)^2, which is the rectangle-rule integration error's own
scale (it grows as the rate falls). So the per-sample variance is taken as half the mean
squared first difference over a window, the PSD as that times the sample interval (the inverse
of docs/filter.md's "per-sample variance psd / dt"), the mean over the three axes (Q's
blocks are isotropic), and never below the configured PSD: the filter's process noise then
follows the data it is given, and stays Table 1 on an IMU that is as good as Table 1 says.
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


RATE_MAX_DT_S = 1.0  # a longer interval is an outage, not the sample rate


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
        """The sample rate of the window so far (before 10 intervals: of the last window, else
        of the last interval; 0 before any): what the strapdown-rate floor is checked against.
        Intervals up to ``RATE_MAX_DT_S`` count, so a slow IMU is measured although each of its
        intervals is a gap to the filter; but when most intervals are within
        ``max_imu_gap_s``, the rate is theirs: a 0.5 s logging gap in a 25 Hz log is an outage
        the filter coasts over, not a slow IMU (it reset the filter, ``imu_rate_low``)."""
        if self._short_n >= 10 and 2 * self._short_n > self._rate_n:
            return self._short_n / self._short_dt
        if self._rate_n >= 10:
            return self._rate_n / self._rate_dt
        if self.level.rate_hz > 0.0:
            return self.level.rate_hz
        return self._rate_n / self._rate_dt if self._rate_n else 0.0

    def _reset_window(self, t_s: float | None) -> None:
        self._t0 = t_s
        self._rate_n = 0
        self._rate_dt = 0.0
        self._short_n = 0  # of those, the intervals within max_imu_gap_s
        self._short_dt = 0.0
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
        if 0.0 < dt <= RATE_MAX_DT_S:
            self._rate_n += 1
            self._rate_dt += dt
            if dt <= self.params.max_imu_gap_s:
                self._short_n += 1
                self._short_dt += dt
        if not 0.0 < dt <= self.params.max_imu_gap_s:  # a gap or a repeat: no difference
            return self._slow_window(t_s)
        for i in range(3):
            self._sq_a[i] += (accel_mps2[i] - last[1][i]) ** 2
            self._sq_g[i] += (gyro_radps[i] - last[2][i]) ** 2
        self._n += 1
        self._dt_sum += dt
        if t_s - self._t0 < self.params.imu_noise_window_s or self._n < 10:
            return None
        est = self._estimate()
        p = self.params
        self.level = NoiseLevel(max(p.accel_noise_psd, est[0], self._prev[0]),
                                max(p.gyro_noise_psd, est[1], self._prev[1]), self.rate_hz)
        self._prev = est
        self._reset_window(t_s)
        return self.level

    def _estimate(self) -> tuple[float, float]:
        """(accel, gyro) PSD of the window so far: half the mean squared difference times dt."""
        mean_dt = self._dt_sum / self._n
        return (0.5 * sum(self._sq_a) / 3.0 / self._n * mean_dt,
                0.5 * sum(self._sq_g) / 3.0 / self._n * mean_dt)

    @property
    def measured(self) -> bool:
        """At least one window, or 10 differences of the first: ``current`` is from the data."""
        return self.level.rate_hz > 0.0 or self._n >= 10

    def current(self) -> NoiseLevel:
        """The level to start a filter with: the last window's, or before the first window
        ends, the window so far (from 10 differences), so a filter started early does not
        take a vibrating IMU for a Table 1 one."""
        if self.level.rate_hz > 0.0 or self._n < 10:
            return self.level
        est, p = self._estimate(), self.params
        return NoiseLevel(max(p.accel_noise_psd, est[0]), max(p.gyro_noise_psd, est[1]),
                          self.rate_hz)

    def _slow_window(self, t_s: float) -> NoiseLevel | None:
        """A window of intervals too long to difference: its rate alone, the noise unchanged."""
        if t_s - self._t0 < self.params.imu_noise_window_s or self._rate_n < 10:
            return None
        self.level = NoiseLevel(self.level.accel_psd, self.level.gyro_psd, self.rate_hz)
        self._reset_window(t_s)
        return self.level
