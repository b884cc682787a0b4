"""Fixes are stamped when the receiver measured them: the log stamp less ArduPilot's lag."""

from __future__ import annotations

from pathlib import Path

import pytest
from support.logfiles import write_dataflash, write_ulog

from companion.logs import read_log
from companion.logs.gnss_lag import receiver_lag_s

M8 = "u-blox 1 HW: 00080000 SW: EXT CORE 3.01 (107900)"


@pytest.mark.parametrize(("params", "texts", "instance", "lag_s"), [
    ({}, [M8], 0, 0.12),
    ({}, ["u-blox 1 HW: 000A0000 SW: ROM SPG 5.10 (7b202e)"], 0, 0.12),  # M10
    ({}, ["u-blox 1 HW: 00040007 SW: 7.03 (45969)"], 0, 0.22),  # u-blox 6
    ({}, ["GPS 1: detected as u-blox at 115200 baud"], 0, 0.22),  # generation never said
    ({}, [M8], 1, 0.2),  # the M8 is receiver 1, not receiver 2
    ({}, ["GPS 1: detected as NMEA"], 0, 0.2),
    ({"GPS_DELAY_MS": 250.0}, [M8], 0, 0.25),  # the parameter wins over the driver
    ({"GPS2_DELAY_MS": 90.0}, [M8], 1, 0.09),
    ({"GPS_DELAY_MS": 0.0}, [M8], 0, 0.12),  # 0 = the driver's own
])
def test_lag_follows_ardupilots_rules(params: dict[str, float], texts: list[str],
                                      instance: int, lag_s: float) -> None:
    lag, why = receiver_lag_s(params, texts, instance)
    assert lag == pytest.approx(lag_s) and why


@pytest.mark.parametrize(("params", "texts", "lag_s"), [
    ({}, (M8,), 0.12), ({"GPS_DELAY_MS": 300.0}, (M8,), 0.3), ({}, (), 0.2)])
def test_a_dataflash_fix_is_stamped_its_lag_before_it_was_logged(
        tmp_path: Path, params: dict[str, float], texts: tuple[str, ...], lag_s: float) -> None:
    d = read_log(write_dataflash(tmp_path / "lag.BIN", params=params, texts=texts))
    # the synthetic log writes a fix with every tenth IMU sample, both stamped 100 s + k/50 s
    imu_at_fix = [s.t_s for k, s in enumerate(d.imu) if k % 10 == 0]
    assert len(d.gnss) == len(imu_at_fix) == 20
    assert [f.t_s for f in d.gnss] == pytest.approx([t - lag_s for t in imu_at_fix])
    assert d.meta["gnss_lag"].startswith(f"{lag_s:.2f} s")


@pytest.mark.parametrize(("params", "lag_s"), [({}, 0.11), ({"EKF2_GPS_DELAY": 200.0}, 0.2)])
def test_a_ulog_fix_is_stamped_ekf2s_gnss_delay_before_its_timestamp(
        tmp_path: Path, params: dict[str, float], lag_s: float) -> None:
    d = read_log(write_ulog(tmp_path / "lag.ulg", params=params))
    imu_at_fix = [s.t_s for k, s in enumerate(d.imu) if k % 10 == 0]
    assert [f.t_s for f in d.gnss] == pytest.approx([t - lag_s for t in imu_at_fix], abs=1e-6)
    assert d.meta["gnss_lag"].startswith(f"{lag_s:.2f} s")
