"""The IMU's white-noise level measured from the samples themselves (windowed).

A log's IMU is rarely the one the tuning assumed: 25-50 Hz filtered point samples of a vibrating
airframe carry per-sample spreads of 0.2-1.5 m/s^2 and 5-15 deg/s (the rrc CUAV quads), four
orders of magnitude above Table 1's PSDs, and the point-sample integration cannot follow what
changes between two samples. Both show in the first differences of consecutive samples: for a
white sequence of variance s^2, E[(x_k - x_(k-1))^2] = 2 s^2, while a motion that is smooth at
the sample rate contributes (w' dt)^2, which is the rectangle-rule integration error's own
scale (it grows as the rate falls). So the per-sample variance is taken as half the mean
squared first difference over a window, the PSD as that times the sample interval (the inverse
of docs/filter.md's "per-sample variance psd / dt"), per body axis (the filter resolves each
axis's PSD through its attitude), and never below the configured PSD: the filter's process
noise then follows the data it is given, and stays Table 1 on an IMU that is as good as Table 1
says.

What integrates into attitude and velocity is the noise's low-frequency PSD. An autopilot's IMU
message is often an average that shares raw samples with its neighbours: PX4 SIH's SCALED_IMU at
250 Hz has a lag-1 autocorrelation of 0.5 and none beyond (docs/sitl.md), so first differences
of single samples saw a quarter of its PSD (an MA(1) process: 2 s^2 (1 - rho) against a
low-frequency s^2 (1 + 2 rho)). Samples are therefore averaged over blocks of at least
``imu_noise_block_s`` before differencing: half the mean squared difference of consecutive
block means times the block length is the Allan variance at that averaging time times tau,
which is the white PSD for white noise (Allan 1966; IEEE Std 952-1997, annex C) and the
low-frequency PSD once the block outlasts the correlation. At 62 Hz and slower a block is one
sample, as before.
"""

from __future__ import annotations

from dataclasses import dataclass

from companion.nav.params import NavParams

Axes = tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class NoiseLevel:
    """Per body axis (x, y, z) PSDs for the filter (accel (m/s^2)^2/Hz, gyro rad^2/s) and the
    sample rate seen."""

    accel_psd: Axes
    gyro_psd: Axes
    rate_hz: float


RATE_MAX_DT_S = 1.0  # a longer interval is an outage, not the sample rate


def _axes(value: float) -> Axes:
    return (value, value, value)


def _max(*levels: Axes) -> Axes:
    return tuple(max(axis) for axis in zip(*levels, strict=True))  # type: ignore[return-value]


class _Blocks:
    """Means of consecutive blocks of samples (each at least ``block_s`` long) and the sums of
    the squared differences of consecutive block means, per axis."""

    def __init__(self, block_s: float) -> None:
        self.block_s = block_s
        self._prev: tuple[list[float], list[float]] | None = None
        self._clear_block()
        self.clear_sums()

    def _clear_block(self) -> None:
        self._sum_a = [0.0, 0.0, 0.0]
        self._sum_g = [0.0, 0.0, 0.0]
        self._count = 0
        self._dur_s = 0.0

    def clear_sums(self) -> None:
        self.sq_a = [0.0, 0.0, 0.0]
        self.sq_g = [0.0, 0.0, 0.0]
        self.n = 0
        self.dur_s = 0.0  # total length of the differenced blocks

    def break_chain(self) -> None:
        """A gap or a repeat: no difference across it."""
        self._prev = None
        self._clear_block()

    def add(self, dt_s: float, accel: tuple[float, ...], gyro: tuple[float, ...]) -> None:
        for i in range(3):
            self._sum_a[i] += accel[i]
            self._sum_g[i] += gyro[i]
        self._count += 1
        self._dur_s += dt_s
        if self._dur_s < self.block_s:
            return
        mean = ([v / self._count for v in self._sum_a], [v / self._count for v in self._sum_g])
        if self._prev is not None:
            for i in range(3):
                self.sq_a[i] += (mean[0][i] - self._prev[0][i]) ** 2
                self.sq_g[i] += (mean[1][i] - self._prev[1][i]) ** 2
            self.n += 1
            self.dur_s += self._dur_s
        self._prev = mean
        self._clear_block()

    def psd(self) -> tuple[Axes, Axes]:
        """(accel, gyro) PSD per axis: half the mean squared difference times the block length."""
        scale = 0.5 * (self.dur_s / self.n) / self.n
        return (tuple(v * scale for v in self.sq_a),  # type: ignore[return-value]
                tuple(v * scale for v in self.sq_g))


class ImuNoiseMonitor:
    """Feed every IMU sample; ``push`` returns a new ``NoiseLevel`` at the end of each window.

    The level applied is the larger of this window's and the previous one's, axis by axis, so a
    rise in vibration (throttle up) is covered from the window it shows in, and a fall is
    believed one window later."""

    def __init__(self, params: NavParams) -> None:
        self.params = params
        self._floor = (_axes(params.accel_noise_psd), _axes(params.gyro_noise_psd))
        self.level = NoiseLevel(*self._floor, 0.0)
        self._prev: tuple[Axes, Axes] = self._floor
        self._last: tuple[float, tuple[float, ...], tuple[float, ...]] | None = None
        self._blocks = _Blocks(params.imu_noise_block_s)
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
        self._blocks.clear_sums()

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
            self._blocks.break_chain()
            return self._slow_window(t_s)
        self._blocks.add(dt, accel_mps2, gyro_radps)
        if t_s - self._t0 < self.params.imu_noise_window_s or self._blocks.n < 10:
            return None
        est = self._blocks.psd()
        self.level = NoiseLevel(_max(self._floor[0], est[0], self._prev[0]),
                                _max(self._floor[1], est[1], self._prev[1]), self.rate_hz)
        self._prev = est
        self._reset_window(t_s)
        return self.level

    @property
    def measured(self) -> bool:
        """At least one window, or 10 differences of the first: ``current`` is from the data."""
        return self.level.rate_hz > 0.0 or self._blocks.n >= 10

    def current(self) -> NoiseLevel:
        """The level to start a filter with: the last window's, or before the first window
        ends, the window so far (from 10 differences), so a filter started early does not
        take a vibrating IMU for a Table 1 one."""
        if self.level.rate_hz > 0.0 or self._blocks.n < 10:
            return self.level
        est = self._blocks.psd()
        return NoiseLevel(_max(self._floor[0], est[0]), _max(self._floor[1], est[1]),
                          self.rate_hz)

    def _slow_window(self, t_s: float) -> NoiseLevel | None:
        """A window of intervals too long to difference: its rate alone, the noise unchanged."""
        if t_s - self._t0 < self.params.imu_noise_window_s or self._rate_n < 10:
            return None
        self.level = NoiseLevel(self.level.accel_psd, self.level.gyro_psd, self.rate_hz)
        self._reset_window(t_s)
        return self.level
