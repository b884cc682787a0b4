"""What real autopilot logs do to an IMU, applied to a simulated one (pure maths).

The simulator's IMU (``sensors.simulate_imu``) is a clean interval average at a high rate. A
DataFlash log or a MAVLink stream gives something else: the airframe vibrates (rotor and
propeller harmonics of 10-20 m/s^2 and several deg/s), the sensor clips at its range, the log
keeps one filtered *point* sample every 20-40 ms (so vibration above half that rate aliases
down, and the motion between two samples is lost to the integration), the logger drops stretches
of data, and telemetry carries a few samples a second. ``degrade`` turns the clean series into
that, so CI can fly the filter on it without the logs.

Vibration: a sum of sinusoids per axis at ``vibration_hz`` with random phases, amplitude
``accel_vibration_mps2`` / ``gyro_vibration_radps`` (per sinusoid, 1-sigma of a sine = A /
sqrt(2)); it is evaluated at the clean series' sample times, before clipping and decimation, so
a 90 Hz line point-sampled at 25 Hz appears at |90 - 4 * 25| = 10 Hz (aliasing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.types import ImuSample


@dataclass(frozen=True)
class ImuPathologies:
    """Options of the degraded IMU; the defaults change nothing."""

    vibration_hz: tuple[float, ...] = ()  # frequencies of the vibration lines (Hz)
    accel_vibration_mps2: float = 0.0  # amplitude of each line, every axis (m/s^2)
    gyro_vibration_radps: float = 0.0  # amplitude of each line, every axis (rad/s)
    accel_clip_mps2: float = math.inf  # the accelerometer's range: values are clipped to it
    gyro_clip_radps: float = math.inf
    output_rate_hz: float = 0.0  # point-sample to this rate (0: keep every sample)
    gaps_s: tuple[tuple[float, float], ...] = ()  # logging gaps: samples in [t0, t1) dropped


def degrade(t_s: np.ndarray, accel_mps2: np.ndarray, gyro_radps: np.ndarray,
            cfg: ImuPathologies, rng: np.random.Generator) -> list[ImuSample]:
    """The clean series (times, (n, 3) specific force, (n, 3) rate) as a log would hold it.

    Each output sample's ``dt_s`` is the time since the previous output sample (a gap shows as
    a long interval, as in a real log)."""
    t = np.asarray(t_s, dtype=float)
    acc = np.array(accel_mps2, dtype=float)
    gyr = np.array(gyro_radps, dtype=float)
    if len(t) == 0:
        return []
    for f_hz in cfg.vibration_hz:
        phase_a = rng.uniform(0.0, 2.0 * math.pi, 3)
        phase_g = rng.uniform(0.0, 2.0 * math.pi, 3)
        arg = 2.0 * math.pi * f_hz * t[:, None]
        acc += cfg.accel_vibration_mps2 * np.sin(arg + phase_a)
        gyr += cfg.gyro_vibration_radps * np.sin(arg + phase_g)
    acc = np.clip(acc, -cfg.accel_clip_mps2, cfg.accel_clip_mps2)
    gyr = np.clip(gyr, -cfg.gyro_clip_radps, cfg.gyro_clip_radps)
    keep = np.ones(len(t), dtype=bool)
    if cfg.output_rate_hz > 0.0:
        dt_in = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        step = max(1, round(1.0 / (cfg.output_rate_hz * dt_in))) if dt_in > 0 else 1
        keep[:] = False
        keep[::step] = True
    for t0, t1 in cfg.gaps_s:
        keep &= ~((t >= t0) & (t < t1))
    idx = np.flatnonzero(keep)
    out = []
    for j, k in enumerate(idx):
        dt = float(t[k] - t[idx[j - 1]]) if j else float(t[idx[1]] - t[k]) if len(idx) > 1 \
            else 0.0
        out.append(ImuSample(float(t[k]), acc[k].copy(), gyr[k].copy(), dt))
    return out


def clipped_fraction(samples: list[ImuSample], cfg: ImuPathologies) -> float:
    """Share of samples with an accelerometer axis at its range (what a log's clip count says)."""
    if not samples or not math.isfinite(cfg.accel_clip_mps2):
        return 0.0
    hits = sum(bool(np.any(np.abs(s.accel_mps2) >= cfg.accel_clip_mps2)) for s in samples)
    return hits / len(samples)
