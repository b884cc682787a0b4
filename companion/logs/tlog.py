"""MAVLink telemetry logs (.tlog: each packet preceded by its 8-byte big-endian arrival time in
microseconds) decoded exactly as a live link decodes them.

Every packet goes through ``companion.mavlink.link.MavlinkLink``'s own message handling, with the
log's arrival stamps as the link's clock: the same vehicle/source filtering, IMU message choice
(RAW_IMU / SCALED_IMU / HIGHRES_IMU), unit scaling, GPS time handling, reboot detection and
autopilot-to-companion time mapping as ``companion run``. The autopilot's GLOBAL_POSITION_INT and
ATTITUDE (its EKF) become the reference.

The framing is read here, pymavlink only decodes each frame: its own tlog reader rescans for a
stamp near the last one after a damaged packet, so one corrupt stamp ran that scan to the end of
the file. Here a damaged stretch is skipped up to the next packet whose CRC checks, and a stamp
(which no CRC covers) out of line with its neighbours is reported and replaced by theirs.
"""

from __future__ import annotations

import math
import mmap
import re
import struct
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from statistics import median_high, median_low

import numpy as np

from companion.logs.model import (
    AttitudeSample,
    LogData,
    LogError,
    ParseIssue,
    Reference,
    TalliedIssues,
    attitude_deg_at,
    sort_by_time,
)
from companion.mavlink._pymavlink import mavlink
from companion.mavlink.decode import AutopilotAttitude
from companion.mavlink.link import LinkEvent
from companion.mavlink.offline import OfflineLink
from companion.mavlink.options import LinkOptions
from companion.types import BaroSample, GnssFix, ImuSample

STAMP_LEN = 8
# Neighbours on each side a stamp is judged against, and how far out of line it may be: logged
# stamps are in arrival order, so a real clock step moves the neighbours with it.
STAMP_NEIGHBOURS = 2
MAX_STAMP_DISORDER_US = 1_000_000
# The autopilot's boot clock against the arrival stamps, over baselines of this many seconds: a
# simulator run faster than real time stamps arrivals by the wall clock, which the link's time
# mapping (never after arrival) then squeezes the flight into. Beyond RATE_TOLERANCE the
# arrival stamps are scaled by the measured rate.
RATE_BASELINE_S = 0.5
RATE_TOLERANCE = 1.5
_START = re.compile(b"[%c%c]" % (mavlink.PROTOCOL_MARKER_V2, mavlink.PROTOCOL_MARKER_V1))

Packet = tuple[int, int, object]  # (byte offset of the stamp, stamp in us, decoded message)


def looks_like_tlog(head: bytes, wanted: int = 3) -> bool:
    """Whether ``head`` (the first bytes of a file) holds ``wanted`` stamped MAVLink frames whose
    CRC checks, past any damage at its start: by content, as a first byte cannot tell."""
    packets = _Packets(head, [])
    return sum(1 for _ in zip(range(wanted), packets, strict=False)) == wanted


