"""tlog damage: a corrupt arrival stamp or a broken packet is a reported issue and never costs
the rest of the log (pymavlink's own timestamp rescan ran to the end of the file)."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest
from support.logfiles import tlog_packet_offsets, write_tlog

from companion.logs import LogError, detect_format, read_log
from companion.logs.model import LogData
from companion.logs.tlog import read_tlog


def _damaged(tmp_path: Path, change) -> tuple[LogData, LogData]:
    """The clean 20 s log read, and the same after ``change(blob, packet offsets)``."""
    clean = write_tlog(tmp_path / "clean.tlog", seconds=20.0)
    blob = bytearray(clean.read_bytes())
    change(blob, tlog_packet_offsets(bytes(blob)))
    damaged = tmp_path / "damaged.tlog"
    damaged.write_bytes(bytes(blob))
    return read_tlog(clean), read_tlog(damaged)


def _stamp(blob: bytearray, at: int, usec: int) -> None:
    blob[at:at + 8] = struct.pack(">Q", usec)


def test_huge_stamp_then_broken_crc_keeps_reading_to_the_end(tmp_path: Path) -> None:
    def change(blob: bytearray, offsets: list[int]) -> None:
        k = len(offsets) // 5  # about 4 s in
        blob[offsets[k]] = 0x7F  # the stamp's top byte: year ~300 000
        blob[offsets[k + 2] - 1] ^= 0x55  # the next packet's CRC

    clean, d = _damaged(tmp_path, change)
    assert len(clean.imu) == 999
    assert len(d.imu) >= 998 and d.duration_s > 19.9
    assert d.messages >= clean.messages - 1
    whats = [i.what for i in d.issues]
    assert any("arrival stamp" in w for w in whats)
    assert any("damaged" in w for w in whats)


def test_stamp_far_backward_or_forward_is_replaced_not_believed(tmp_path: Path) -> None:
    def change(blob: bytearray, offsets: list[int]) -> None:
        _stamp(blob, offsets[len(offsets) // 3], 0)  # 1970: would shift the arrival mapping
        _stamp(blob, offsets[len(offsets) // 2], 2**63)

    clean, d = _damaged(tmp_path, change)
    assert d.messages == clean.messages
    assert [s.t_s for s in d.imu] == [s.t_s for s in clean.imu]
    assert sum("arrival stamp" in i.what for i in d.issues) == 2


def test_lasting_clock_jump_is_believed_and_reads_on(tmp_path: Path) -> None:
    def change(blob: bytearray, offsets: list[int]) -> None:
        for at in offsets[len(offsets) // 2:]:  # the logger's clock stepped back a day
            (usec,) = struct.unpack(">Q", blob[at:at + 8])
            _stamp(blob, at, usec - 86_400_000_000)

    clean, d = _damaged(tmp_path, change)
    assert d.messages == clean.messages
    assert len(d.imu) >= len(clean.imu) - 1
    assert not any("arrival stamp" in i.what for i in d.issues)


def test_garbage_between_packets_and_at_the_end(tmp_path: Path) -> None:
    def change(blob: bytearray, offsets: list[int]) -> None:
        cut = offsets[len(offsets) // 2]
        blob[cut:cut] = bytes(range(256)) * 4  # start bytes and all inside
        blob.extend(b"\xfd\x20\x00garbage")

    clean, d = _damaged(tmp_path, change)
    assert d.messages == clean.messages
    whats = [i.what for i in d.issues]
    assert any("damaged: 1024 byte(s) skipped" in w for w in whats)
    assert any("truncated" in w for w in whats)


def test_tlog_with_a_damaged_head_is_detected_by_content(tmp_path: Path) -> None:
    blob = bytearray(write_tlog(tmp_path / "ok.tlog").read_bytes())
    rng = np.random.default_rng(3)
    head = bytes(rng.integers(0, 256, 1500, dtype=np.uint8))  # garbage before the packets
    bad = tmp_path / "head.tlog"
    bad.write_bytes(head.replace(b"\xfd", b"\x00").replace(b"\xfe", b"\x00") + bytes(blob))
    assert detect_format(bad) == "tlog"
    d = read_log(bad)
    assert len(d.imu) == len(read_log(tmp_path / "ok.tlog").imu)
    assert any("damaged" in i.what for i in d.issues)
    noise = tmp_path / "noise.bin"
    noise.write_bytes(bytes(rng.integers(0, 256, 70000, dtype=np.uint8)))
    with pytest.raises(LogError, match="unknown log format"):
        detect_format(noise)


def test_simulator_faster_than_real_time_keeps_the_autopilots_time_axis(tmp_path: Path) -> None:
    """A SITL at 10x stamps arrivals by the wall clock: the flight must not be squeezed."""

    def speed_up(blob: bytearray, offsets: list[int]) -> None:
        t0 = struct.unpack_from(">Q", blob, 0)[0]
        for at in offsets:
            _stamp(blob, at, t0 + (struct.unpack_from(">Q", blob, at)[0] - t0) // 10)

    clean, fast = _damaged(tmp_path, speed_up)
    assert len(fast.imu) == len(clean.imu)
    assert abs(fast.duration_s - clean.duration_s) < 0.1 and clean.duration_s > 19.0
    assert any("clock runs 10.00 times" in i.what for i in fast.issues)
    assert not any("clock runs" in i.what for i in clean.issues)
