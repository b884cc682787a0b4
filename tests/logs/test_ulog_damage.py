"""ULog: one flipped bit in a topic definition, and several receiver instances (generated logs,
and the shared fixture's every definition where present)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from support.logfiles import BARO_ALT0_M, write_ulog

from companion.logs.ulog import ULOG_HEADER_LEN, read_ulog

DAMAGE = [
    (b"uint64_t timestamp;float[3] gyro", b"uint65_t timestamp;float[3] gyro", "field type"),
    (b"float vel_n_m_s", b"flobt vel_n_m_s", "field type"),
    (b"sensor_combined:", b"censor_combined:", "definition of 'censor_combined'"),
    (b"timestamp;float[3] gyro", b"timestqmp;float[3] gyro", "read as 'timestamp'"),
    (b"accelerometer_m_s2", b"accelerometer_m_q2", "read as accelerometer_m_s2[0]"),
]


@pytest.mark.parametrize(("old", "new", "said"), DAMAGE)
def test_one_damaged_name_in_a_definition_keeps_the_topic(tmp_path: Path, old: bytes,
                                                          new: bytes, said: str) -> None:
    blob = write_ulog(tmp_path / "ok.ulg").read_bytes()
    assert old in blob
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(blob.replace(old, new, 1))
    d = read_ulog(bad)
    assert len(d.imu) == 200 and len(d.gnss) == 20
    assert any(said in str(i) for i in d.issues), [str(i) for i in d.issues]


def test_a_field_name_past_mending_costs_its_topic_not_the_file(tmp_path: Path) -> None:
    """A name too damaged to mend (the fuzzing bench met one in vehicle_local_position): the
    topic is left out and said, where a KeyError used to escape."""
    blob = write_ulog(tmp_path / "ok.ulg").read_bytes()
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(blob.replace(b"accelerometer_m_s2", b"qwertyuiopasdfghjk", 1))
    d = read_ulog(bad)
    assert not d.imu and len(d.gnss) == 20
    assert any("topic sensor_combined" in str(i) and "missing: no IMU" in str(i)
               for i in d.issues), [str(i) for i in d.issues]


def test_definition_without_a_timestamp_is_skipped_said(tmp_path: Path) -> None:
    blob = write_ulog(tmp_path / "ok.ulg").read_bytes()
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(blob.replace(b"timestamp;int32_t lat", b"xxxxxxxxx;int32_t lat", 1))
    d = read_ulog(bad)
    assert len(d.imu) == 200 and not d.gnss
    assert any("no time stamp field" in str(i) for i in d.issues)


def test_healthiest_receiver_instance_is_chosen_and_said(tmp_path: Path) -> None:
    d = read_ulog(write_ulog(tmp_path / "two.ulg", gps_instances=2, sick_gps=0))
    assert len(d.gnss) == 20 and all(f.fix_type == 3 for f in d.gnss)
    assert any("using GNSS instance 1, the healthiest of 2" in str(i) for i in d.issues)


def test_a_bit_in_any_definition_of_the_fixture_never_raises(tmp_path: Path,
                                                             ulg_path: Path) -> None:
    blob = ulg_path.read_bytes()
    offsets, pos = [], ULOG_HEADER_LEN
    while pos + 3 <= len(blob):
        size, kind = struct.unpack_from("<HB", blob, pos)
        if kind == ord("F"):
            offsets.append((pos + 3, size))
        elif kind == ord("A"):
            break
        pos += 3 + size
    bad = tmp_path / "bit.ulg"
    worst = 1298
    for at, size in offsets[::4]:
        for k in (0, size // 3, size - 1):
            mutated = bytearray(blob)
            mutated[at + k] ^= 0x01
            bad.write_bytes(bytes(mutated))
            d = read_ulog(bad)
            worst = min(worst, len(d.imu))
    assert worst > 0


@pytest.mark.parametrize("bit", [0x0001, 0x0004, 0x2000])
def test_one_bit_in_a_definitions_message_size_is_mended(tmp_path: Path, bit: int) -> None:
    blob = bytearray(write_ulog(tmp_path / "ok.ulg").read_bytes())
    at = blob.index(b"sensor_combined:") - 3  # the header of its definition
    size = struct.unpack_from("<H", blob, at)[0]
    struct.pack_into("<H", blob, at, size ^ bit)
    bad = tmp_path / "size.ulg"
    bad.write_bytes(bytes(blob))
    d = read_ulog(bad)
    assert len(d.imu) == 200 and len(d.gnss) == 20
    assert any(f"message size {size ^ bit} read as {size}" in str(i) for i in d.issues)


def test_the_barometer_is_read_and_a_damaged_one_is_said(tmp_path: Path) -> None:
    blob = write_ulog(tmp_path / "ok.ulg").read_bytes()
    d = read_ulog(tmp_path / "ok.ulg")
    assert len(d.baro) == 40 and [b.alt_m for b in d.baro] == [pytest.approx(BARO_ALT0_M)] * 40
    assert d.baro[1].t_s - d.baro[0].t_s == pytest.approx(0.1)
    bad = tmp_path / "bad.ulg"
    bad.write_bytes(blob.replace(b"baro_alt_meter", b"qwertyuiopasdf", 1))
    d = read_ulog(bad)
    assert not d.baro and len(d.imu) == 200 and len(d.gnss) == 20
    assert any("vehicle_air_data" in str(i) for i in d.issues), [str(i) for i in d.issues]
