"""DataFlash logs of every ArduPilot era, several sensor instances, no EKF origin, and damaged
FMT records: generated logs (so CI covers them) and the shared real logs where present."""

from __future__ import annotations

from pathlib import Path

import pytest
from support.logfiles import SHARED, need, write_dataflash

from companion.logs import read_log
from companion.logs.dataflash import read_dataflash

REAL = SHARED / "reallogs" / "ardupilot"


def _issues(d) -> str:
    return "\n".join(map(str, d.issues))


def test_one_damaged_byte_in_an_unused_fmt_keeps_the_file(tmp_path: Path) -> None:
    blob = bytearray(write_dataflash(tmp_path / "ok.BIN").read_bytes())
    at = blob.index(b"BCN\0")
    blob[at + 6] = 0xBD  # a format character DFReader does not know
    bad = tmp_path / "bcn.BIN"
    bad.write_bytes(bytes(blob))
    d = read_dataflash(bad)
    assert len(d.imu) == 200 and len(d.gnss) == 20 and d.reference is not None
    damaged = [i for i in d.issues if "damaged FMT" in i.what]
    assert len(damaged) == 1 and "BCN" in damaged[0].what
    assert damaged[0].where == f"byte {at - 5}"


def test_damaged_fmt_of_a_used_message_skips_its_messages_counted(tmp_path: Path) -> None:
    blob = bytearray(write_dataflash(tmp_path / "ok.BIN").read_bytes())
    at = blob.index(b"POS\0")
    blob[at + 5] = 0xFF
    bad = tmp_path / "pos.BIN"
    bad.write_bytes(bytes(blob))
    d = read_dataflash(bad)
    assert len(d.imu) == 200 and len(d.gnss) == 20
    assert any("damaged FMT" in i.what and "POS" in i.what for i in d.issues)
    assert any("damaged stretch(es) skipped" in i.what for i in d.issues), _issues(d)


@pytest.mark.parametrize("damage", [(b"GPS\0", b"Lat,", b"Lbt,"),    # a renamed column
                                    (b"ATT\0", b"Qfff", b"Qnff"),     # a number made text
                                    (b"IMU\0", b"TimeUS", b"TimeVS")])  # no time column
def test_a_used_fmt_that_names_or_types_a_column_wrong_skips_its_messages(
        tmp_path: Path, damage: tuple[bytes, bytes, bytes]) -> None:
    """A bit flip that leaves a sound-looking FMT (the fuzzing bench found ten): the messages
    it defines lack what the reader takes; they are skipped and counted, never AttributeError."""
    name, old, new = damage
    blob = bytearray(write_dataflash(tmp_path / "ok.BIN").read_bytes())
    at = blob.index(name)
    end = blob.index(old, at) + len(old)
    blob[end - len(old):end] = new
    bad = tmp_path / "renamed.BIN"
    bad.write_bytes(bytes(blob))
    d = read_dataflash(bad)
    kind = name.rstrip(b"\0").decode()
    skipped = [i for i in d.issues if i.what.startswith(f"{kind}: ")]
    assert skipped and all(i.what.endswith(": skipped") for i in skipped), _issues(d)
    assert any("message(s) of a damaged format skipped in all" in i.what for i in d.issues)
    assert (len(d.gnss), len(d.imu)) == ((0, 200) if kind == "GPS" else
                                        (20, 0) if kind == "IMU" else (20, 200))


def test_arducopter_3x_time_ms_and_gps_boot_time(tmp_path: Path) -> None:
    d = read_log(write_dataflash(tmp_path / "old.BIN", era=3))
    assert len(d.imu) == 200 and d.imu[0].t_s == pytest.approx(100.0)
    assert d.imu[1].t_s - d.imu[0].t_s == pytest.approx(0.02)
    # GPS TimeMS is the GPS time of week: the boot time T must be used
    # (less the 0.2 s lag ArduPilot gives a receiver of no known driver: tests/logs/test_gnss_lag)
    assert len(d.gnss) == 20 and d.gnss[0].t_s == pytest.approx(100.0 - 0.2)
    # no GPA in 3.x: the receiver's accuracy is UBX3's, not the 0.05 m/s default of a silent one
    assert (d.gnss[0].sigma_h_m, d.gnss[0].sigma_v_m) == pytest.approx((2.3, 4.0))
    assert d.gnss[-1].sigma_vel_mps == pytest.approx(0.6)
    assert d.reference is not None and d.reference.source == "AHR2"
    assert "no EKF origin (ORGN)" in _issues(d) and "reference from AHR2" in _issues(d)


def test_healthiest_imu_and_gnss_instances_are_chosen_and_said(tmp_path: Path) -> None:
    p = write_dataflash(tmp_path / "multi.BIN", imus=3, sick_imu=0, gps_instances=2, sick_gps=0)
    d = read_dataflash(p)
    assert d.meta["imu"].startswith("IMU instance 1, the healthiest of 3")
    assert d.meta["gnss"].startswith("GNSS instance 1, the healthiest of 2")
    assert all(f.fix_type == 3 for f in d.gnss)
    assert "using IMU instance 1" in _issues(d) and "using GNSS instance 1" in _issues(d)
    asked = read_dataflash(p, imu_instance=2)
    assert asked.meta["imu"] == "IMU instance 2 (as asked)" and len(asked.imu) == 200
    missing = read_dataflash(p, imu_instance=5)
    assert not missing.imu and "no IMU instance 5" in _issues(missing)


def test_3x_second_imu_is_imu2(tmp_path: Path) -> None:
    p = write_dataflash(tmp_path / "old2.BIN", era=3, imus=2)
    assert read_dataflash(p).meta["imu"].startswith("IMU instance 0, the healthiest of 2")
    d = read_dataflash(p, imu_instance=1)
    assert d.meta["imu"] == "IMU instance 1 (as asked)" and len(d.imu) == 200


def test_no_orgn_reference_from_pos_or_none_said(tmp_path: Path) -> None:
    d = read_dataflash(write_dataflash(tmp_path / "noorgn.BIN", orgn=False))
    assert d.reference is not None and d.reference.source == "POS"
    assert d.reference.lat_deg[0] == pytest.approx(47.397742)
    none = read_dataflash(write_dataflash(tmp_path / "none.BIN", orgn=False, pos=False))
    assert none.reference is None and "no reference" in _issues(none)


@pytest.mark.parametrize("name", ["erle_pxf_copter_20141110_105.bin",
                                  "rrc_cuav_quad_straight_cut10mm_2.bin"])
def test_real_logs_of_both_eras_read(name: str) -> None:
    d = read_log(need(REAL / name))
    assert len(d.imu) > 2000 and len(d.gnss) > 400 and d.reference is not None
    assert d.imu[-1].t_s - d.imu[0].t_s > 80.0
    assert abs(d.gnss[len(d.gnss) // 2].t_s - d.imu[len(d.imu) // 2].t_s) < 10.0
