"""``companion replay --gnss-outage``: parsing, the cut, and the end-of-cut error report."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from support.logfiles import write_moving_csv

from companion.cli import main
from companion.replay.estimates import Estimates
from companion.replay.outage import Outage, check_disjoint, cut_gnss, parse_outages
from companion.types import GnssFix


def test_outages_parse_as_pairs_and_refuse_bad_text() -> None:
    assert parse_outages("10,40") == [Outage(10.0, 40.0)]
    assert parse_outages("1,2,5,7.5") == [Outage(1.0, 2.0), Outage(5.0, 7.5)]
    for bad in ("10", "40,10", "a,b", "1,nan", ""):
        with pytest.raises(ValueError):
            parse_outages(bad)
    with pytest.raises(ValueError, match="overlap"):
        check_disjoint([Outage(0.0, 10.0), Outage(5.0, 20.0)])


def test_cut_withholds_only_the_fixes_inside_each_outage() -> None:
    fixes = [GnssFix(t, 47.0, 8.0, 500.0) for t in np.arange(0.0, 10.0, 0.5)]
    kept, removed = cut_gnss(fixes, [Outage(2.0, 4.0), Outage(6.0, 6.5)])
    assert [f.t_s for f in removed[0]] == [2.0, 2.5, 3.0, 3.5]
    assert [f.t_s for f in removed[1]] == [6.0]
    assert len(kept) == len(fixes) - 5 and all(not 2.0 <= f.t_s < 4.0 for f in kept)


def test_replay_reports_the_error_at_the_end_of_each_cut(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    imu, gnss = write_moving_csv(tmp_path, seconds=30.0)
    rep, out = tmp_path / "rep", tmp_path / "est.csv"
    rc = main(["replay", str(imu), "--gnss", str(gnss), "--report", str(rep), "--out", str(out),
               "--gnss-outage", "10,15", "--gnss-outage", "20,22"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert err.count("GNSS outage") == 2
    cuts = json.loads((rep / "summary.json").read_text())["gnss_outages"]
    assert [(c["start_s"], c["end_s"], c["fixes_removed"]) for c in cuts] == [
        (10.0, 15.0, 25), (20.0, 22.0, 10)]
    est = Estimates.read_csv(out)
    t = est.col("t_s")
    sigma_h = np.hypot(est.col("sigma_north_m"), est.col("sigma_east_m"))
    for c in cuts:
        # the withheld fix compared is the last inside the cut; the INS coasted, so its stated
        # sigma grew from what it was when the cut began; a clean straight flight stays inside
        assert c["end_s"] - 0.5 < c["t_s"] < c["end_s"]
        before = sigma_h[t < c["start_s"]][-1]
        assert math.isfinite(c["error_h_m"]) and c["sigma_h_m"] > 1.1 * before
        assert c["within_3sigma"]
    assert "GNSS outages" in (rep / "summary.md").read_text()


def test_bad_outage_is_an_argument_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    imu, gnss = write_moving_csv(tmp_path, seconds=2.0)
    with pytest.raises(SystemExit) as exc:
        main(["replay", str(imu), "--gnss", str(gnss), "--gnss-outage", "5,1"])
    assert exc.value.code == 2
    assert "must be before" in capsys.readouterr().err
    assert main(["replay", str(imu), "--gnss", str(gnss), "--gnss-outage", "0,5",
                 "--gnss-outage", "4,6"]) == 2
