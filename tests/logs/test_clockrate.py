"""The boot clock measured against GPS time: a wrong-running clock (the Erle PXF's 12/13) is
seen and every time stamp put on GPS seconds; a sound one, or pairs that cannot tell, are left."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.logs import read_log
from companion.logs.clockrate import BootClock, measure_boot_clock, needs_rescale
from tests.support.logfiles import write_dataflash

ERLE_RATE = 12.0 / 13.0


def _issues(d: object) -> str:
    return "\n".join(f"{i.where}: {i.what}" for i in d.issues)


def test_slow_boot_clock_is_rescaled_to_gps_seconds(tmp_path: Path) -> None:
    d = read_log(write_dataflash(tmp_path / "pxf.BIN", era=3, seconds=30.0,
                                 boot_per_gps=ERLE_RATE))
    assert d.meta["boot_per_gps"] == pytest.approx(ERLE_RATE, rel=1e-4)
    assert "boot clock runs at 0.92308 of GPS time" in _issues(d)
    t_imu = np.array([s.t_s for s in d.imu])
    t_gnss = np.array([f.t_s for f in d.gnss])
    # the sensors sample at 50 Hz and 5 Hz of real time; on the boot clock they were 54 and 5.4
    def step_s(t: np.ndarray) -> float:
        return float((t[-1] - t[0]) / (len(t) - 1))  # the stamps are whole boot milliseconds

    assert step_s(t_imu) == pytest.approx(0.02, rel=1e-3)
    assert step_s(t_gnss) == pytest.approx(0.2, rel=1e-3)
    assert step_s(np.array([a.t_s for a in d.attitude])) == pytest.approx(0.1, rel=1e-3)
    assert d.reference is not None and step_s(d.reference.t_s) == pytest.approx(0.1, rel=1e-3)
    # one time axis: the first GNSS fix, written with the first IMU sample, is stamped the
    # receiver's lag (0.2 s, tests/logs/test_gnss_lag.py) before it
    assert abs(t_imu[0] - t_gnss[0] - 0.2) < 0.05


def test_sound_boot_clock_is_left_alone(tmp_path: Path) -> None:
    d = read_log(write_dataflash(tmp_path / "ok.BIN", era=3, seconds=30.0))
    assert "boot_per_gps" not in d.meta and "boot clock" not in _issues(d)
    assert d.imu[1].t_s - d.imu[0].t_s == pytest.approx(0.02)


def test_pairs_that_cannot_tell_give_no_rate() -> None:
    gps = np.arange(200) * 0.2
    assert measure_boot_clock(gps[:20], gps[:20]) is None  # too few, too short
    jumpy = gps + np.where(np.arange(200) > 100, 30.0, 0.0)  # a GPS time that jumps
    assert measure_boot_clock(jumpy, gps) is None
    assert measure_boot_clock(np.full(200, np.nan), gps) is None
    crystal = measure_boot_clock(gps * (1 + 5e-5), gps)
    assert crystal is not None and not needs_rescale(crystal)
    assert needs_rescale(BootClock(ERLE_RATE))
    assert BootClock(0.5).gps_seconds(10.0) == pytest.approx(20.0)
