"""The simulated IMU as logs give it (vibration with aliasing, clipping, 25 Hz point samples,
logging gaps), and a Monte Carlo on it: healthy GNSS, vibrating IMU, no spoofing claimed."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from companion.core.initializer import InitConfig
from companion.core.pipeline import Pipeline
from companion.loopback.scoring import Truth
from companion.nav.params import NavParams
from companion.sim import sensors
from companion.sim.imupath import ImuPathologies, clipped_fraction, degrade
from companion.sim.trajectory import generate, short_flight

# a quad's log: rotor lines at 87 and 143 Hz (they alias to 12 and 7 Hz at 25 Hz) of 1.5 m/s^2
# and 3 deg/s each after the autopilot's filter (the rrc CUAV logs' 25 Hz samples spread by
# 0.2-1.5 m/s^2), 25 Hz point samples, a 0.5 s logging gap
VIBRATING = ImuPathologies(vibration_hz=(87.0, 143.0), accel_vibration_mps2=1.5,
                           gyro_vibration_radps=math.radians(3.0), output_rate_hz=25.0,
                           gaps_s=((40.0, 40.5),))
# the same with the accelerometer's range where the vibration reaches it
CLIPPING = replace(VIBRATING, accel_vibration_mps2=8.0, accel_clip_mps2=2.0 * 9.80665)


@pytest.fixture(scope="module")
def traj():
    return generate(short_flight(), 400.0)


def test_clean_options_change_nothing() -> None:
    t = np.arange(10) * 0.01
    acc, gyr = np.ones((10, 3)), np.full((10, 3), 0.1)
    out = degrade(t, acc, gyr, ImuPathologies(), np.random.default_rng(0))
    assert [s.t_s for s in out] == list(t)
    assert all(np.array_equal(s.accel_mps2, acc[0]) for s in out)
    assert out[3].dt_s == pytest.approx(0.01)


def test_vibration_aliases_clips_and_the_log_has_its_gap() -> None:
    t = np.arange(0.0, 60.0, 1.0 / 400.0)
    still = np.tile([0.0, 0.0, -9.80665], (len(t), 1))
    out = degrade(t, still, np.zeros((len(t), 3)), CLIPPING, np.random.default_rng(1))
    times = np.array([s.t_s for s in out])
    dts = np.diff(times)
    assert np.median(dts) == pytest.approx(0.04)
    assert dts.max() == pytest.approx(0.56) and not np.any((times >= 40.0) & (times < 40.5))
    assert out[-1].dt_s == pytest.approx(0.04)
    # the 87 Hz line shows at 12 Hz in the 25 Hz samples (and the 143 Hz one at 7 Hz)
    x = np.array([s.accel_mps2[0] for s in out if s.t_s < 40.0])
    spectrum = np.abs(np.fft.rfft(x - x.mean()))
    freqs = np.fft.rfftfreq(len(x), 0.04)
    peaks = sorted(freqs[np.argsort(spectrum)[-2:]])
    assert peaks == pytest.approx([7.0, 12.0], abs=0.05)
    frac = clipped_fraction(out, CLIPPING)
    assert 0.0 < frac < 0.3
    assert max(abs(s.accel_mps2[2]) for s in out) <= CLIPPING.accel_clip_mps2


def test_no_spoofing_claimed_on_healthy_gnss_with_a_vibrating_imu(traj) -> None:
    """Monte Carlo, 4 seeds: the INS must know how poor the degraded IMU is (the noise measured
    from the data, the autopilot's attitude fused), so healthy GNSS never looks like a spoof;
    and the stated sigma covers the error."""
    params = NavParams()
    truth = Truth(traj)
    claims, outside = 0, 0
    for seed in range(4):
        rng = np.random.default_rng(100 + seed)
        imu = sensors.simulate_imu(traj, sensors.ImuErrors.from_params(params), rng)
        samples = degrade(traj.t_s[1:], imu.accel_mps2, imu.gyro_radps, VIBRATING, rng)
        gnss = sensors.simulate_gnss(traj, sensors.GnssConfig.from_params(
            params, report_sigmas=True), rng).fixes
        pipe = Pipeline(params, InitConfig(mode="gnss"))
        j, next_att = 0, 0.0
        for s in samples:
            if s.t_s >= next_att:  # the autopilot's ATTITUDE at 10 Hz, 0.2 deg of error
                k = round((s.t_s - traj.t_s[0]) / traj.dt_s)
                pipe.attitude(s.t_s, traj.euler_rad[k] + rng.normal(0.0, math.radians(0.2), 3))
                next_att = s.t_s + 0.1
            pipe.imu(s)
            while j < len(gnss) and gnss[j].t_s <= s.t_s:
                pipe.gnss(gnss[j])
                j += 1
                claims += pipe.gnss_status == "spoof_suspected"
        nav = pipe.state()
        assert nav is not None and pipe.status == "navigating"
        err = truth.horizontal_error_m(nav.t_s, nav.lat_deg, nav.lon_deg)
        outside += err > 3.0 * math.sqrt(nav.cov[0, 0] + nav.cov[1, 1])
    assert claims == 0
    assert outside == 0
