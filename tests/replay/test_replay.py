"""End-to-end replays through the CLI and the runner: fixtures, generated logs, bad inputs."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from support.logfiles import MOVING_H0 as H0
from support.logfiles import MOVING_LAT0 as LAT0
from support.logfiles import MOVING_LON0 as LON0
from support.logfiles import write_moving_csv

from companion.cli import main
from companion.core.initializer import InitConfig
from companion.logs import read_log
from companion.logs.model import Reference
from companion.replay.compare import compare, summarize, wrap_deg
from companion.replay.estimates import COLUMNS, Estimates, euler_sigma_rad
from companion.replay.runner import choose_init, run_replay


def test_csv_replay_cli_writes_estimates_and_report(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    imu, gnss = write_moving_csv(tmp_path)
    out, rep = tmp_path / "est.csv", tmp_path / "rep"
    rc = main(["replay", str(imu), "--gnss", str(gnss), "--out", str(out), "--report", str(rep)])
    assert rc == 0, capsys.readouterr().err
    est = Estimates.read_csv(out)
    header = out.read_text().splitlines()[0].split(",")
    assert tuple(header) == COLUMNS
    assert len(est) > 150
    # the filter follows the straight northbound track
    assert np.all(np.abs(est.col("lon_deg") - LON0) < 2e-6)
    assert np.all(np.abs(est.col("vn_mps")[-20:] - 5.0) < 0.2)
    assert np.all(np.abs(est.col("yaw_deg")[-20:] % 360 - 0.0) < 3.0)
    assert np.all(np.isfinite(est.table)) and np.all(est.table[:, 10:] > 0)
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["started_how"] == "gnss+course" and summary["gnss_accepted"] > 50
    for name in ("track.png", "innovations.png", "summary.md"):
        assert (rep / name).stat().st_size > 0


def test_replay_is_deterministic(tmp_path: Path) -> None:
    imu, gnss = write_moving_csv(tmp_path, seconds=8.0)
    data = read_log(imu, gnss_csv=gnss)
    a = run_replay(data, every_s=0.1).estimates.table
    b = run_replay(read_log(imu, gnss_csv=gnss), every_s=0.1).estimates.table
    assert np.array_equal(a, b)


def test_px4_static_log_aligns_statically(ulg_path: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture) -> None:
    rep = tmp_path / "rep"
    rc = main(["replay", str(ulg_path), "--out", str(tmp_path / "e.csv"), "--report", str(rep)])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((rep / "summary.json").read_text())
    assert summary["init_mode"] == "static" and summary["started_how"] == "static"
    ref = summary["reference"]
    assert ref["source"] == "vehicle_local_position"
    # levelling from the accelerometers agrees with PX4's own attitude
    assert ref["roll_rms_deg"] < 1.0 and ref["pitch_rms_deg"] < 1.0


def test_one_second_log_is_too_short_to_align(bin_path: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    rc = main(["replay", str(bin_path), "--out", str(tmp_path / "e.csv")])
    err = capsys.readouterr().err
    assert rc == 3 and "too short to align" in err
    assert not (tmp_path / "e.csv").exists()


def test_ardupilot_log_started_from_attitude_matches_nkf1(bin_path: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    rc = main(["replay", str(bin_path), "--init", "gnss", "--report", str(tmp_path / "r")])
    assert rc == 0, capsys.readouterr().err
    ref = json.loads((tmp_path / "r" / "summary.json").read_text())["reference"]
    assert ref["source"] == "NKF1"
    assert ref["h_rms_m"] < 1.0 and ref["yaw_rms_deg"] < 1.0


def test_truncated_log_replays_what_parsed(bin_path: Path, tmp_path: Path,
                                           capsys: pytest.CaptureFixture) -> None:
    cut = tmp_path / "cut.BIN"
    cut.write_bytes(bin_path.read_bytes()[:50001])
    rc = main(["replay", str(cut), "--init", "gnss"])
    err = capsys.readouterr().err
    assert rc in (0, 3) and "truncated" in err and "byte" in err


def test_nothing_usable_exits_one(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(range(256)) * 4)
    assert main(["replay", str(junk)]) == 1
    assert "companion replay" in capsys.readouterr().err
    empty = tmp_path / "empty.BIN"
    empty.write_bytes(b"")
    assert main(["replay", str(empty), "--format", "dataflash"]) == 1


def test_tlog_replay_through_the_pipeline(tlog_path: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "e.csv"
    rc = main(["replay", str(tlog_path), "--out", str(out), "--report", str(tmp_path / "r")])
    assert rc == 0, capsys.readouterr().err
    est = Estimates.read_csv(out)
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["started_how"] == "static"
    assert np.all(np.abs(est.col("lat_deg") - 47.397742) < 2e-5)
    assert summary["reference"]["h_rms_m"] < 2.0


def test_static_choice_needs_a_log_at_rest(make_tlog, tmp_path: Path) -> None:
    still = read_log(make_tlog(tmp_path / "still.tlog"))
    moving = read_log(make_tlog(tmp_path / "moving.tlog", speed_mps=8.0))
    assert choose_init(still, InitConfig()).mode == "static"
    assert choose_init(moving, InitConfig()).mode == "auto"


def test_compare_known_offsets() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    table = np.zeros((len(t), len(COLUMNS)))
    table[:, 0] = t
    table[:, 1], table[:, 2], table[:, 3] = LAT0 + 1e-5, LON0, H0 + 2.0
    table[:, 9] = 359.0
    table[:, 10:] = 1.0
    ref = Reference("truth", t[::3], np.full(34, LAT0), np.full(34, LON0), np.full(34, H0),
                    np.zeros((34, 3)), np.tile([0.0, 0.0, 1.0], (34, 1)))
    c = compare(Estimates(table), ref)
    assert c.d_ned_m[:, 0] == pytest.approx(1.1118, abs=2e-3)  # 1e-5 deg of latitude at 47 deg
    assert c.d_ned_m[:, 2] == pytest.approx(-2.0)
    assert c.d_euler_deg[:, 2] == pytest.approx(-2.0)  # 359 - 1 wraps to -2
    s = summarize(c)
    assert s["within_3sigma_north"] == 1.0 and s["within_3sigma_down"] == 1.0
    assert wrap_deg(np.array([190.0]))[0] == pytest.approx(-170.0)


def test_euler_sigma_of_a_pure_heading_error() -> None:
    cov = np.diag([0.0, 0.0, 0.01**2])
    s = euler_sigma_rad(np.array([0.0, 0.0, 1.0]), cov)
    assert s == pytest.approx([0.0, 0.0, 0.01], abs=1e-12)


def test_realtime_pacing_gives_the_same_estimates(tmp_path: Path) -> None:
    imu, gnss = write_moving_csv(tmp_path, seconds=1.5)
    fast = run_replay(read_log(imu, gnss_csv=gnss), every_s=0.1).estimates.table
    paced = run_replay(read_log(imu, gnss_csv=gnss), every_s=0.1, realtime=True)
    assert np.array_equal(fast, paced.estimates.table)


def test_progress_bar_only_on_a_terminal() -> None:
    import io

    from companion.replay.progress import ProgressBar

    quiet = io.StringIO()
    ProgressBar("x", quiet)(0.5)
    assert quiet.getvalue() == ""
    shown = io.StringIO()
    bar = ProgressBar("replaying", shown, enabled=True)
    bar(0.25)
    bar(1.0)
    bar.close()
    assert "replaying" in shown.getvalue() and "100.0%" in shown.getvalue()


def test_recording_replays_exactly_through_the_cli(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture) -> None:
    """A recording made as ``companion run`` makes one replays to its own estimates."""
    from companion.core.pipeline import Pipeline, PipelineOptions
    from companion.nav.params import NavParams
    from companion.recorder.config import RecorderConfig
    from companion.recorder.meta import pipeline_meta
    from companion.recorder.recorder import Recorder

    imu, gnss = write_moving_csv(tmp_path, seconds=6.0)
    data = read_log(imu, gnss_csv=gnss)
    recorder = Recorder(RecorderConfig(directory=str(tmp_path / "rec"), segment_mb=1.0,
                                       budget_mb=16.0, min_free_mb=0.0, state_rate_hz=10.0))
    pipe = Pipeline(NavParams(), InitConfig(), PipelineOptions(record=True),
                    events=recorder.event_sink())
    assert recorder.start(pipeline_meta(pipe))
    fixes = iter(data.gnss)
    fix = next(fixes, None)
    for k, sample in enumerate(data.imu):
        pipe.imu(sample)
        while fix is not None and fix.t_s <= sample.t_s:
            pipe.gnss(fix)
            fix = next(fixes, None)
        state = pipe.state() if k % 10 == 0 else None
        if state is not None:
            recorder.record_state(state)
    recorder.stop()
    out = tmp_path / "e.csv"
    rc = main(["replay", str(recorder.session_dir), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "horizontal RMS 0.000 m" in err  # identical to the recorded estimates
    assert len(Estimates.read_csv(out)) > 30


def test_vehicle_constraints_from_the_config_reach_the_replay(
        tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``[nav] vehicle_nhc/vehicle_zupt`` in the config: the replay applies them through the
    pipeline at 10 Hz. This drive is so smooth (constant velocity, white IMU noise) that the
    rest detector cannot tell it from rest: the ZUPT's gate refuses those epochs (counted), and
    the solution still follows the 5 m/s track."""
    imu, gnss = write_moving_csv(tmp_path, seconds=10.0)
    cfg = tmp_path / "car.toml"
    cfg.write_text("[nav]\nvehicle_nhc = true\nvehicle_zupt = true\n")
    out, rep = tmp_path / "est.csv", tmp_path / "rep"
    rc = main(["replay", str(imu), "--gnss", str(gnss), "--config", str(cfg), "--out", str(out),
               "--report", str(rep)])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads((rep / "summary.json").read_text())
    pipe, filt = summary["counters"], summary["filter_counters"]
    assert pipe["vehicle_stationary"] + pipe.get("vehicle_moving", 0) > 80
    assert filt["zupt_gate"] == pipe["vehicle_stationary"] and "zupt_accepted" not in filt
    assert filt.get("nhc_accepted", 0) == pipe.get("vehicle_moving", 0)
    est = Estimates.read_csv(out)
    assert np.all(np.abs(est.col("vn_mps")[-20:] - 5.0) < 0.2)


