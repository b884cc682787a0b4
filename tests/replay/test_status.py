"""The replay status names what happened; kilometres from a healthy GNSS are not "navigating"."""

from __future__ import annotations

import numpy as np

from companion.replay.estimates import COLUMNS, Estimates
from companion.replay.status import describe
from companion.types import GnssFix

LAT, LON = 47.0, 8.0


def _estimates(north_off_m: float, sigma_m: float = 1.0) -> Estimates:
    row = np.zeros(len(COLUMNS))
    row[COLUMNS.index("t_s")] = 10.0
    row[COLUMNS.index("lat_deg")] = LAT + north_off_m / 111_200.0
    row[COLUMNS.index("lon_deg")] = LON
    row[COLUMNS.index("sigma_north_m")] = row[COLUMNS.index("sigma_east_m")] = sigma_m
    return Estimates(row[None, :])


GNSS = [GnssFix(9.8, LAT, LON, 500.0, sigma_h_m=1.0)]


def test_a_clean_run_is_navigating() -> None:
    assert describe("navigating", "good", {"gnss_accepted": 100}, _estimates(0.5),
                    GNSS) == "navigating"


def test_resets_inconsistencies_and_claims_are_named() -> None:
    status = describe("navigating", "good", {"reset_diverged": 1, "gnss_followed_inconsistent": 3,
                                             "gnss_spoof_suspected": 2}, _estimates(0.5), GNSS)
    assert status == ("navigating; 1 reset(s) (diverged 1x); GNSS followed after an "
                      "inconsistency (INS re-aligned) 3x; GNSS spoofing suspected 2x")


def test_kilometres_from_gnss_are_diverged_not_navigating() -> None:
    status = describe("navigating", "good", {}, _estimates(4700.0, sigma_m=30.0), GNSS)
    assert status.startswith(("diverged: 4699 m from the last GNSS fix", "diverged: 4700 m"))
    # within its own 3 sigma plus the fix's it is navigating, however large
    assert describe("navigating", "good", {}, _estimates(100.0, sigma_m=40.0),
                    GNSS) == "navigating"


def test_far_from_an_excluded_gnss_is_the_monitor_verdict() -> None:
    status = describe("navigating", "spoof_suspected", {"gnss_spoof_suspected": 1},
                      _estimates(4700.0), GNSS)
    assert status.startswith("navigating;") and "GNSS excluded at the end" in status
