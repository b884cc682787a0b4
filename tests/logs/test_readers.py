"""Log readers on the real fixtures, on generated logs, and on truncated / damaged copies."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import numpy as np
import pytest

from companion.logs import LogError, detect_format, read_log
from companion.logs.csvpair import read_csv_pair
from companion.logs.dataflash import read_dataflash
from companion.logs.rtklib import fit_clock, read_pos, read_time_tag
from companion.logs.tlog import read_tlog
from companion.logs.ulog import ULOG_HEADER_LEN, read_ulog


def _cut(src: Path, dst: Path, n: int) -> Path:
    dst.write_bytes(src.read_bytes()[:n])
    return dst


def test_dataflash_fixture_streams_and_ekf_reference(bin_path: Path) -> None:
    d = read_dataflash(bin_path)
    assert len(d.imu) == 45 and len(d.gnss) == 5 and len(d.baro) == 8
    assert d.reference is not None and d.reference.source == "NKF1" and len(d.reference) == 24
    # at rest on the ground: specific force ~ -g on body z (FRD)
    assert -10.2 < d.imu[0].accel_mps2[2] < -9.4
    assert all(b.t_s > a.t_s for a, b in zip(d.imu, d.imu[1:], strict=False))
    fix = d.gnss[0]
    assert fix.sigma_h_m == pytest.approx(1.61) and fix.fix_type == 3
    # the EKF solution sits within metres of GPS
    assert abs(d.reference.lat_deg[0] - fix.lat_deg) < 1e-4
    # the shared fixture itself stops inside a message
    assert any("truncated" in i.what for i in d.issues)


def test_dataflash_cut_at_an_odd_byte_keeps_what_parsed(tmp_path: Path, bin_path: Path) -> None:
    cut = _cut(bin_path, tmp_path / "cut.BIN", 40001)
    d = read_dataflash(cut)
    assert 0 < len(d.imu) < 45
    trunc = [i for i in d.issues if "truncated" in i.what]
    assert trunc and trunc[0].where.startswith("byte ")
    assert int(trunc[0].where.split()[1]) <= 40001


def test_dataflash_damaged_bytes_reported_with_offset(tmp_path: Path, bin_path: Path) -> None:
    blob = bytearray(bin_path.read_bytes())
    for i in range(30000, 30040):
        blob[i] ^= 0xFF
    p = tmp_path / "flip.BIN"
    p.write_bytes(bytes(blob))
    d = read_dataflash(p)
    skipped = [i for i in d.issues if "damaged" in i.what]
    assert skipped, d.issues
    offset = int(skipped[0].where.split()[1])
    assert 29900 <= offset <= 30040
    assert len(d.imu) == 45  # the damage was in parameters, every IMU sample survives


def test_not_a_log_is_a_clear_error(tmp_path: Path) -> None:
    p = tmp_path / "x.bin"
    p.write_bytes(b"hello world, not a log" * 10)
    with pytest.raises(LogError, match="unknown log format"):
        read_log(p)
    with pytest.raises(LogError, match="not a DataFlash"):
        read_dataflash(p)
    with pytest.raises(LogError, match="not a ULog"):
        read_ulog(p)


def test_ulog_fixture_heights_and_reference(ulg_path: Path) -> None:
    d = read_ulog(ulg_path)
    assert len(d.imu) == 1298 and len(d.gnss) == 32
    assert d.meta["undulation_m"] == pytest.approx(39.95, abs=0.05)
    # GNSS heights are ellipsoidal: MSL 66.8 m + N
    assert d.gnss[0].height_m == pytest.approx(106.766, abs=1e-3)
    ref = d.reference
    assert ref is not None and ref.source == "vehicle_local_position"
    # PX4 never had a horizontal position here: position NaN, attitude present
    assert np.isnan(ref.lat_deg).all() and np.isfinite(ref.euler_deg[:, 0]).all()
    assert 0.004 < d.imu[10].dt_s < 0.006  # 200 Hz once logging runs


def test_ulog_truncated_at_an_odd_byte(tmp_path: Path, ulg_path: Path) -> None:
    cut = _cut(ulg_path, tmp_path / "cut.ulg", 500001)
    d = read_ulog(cut)
    assert 0 < len(d.imu) < 1298
    trunc = [i for i in d.issues if "truncated" in i.what]
    assert trunc and "byte 49" in trunc[0].where


def test_ulog_damaged_message_header_located(tmp_path: Path, ulg_path: Path) -> None:
    blob = bytearray(ulg_path.read_bytes())
    offset, target = ULOG_HEADER_LEN, None
    for index in range(3000):  # walk to message 3000 and break its type byte
        size = struct.unpack_from("<H", blob, offset)[0]
        if index == 2999:
            target = offset
        offset += 3 + size
    assert target is not None
    blob[target + 2] = 0x01
    p = tmp_path / "flip.ulg"
    p.write_bytes(bytes(blob))
    d = read_ulog(p)
    damaged = [i for i in d.issues if "damaged" in i.what]
    assert damaged and damaged[0].where.startswith(f"byte {target} ")
    assert len(d.imu) > 1000


def test_tlog_decoded_like_a_live_link(tlog_path: Path) -> None:
    d = read_tlog(tlog_path)
    assert d.meta["imu_source"] == "RAW_IMU" and d.meta["autopilot"] == "ardupilot"
    assert len(d.imu) > 250 and len(d.gnss) >= 29
    assert d.imu[5].accel_mps2[2] == pytest.approx(-9.80665, abs=0.3)
    assert d.gnss[0].sigma_h_m == pytest.approx(1.5) and math.isnan(d.gnss[0].vel_ned_mps[2])
    assert d.reference is not None and len(d.reference) > 50
    assert not d.issues


def test_tlog_with_highres_imu_in_si_units(make_tlog, tmp_path: Path) -> None:
    d = read_tlog(make_tlog(tmp_path / "hr.tlog", imu_message="HIGHRES_IMU"))
    assert d.meta["imu_source"] == "HIGHRES_IMU"
    accel = np.array([s.accel_mps2 for s in d.imu])
    assert accel[:, 2].mean() == pytest.approx(-9.80665, abs=0.02)
    assert np.all(np.abs(np.array([s.gyro_radps for s in d.imu])) < 0.02)


def test_tlog_truncated_and_damaged(tmp_path: Path, tlog_path: Path) -> None:
    blob = tlog_path.read_bytes()
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(blob[: len(blob) // 2 + 7])
    d = read_tlog(cut)
    assert 100 < len(d.imu) < 200
    assert any("truncated" in i.what for i in d.issues)
    damaged = bytearray(blob)
    for i in range(5000, 5030):
        damaged[i] ^= 0xFF
    p = tmp_path / "flip.tlog"
    p.write_bytes(bytes(damaged))
    d = read_tlog(p)
    assert any("damaged" in i.what for i in d.issues)
    assert len(d.imu) > 280


def _write_csv_pair(tmp_path: Path) -> tuple[Path, Path]:
    imu = tmp_path / "imu.csv"
    rows = ["# generic CSV pair", "t_s,ax,ay,az,gx,gy,gz,extra"]
    for k in range(300):
        rows.append(f"{k * 0.01:.2f},0.0,0.0,-9.80665,0.0,0.0,0.0,7")
    rows.insert(50, "oops,1,2,3,4,5,6,7")
    imu.write_text("\n".join(rows) + "\n")
    gnss = tmp_path / "gnss.csv"
    g = ["t_s,lat_deg,lon_deg,alt_m,vn_mps,ve_mps,vd_mps,sigma_h_m"]
    g += [f"{k * 0.2:.1f},47.0,8.0,500.0,0,0,0,1.5" for k in range(15)]
    g.append("3.0,147.0,8.0,500.0,,,,")  # off the globe
    gnss.write_text("\n".join(g) + "\n")
    return imu, gnss


def test_csv_pair_reads_and_counts_bad_rows(tmp_path: Path) -> None:
    imu, gnss = _write_csv_pair(tmp_path)
    assert detect_format(imu) == "csv"
    d = read_csv_pair(imu, gnss, undulation_m=10.0)
    assert len(d.imu) == 300 and len(d.gnss) == 15
    assert d.gnss[0].height_m == pytest.approx(510.0) and d.gnss[0].sigma_h_m == 1.5
    assert math.isnan(d.gnss[0].sigma_v_m)
    assert any("line" in i.where and "unparsable" in i.what for i in d.issues)
    assert any("outside the globe" in i.what for i in d.issues)


def test_csv_missing_column_is_an_error(tmp_path: Path) -> None:
    p = tmp_path / "imu.csv"
    p.write_text("t_s,ax,ay,az\n0,0,0,-9.8\n")
    with pytest.raises(LogError, match="lacks column"):
        read_csv_pair(p, None)


def test_rtklib_pos_and_time_tag(tmp_path: Path) -> None:
    pos = tmp_path / "a.pos"
    pos.write_text(
        "%  GPST latitude(deg) ...\n"
        "2025/07/08 19:34:18.499 40.1 -105.1 1601.47 1 21 0.01 0.01 0.01 0 0 0 0 0 "
        "0.5 -0.25 0.125 0.05 0.05 0.05 0 0 0\n")
    p = read_pos(pos)
    assert p.q[0] == 1 and p.vel_ned_mps[0] == pytest.approx([0.5, -0.25, -0.125])
    assert p.t_s[0] % 60 == pytest.approx(18.499)
    tag = tmp_path / "imu.csv.tag"
    header = b"TIMETAG RTKLIB demo5".ljust(60, b"\0") + struct.pack("<I", 123)
    tag.write_bytes(header + struct.pack("<Id", 1000, 0.5) + struct.pack("<4I", 10, 40, 20, 80))
    t = read_time_tag(tag)
    assert t.start_gpst_s == 1000.5 and list(t.tick_ms) == [10, 20] and list(t.file_pos) == [40, 80]


def test_fit_clock_follows_the_earliest_arrivals() -> None:
    rng = np.random.default_rng(3)
    t_imu = np.arange(0, 300, 0.01)
    true = 5000.0 + (1 + 20e-6) * t_imu
    arrival = true + 0.004 + rng.exponential(0.01, len(t_imu))
    a, b, delay = fit_clock(t_imu, arrival)
    assert (b - 1) * 1e6 == pytest.approx(20, abs=1.0)
    assert abs(a + b * 150 - (5000 + (1 + 20e-6) * 150)) < 0.006
    assert 0 < delay < 0.02