def test_replay_with_constraints_is_deterministic(tmp_path: Path) -> None:
    from companion.nav.params import NavParams

    imu, gnss = write_moving_csv(tmp_path, seconds=8.0)
    params = NavParams(vehicle_nhc=True, vehicle_zupt=True, vehicle_zaru=True)
    runs = [run_replay(read_log(imu, gnss_csv=gnss), params, every_s=0.1) for _ in range(2)]
    assert np.array_equal(runs[0].estimates.table, runs[1].estimates.table)
    assert runs[0].constraints == runs[1].constraints and len(runs[0].constraints) > 50


def test_csv_replay_with_wheel_speed(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """--speed adds a wheel-speed file to any log: fused at its own times, an out-of-range
    value a counted rejection, an unparsable row a reported issue."""
    imu, gnss = write_moving_csv(tmp_path)
    rows = ["t_s,speed_mps,sigma_mps"] + [f"{0.1 * k:.1f},5.0,0.05" for k in range(1, 200)]
    rows[50] = "5.0,500.0,0.05"  # a broken sensor: refused by the filter
    rows[60] = "6.0,fast,0.05"  # not a number: skipped by the reader
    speed = tmp_path / "speed.csv"
    speed.write_text("\n".join(rows) + "\n")
    out, rep = tmp_path / "est.csv", tmp_path / "rep"
    rc = main(["replay", str(imu), "--gnss", str(gnss), "--speed", str(speed), "--out", str(out),
               "--report", str(rep)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "speed.csv line 62" in err and "198 wheel speed" in err
    summary = json.loads((rep / "summary.json").read_text())
    counters = summary["counters"]
    assert counters["speed_rejected_speed_out_of_range"] == 1
    assert counters["speed_accepted"] > 150
    assert summary["wheel_speeds"] == 198 and math.isnan(summary["wheel_speed_scale"])
    est = Estimates.read_csv(out)
    assert np.all(np.abs(est.col("vn_mps")[-20:] - 5.0) < 0.1)


def test_missing_wheel_speed_file_is_an_error(tmp_path: Path,
                                              capsys: pytest.CaptureFixture) -> None:
    imu, gnss = write_moving_csv(tmp_path, seconds=2.0)
    rc = main(["replay", str(imu), "--gnss", str(gnss), "--speed", str(tmp_path / "none.csv")])
    assert rc == 1 and "cannot read" in capsys.readouterr().err


def test_replay_reports_the_wheel_speed_scale(tmp_path: Path) -> None:
    """With the scale state on, a wheel reading 2 % fast is calibrated against GNSS and the
    report gives the estimate with its sigma."""
    from companion.logs.csvpair import read_speed_csv
    from companion.nav.params import NavParams
    from companion.replay.report import build_summary, summary_markdown

    imu, gnss = write_moving_csv(tmp_path)
    speed = tmp_path / "speed.csv"
    speed.write_text("t_s,speed_mps,sigma_mps\n"
                     + "".join(f"{0.1 * k:.1f},{1.02 * 5.0:.3f},0.02\n" for k in range(1, 200)))
    data = read_log(imu, gnss_csv=gnss)
    data.speed = read_speed_csv(speed, data.issues)
    result = run_replay(data, NavParams(vehicle_speed_scale_state=True), every_s=0.1)
    assert abs(result.speed_scale - 0.02) < 3.0 * result.speed_scale_sigma
    assert result.speed_scale_sigma < 0.005
    text = summary_markdown(build_summary(data, result, None, "gnss"))
    assert f"| wheel speed scale error (1-sigma) | {result.speed_scale:+.4%}" in text


@pytest.mark.parametrize("where", ["imu_row", "speed_row", "imu_header"])
def test_non_utf8_csv_is_a_counted_row_or_one_error_line(tmp_path: Path, capfd, where) -> None:
    """A stray non-UTF-8 byte: a row holding it is skipped and counted; a header holding it is
    one error line; never a traceback."""
    imu, gnss = write_moving_csv(tmp_path, seconds=8.0)
    speed = tmp_path / "speed.csv"
    speed.write_text("t_s,speed_mps,sigma_mps\n" + "".join(f"{0.1 * k:.1f},5.0,0.05\n"
                                                            for k in range(1, 60)))
    target = speed if where == "speed_row" else imu
    lines = target.read_bytes().split(b"\n")
    k = 0 if where == "imu_header" else 20
    lines[k] = lines[k][:3] + b"\xff\xfe" + lines[k][3:]
    target.write_bytes(b"\n".join(lines))
    rc = main(["replay", str(imu), "--format", "csv", "--gnss", str(gnss), "--speed", str(speed),
               "--out", str(tmp_path / "e.csv")])
    err = capfd.readouterr().err
    assert "Traceback" not in err and "UnicodeDecodeError" not in err
    if where == "imu_header":
        assert rc == 1 and "header lacks column" in err
    else:
        assert rc == 0 and re.search(rf"{target.name} line \d+: unparsable row", err)


def _shift_after(path: Path, t0_s: float, by_s: float) -> None:
    """Every row at or after ``t0_s`` moved ``by_s`` later: a gap in the log."""
    head, *rows = path.read_text().splitlines()
    out = [head]
    for row in rows:
        t_s, rest = row.split(",", 1)
        out.append(f"{float(t_s) + (by_s if float(t_s) >= t0_s else 0.0):.2f},{rest}")
    path.write_text("\n".join(out) + "\n")


@pytest.mark.parametrize("gnss_after_gap", [False, True])
def test_huge_imu_gap_is_reported_never_a_silent_half(tmp_path: Path, capfd,
                                                      gnss_after_gap) -> None:
    """A 1e6 s IMU gap at 10 s of 20: with GNSS after it the filter starts again and every
    stretch has estimates (exit 0); without, the replay says where the estimates stop and exits
    4, the estimates written up to there."""
    imu, gnss = write_moving_csv(tmp_path, seconds=20.0)
    _shift_after(imu, 10.0, 1e6)
    if gnss_after_gap:
        _shift_after(gnss, 10.0, 1e6)
    out = tmp_path / "e.csv"
    rc = main(["replay", str(imu), "--format", "csv", "--gnss", str(gnss), "--out", str(out)])
    err = capfd.readouterr().err
    t = Estimates.read_csv(out).col("t_s")
    if gnss_after_gap:
        assert rc == 0 and "INCOMPLETE" not in err
        assert t[-1] > 1e6 + 19.0
    else:
        assert rc == 4 and t[-1] < 10.0
        assert re.search(r"INCOMPLETE: no estimates from t=1000011\.\d+ to t=1000019\.990 s; "
                         r"longest IMU gap 1e\+06 s at t=9\.990 s .*did not start again", err)


def test_coverage_holes_and_gaps() -> None:
    from companion.replay.coverage import holes, imu_gaps

    imu = np.concatenate([np.arange(0.0, 10.0, 0.01), np.arange(30.0, 40.0, 0.01)])
    est = np.concatenate([np.arange(0.0, 5.0, 0.1), np.arange(30.5, 40.0, 0.1)])
    assert imu_gaps(imu) == [(pytest.approx(9.99), pytest.approx(20.01))]
    found = holes(imu, est, 1.0)
    assert len(found) == 1 and found[0] == (pytest.approx(5.91), pytest.approx(9.99))
    assert holes(imu, np.arange(0.0, 40.0, 0.1), 1.0) == []