def read_tlog(path: str | Path, undulation_m: float = 0.0,
              progress: Callable[[float], None] | None = None) -> LogData:
    path = Path(path)
    size = path.stat().st_size
    if size < STAMP_LEN:
        raise LogError(f"{path}: too short for a tlog ({size} bytes)")
    link = OfflineLink(LinkOptions(geoid_undulation_m=undulation_m))
    data = LogData(format="tlog", path=str(path))
    ref_rows: list[tuple[float, ...]] = []
    with path.open("rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        rate = boot_clock_rate(buf)
        if not 1.0 / RATE_TOLERANCE < rate < RATE_TOLERANCE:
            data.issues.append(ParseIssue(path.name, f"the autopilot's clock runs {rate:.2f} times "
                                                     "the arrival stamps' (a simulator not in real "
                                                     "time?): arrival times scaled by it"))
        else:
            rate = 1.0
        packets = _Packets(buf, data.issues)
        stamps = TalliedIssues(data.issues, "arrival stamp(s) out of line replaced")
        t0_s = None
        for arrival_s, msg in _arrivals(packets, stamps):
            t0_s = arrival_s if t0_s is None else t0_s
            arrival_s = t0_s + (arrival_s - t0_s) * rate
            data.messages += 1
            link.receive(msg, arrival_s)
            if msg.get_type() == "GLOBAL_POSITION_INT" and link.connected:
                t = link.mapper.to_companion(msg.time_boot_ms * 1e-3, arrival_s)
                ref_rows.append((t, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3 + undulation_m,
                                 msg.vx * 1e-2, msg.vy * 1e-2, msg.vz * 1e-2))
            if progress is not None and data.messages % 5000 == 0:
                progress(packets.pos / size)
        packets.damaged.close(path.name)
        stamps.close(path.name)
        if packets.unknown:
            data.issues.append(ParseIssue(path.name, f"{packets.unknown} packet(s) of message ids "
                                                     "outside the MAVLink dialect skipped"))
    _collect(link, data)
    data.reference = _reference(ref_rows, data.attitude)
    data.meta.update(imu_source=link.imu_source, autopilot=link.autopilot_kind(),
                     link_counters=dict(link.counters))
    return data


def boot_clock_rate(buf: mmap.mmap | bytes) -> float:
    """Median rate of the autopilot's ``time_boot_ms`` against the arrival stamps over
    ``RATE_BASELINE_S`` baselines (1.0 without enough of them); a reboot's step back is skipped."""
    rates: list[float] = []
    start: tuple[float, float] | None = None
    for arrival_s, msg in _arrivals(_Packets(buf, []), TalliedIssues([], "")):
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is None:
            continue
        if start is None or boot_ms * 1e-3 < start[1]:
            start = (arrival_s, boot_ms * 1e-3)
        elif arrival_s - start[0] >= RATE_BASELINE_S:
            rates.append((boot_ms * 1e-3 - start[1]) / (arrival_s - start[0]))
            start = (arrival_s, boot_ms * 1e-3)
    return float(np.median(rates)) if rates else 1.0


class _Packets:
    """The log's packets in file order; damaged stretches are skipped up to the next stamp
    followed by a known message whose CRC checks, and reported (``damaged``)."""

    def __init__(self, buf: mmap.mmap | bytes, issues: list[ParseIssue]) -> None:
        self.buf = buf
        self.issues = issues
        self.mav = mavlink.MAVLink(None)
        self.pos = 0
        self.damaged = TalliedIssues(issues, "damaged stretch(es) skipped")
        self.unknown = 0

    def __iter__(self) -> Iterator[Packet]:
        size = len(self.buf)
        while self.pos < size:
            at = self.pos
            found = self._packet(at)
            if found is None:
                resumed = self._resync(at + 1)
                if resumed is None:
                    self.issues.append(ParseIssue(
                        f"byte {at}", f"no complete packet in the last {size - at} byte(s): "
                                      "truncated"))
                    return
                self.damaged.add(f"byte {at}", f"damaged: {resumed[0] - at} byte(s) skipped")
                at, found = resumed
            msg, self.pos = found
            if isinstance(msg, mavlink.MAVLink_unknown):
                self.unknown += 1  # a frame of another dialect: no CRC to check it by
            else:
                yield at, struct.unpack_from(">Q", self.buf, at)[0], msg

    def _packet(self, at: int) -> tuple[object, int] | None:
        """(message, end offset) of a stamped frame at ``at`` by its header; None if there is
        none, it runs past the end or pymavlink rejects it (bad CRC, length)."""
        head = at + STAMP_LEN
        if head + 3 > len(self.buf):
            return None
        magic, length, incompat = self.buf[head:head + 3]
        if magic == mavlink.PROTOCOL_MARKER_V2:
            signed = incompat & mavlink.MAVLINK_IFLAG_SIGNED
            end = (head + mavlink.HEADER_LEN_V2 + length + 2
                   + (mavlink.MAVLINK_SIGNATURE_BLOCK_LEN if signed else 0))
        elif magic == mavlink.PROTOCOL_MARKER_V1:
            end = head + mavlink.HEADER_LEN_V1 + length + 2
        else:
            return None
        if end > len(self.buf):
            return None
        try:
            return self.mav.decode(bytearray(self.buf[head:end])), end
        except mavlink.MAVError:
            return None

    def _resync(self, start: int) -> tuple[int, tuple[object, int]] | None:
        """(offset, ``_packet`` there) of the next stamp at or after ``start`` followed by a
        known, CRC-checked message (an unknown id has no CRC to tell it from noise)."""
        for marker in _START.finditer(self.buf, start + STAMP_LEN):
            at = marker.start() - STAMP_LEN
            found = self._packet(at)
            if found is not None and not isinstance(found[0], mavlink.MAVLink_unknown):
                return at, found
        return None


def _arrivals(packets: _Packets, out_of_line: TalliedIssues) -> Iterator[tuple[float, object]]:
    """Each message with its arrival time (s), every stamp judged against its neighbours."""
    window: deque[Packet] = deque(maxlen=2 * STAMP_NEIGHBOURS + 1)
    for packet in packets:
        window.append(packet)
        if len(window) > STAMP_NEIGHBOURS:
            yield _arrival(window, len(window) - STAMP_NEIGHBOURS - 1, out_of_line)
    for i in range(max(len(window) - STAMP_NEIGHBOURS, 0), len(window)):
        yield _arrival(window, i, out_of_line)


def _arrival(window: deque[Packet], i: int, out_of_line: TalliedIssues) -> tuple[float, object]:
    """Packet ``i`` of ``window`` with its arrival time: its stamp, unless that is far from the
    window's median and out of order with the packets before or after it (a lasting clock step
    is neither); then it is reported and replaced by the neighbours' upper median, in an ordered
    log the next packet's stamp: an upper bound on the true arrival, as the link's time mapping
    needs (it never puts a message after its arrival, so a stamp too early would move it).
    """
    at, stamp, msg = window[i]
    stamps = [p[1] for p in window]
    before, after = stamps[:i], stamps[i + 1:]
    if abs(stamp - median_low(stamps)) > MAX_STAMP_DISORDER_US and (
            (before and stamp < median_low(before) - MAX_STAMP_DISORDER_US)
            or (after and stamp > median_low(after) + MAX_STAMP_DISORDER_US)):
        replaced = median_high(before + after)
        out_of_line.add(f"byte {at}", f"arrival stamp {stamp * 1e-6:.6f} s out of line with "
                                      f"its neighbours: {replaced * 1e-6:.6f} s used")
        stamp = replaced
    return stamp * 1e-6, msg


def _collect(link: OfflineLink, data: LogData) -> None:
    imu: list[ImuSample] = []
    gnss: list[GnssFix] = []
    for _, item in link.items:
        if isinstance(item, ImuSample):
            imu.append(item)
        elif isinstance(item, GnssFix):
            gnss.append(item)
        elif isinstance(item, AutopilotAttitude):
            data.attitude.append(AttitudeSample(item.t_s, np.asarray(item.euler_rad)))
        elif isinstance(item, BaroSample):
            data.baro.append(item)
        elif isinstance(item, LinkEvent) and item.kind in ("reboot", "imu_gap"):
            data.issues.append(ParseIssue(f"t {item.t_s:.3f} s", f"{item.kind} {item.detail}"))
    if imu and imu[0].dt_s <= 0.0 and len(imu) > 1:
        imu[0].dt_s = imu[1].t_s - imu[0].t_s
    data.imu = sort_by_time(imu, data.issues, "imu")
    data.gnss = sort_by_time(gnss, data.issues, "gnss")


def _reference(rows: list[tuple[float, ...]], attitude: list[AttitudeSample]) -> Reference | None:
    if not rows:
        return None
    a = np.array(rows)
    euler = attitude_deg_at(attitude, a[:, 0], max_gap_s=0.2)
    euler[:, 2] = np.where(np.isfinite(euler[:, 2]), euler[:, 2] % 360.0, math.nan)
    return Reference("GLOBAL_POSITION_INT", a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4:7], euler)
