"""The recording file format, version 1 (documented in docs/recorder.md).

A recording is a folder of segment files ``NNNNNN.crec``. Each segment starts with a 16-byte
header and holds an append-only stream of records::

    header:  magic 8s | version u16 | flags u16 | segment index u32            (little-endian)
    record:  sync u16 | type u8 | length u32 | t_rec f64 | payload[length] | crc32 u32

``t_rec_s`` is the companion clock when the record was made (for raw MAVLink: the receive or send
time). The CRC-32 (zlib) covers type, length, t_rec and payload, so a record cut short by a crash
or damaged on disk is detected and skipped; ``sync`` lets the reader find the next record after
damage. Payloads are fixed little-endian structs of float64 (so replayed floats are bit-identical)
with a UTF-8 tail where a string is needed; rare records (META, NOTE) are JSON.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import Any

import numpy as np

from companion.types import Event, GnssFix, ImuSample, NavState, SpeedSample, VisionFix

MAGIC = b"\x89CPREC\r\n"  # PNG-style: a high byte and CR LF catch text-mode and 7-bit damage
VERSION = 1
SEGMENT_SUFFIX = ".crec"
HEADER = struct.Struct("<8sHHI")
RECORD_HEAD = struct.Struct("<HBId")
CRC = struct.Struct("<I")
SYNC = 0xC5A3
MAX_PAYLOAD = 32 * 1024 * 1024
OVERHEAD = RECORD_HEAD.size + CRC.size


class RecordType(IntEnum):
    META = 1  # JSON: session, segment, software version, pipeline configuration
    NOTE = 2  # JSON: recorder events (drops, stop) and service annotations
    MAV_RX = 3  # raw MAVLink message bytes as received (t_rec = receive time)
    MAV_TX = 4  # raw MAVLink message bytes as sent
    FRAME_TIME = 5  # a camera frame's capture time and size
    FRAME_JPEG = 6  # a stored frame, JPEG
    NAV_STATE = 7  # an output NavState
    EV_IMU = 10  # pipeline input events, in the order the pipeline saw them
    EV_GNSS = 11
    EV_ATTITUDE = 12
    EV_VISION = 13
    EV_RESET = 14
    EV_REPOSITION = 15  # the service's vision cross-check moved the solution
    EV_BLOCK_GNSS = 16  # ... or stopped trusting GNSS
    EV_UNBLOCK_GNSS = 17  # ... or trusts it again
    EV_VISION_LOS = 18  # a vision fix with its line of sight (replaces EV_VISION in new files)
    EV_SPEED = 19  # a wheel speed (ground vehicles)
    EV_BARO = 20  # a barometric altitude


EVENT_TYPES = {"imu": RecordType.EV_IMU, "gnss": RecordType.EV_GNSS,
               "attitude": RecordType.EV_ATTITUDE, "vision": RecordType.EV_VISION_LOS,
               "reset": RecordType.EV_RESET, "reposition": RecordType.EV_REPOSITION,
               "block_gnss": RecordType.EV_BLOCK_GNSS,
               "unblock_gnss": RecordType.EV_UNBLOCK_GNSS, "speed": RecordType.EV_SPEED,
               "baro": RecordType.EV_BARO}


TEXT_EVENT_KINDS = {RecordType.EV_RESET: "reset", RecordType.EV_BLOCK_GNSS: "block_gnss",
                    RecordType.EV_UNBLOCK_GNSS: "unblock_gnss"}  # events whose payload is a reason


class FormatError(ValueError):
    """A file is not a recording segment, or has an unsupported version."""


@dataclass(frozen=True, slots=True)
class RawMavlink:
    t_s: float  # receive (rx) or send (tx) time, companion clock
    rx: bool
    data: bytes


@dataclass(frozen=True, slots=True)
class FrameTime:
    t_s: float  # capture time
    camera_id: str
    height: int
    width: int


@dataclass(frozen=True, slots=True)
class FrameJpeg:
    t_s: float
    camera_id: str
    jpeg: bytes

    def decode(self) -> Any:
        """The image (BGR or grey uint8) as OpenCV decodes it."""
        import cv2

        image = cv2.imdecode(np.frombuffer(self.jpeg, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise FormatError(f"frame at {self.t_s:.3f} s: undecodable JPEG")
        return image


# ----- framing ----------------------------------------------------------------------------------
def segment_header(index: int) -> bytes:
    return HEADER.pack(MAGIC, VERSION, 0, index)


def parse_segment_header(data: bytes) -> int:
    """The segment index from a header; ``FormatError`` if it is not one we can read."""
    if len(data) < HEADER.size:
        raise FormatError(f"{len(data)} bytes: shorter than a segment header")
    magic, version, _flags, index = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise FormatError("not a companion recording segment (bad magic)")
    if version != VERSION:
        raise FormatError(f"recording format version {version}; this reader knows {VERSION}")
    return int(index)


def frame_record(rtype: int, t_rec_s: float, payload: bytes) -> bytes:
    """One complete record (head, payload, CRC)."""
    head = RECORD_HEAD.pack(SYNC, rtype, len(payload), t_rec_s)
    crc = zlib.crc32(payload, zlib.crc32(head[2:]))
    return b"".join((head, payload, CRC.pack(crc)))


def record_crc_ok(buf: bytes | memoryview, at: int, length: int) -> bool:
    """Whether the record whose head starts at ``at`` (payload ``length``) has a valid CRC."""
    end = at + RECORD_HEAD.size + length
    crc = zlib.crc32(buf[at + 2:end])
    return crc == CRC.unpack_from(buf, end)[0]


# ----- payloads ---------------------------------------------------------------------------------
_IMU = struct.Struct("<8d")
_GNSS = struct.Struct("<10d2i")
_ATT = struct.Struct("<4d")
_VISION = struct.Struct("<?17dI")
_LOS = struct.Struct("<7d")
_REPOSITION = struct.Struct("<6d")
_SPEED = struct.Struct("<3d")
_BARO = struct.Struct("<2d")
_FRAME_TIME = struct.Struct("<dII")
_FRAME_JPEG = struct.Struct("<dB")
_NAV_FLOATS = 4 + 3 + 4 + 3 + 3 + 3 + 225


def _f(x: Any) -> tuple[float, ...]:
    return tuple(float(v) for v in np.ravel(x))


def encode_imu(s: ImuSample) -> bytes:
    return _IMU.pack(s.t_s, *_f(s.accel_mps2), *_f(s.gyro_radps), s.dt_s)


def decode_imu(b: bytes) -> ImuSample:
    v = _IMU.unpack(b)
    return ImuSample(v[0], np.array(v[1:4]), np.array(v[4:7]), v[7])


def encode_gnss(f: GnssFix) -> bytes:
    return _GNSS.pack(f.t_s, f.lat_deg, f.lon_deg, f.height_m, *_f(f.vel_ned_mps), f.sigma_h_m,
                      f.sigma_v_m, f.sigma_vel_mps, int(f.fix_type), int(f.satellites))


def decode_gnss(b: bytes) -> GnssFix:
    v = _GNSS.unpack(b)
    return GnssFix(v[0], v[1], v[2], v[3], np.array(v[4:7]), v[7], v[8], v[9], v[10], v[11])


def encode_attitude(payload: tuple[float, Any]) -> bytes:
    t_s, euler_rad = payload
    return _ATT.pack(t_s, *_f(euler_rad))


def decode_attitude(b: bytes) -> tuple[float, np.ndarray]:
    v = _ATT.unpack(b)
    return v[0], np.array(v[1:4])


def encode_baro(payload: tuple[float, float]) -> bytes:
    return _BARO.pack(*payload)


def decode_baro(b: bytes) -> tuple[float, float]:
    t_s, alt_m = _BARO.unpack(b)
    return t_s, alt_m


def encode_speed(s: SpeedSample) -> bytes:
    return _SPEED.pack(s.t_s, s.speed_mps, s.sigma_mps)


def decode_speed(b: bytes) -> SpeedSample:
    return SpeedSample(*_SPEED.unpack(b))


def encode_vision(x: VisionFix) -> bytes:
    head = _VISION.pack(bool(x.ok), x.t_s, x.lat_deg, x.lon_deg, x.north_m, x.east_m,
                        x.heading_rad, *_f(x.cov_neh), x.quality, x.ms, int(x.inliers))
    return head + x.reason.encode()


def decode_vision(b: bytes) -> VisionFix:
    v = _VISION.unpack_from(b)
    return VisionFix(v[1], v[0], v[2], v[3], v[4], v[5], v[6], np.array(v[7:16]).reshape(3, 3),
                     v[16], v[18], v[17], bytes(b[_VISION.size:]).decode())


def encode_vision_los(x: VisionFix) -> bytes:
    """EV_VISION's payload with the line of sight and ground height inserted after its struct."""
    head = encode_vision(x)
    return (head[:_VISION.size] + _LOS.pack(*_f(x.los_ned_m), *_f(x.los_body), x.ground_height_m)
            + head[_VISION.size:])


def decode_vision_los(b: bytes) -> VisionFix:
    fix = decode_vision(bytes(b[:_VISION.size]) + bytes(b[_VISION.size + _LOS.size:]))
    v = _LOS.unpack_from(b, _VISION.size)
    fix.los_ned_m, fix.los_body, fix.ground_height_m = np.array(v[0:3]), np.array(v[3:6]), v[6]
    return fix


def encode_reposition(payload: tuple[Any, Any, str]) -> bytes:
    offset_ne_m, cov_ne_m2, reason = payload
    return _REPOSITION.pack(*_f(offset_ne_m), *_f(cov_ne_m2)) + reason.encode()


def decode_reposition(b: bytes) -> tuple[np.ndarray, np.ndarray, str]:
    v = _REPOSITION.unpack_from(b)
    return np.array(v[:2]), np.array(v[2:]).reshape(2, 2), bytes(b[_REPOSITION.size:]).decode()


def encode_state(s: NavState) -> bytes:
    floats = np.concatenate(([s.t_s, s.lat_deg, s.lon_deg, s.height_m], _f(s.vel_ned_mps),
                             _f(s.q_nb), _f(s.euler_rad), _f(s.accel_bias_mps2),
                             _f(s.gyro_bias_radps), _f(s.cov)))
    if floats.size != _NAV_FLOATS:
        raise ValueError(f"NavState with {floats.size} numbers; expected {_NAV_FLOATS}")
    return floats.astype("<f8").tobytes() + json.dumps(s.health).encode()


def decode_state(b: bytes) -> NavState:
    n = 8 * _NAV_FLOATS
    v = np.frombuffer(b, "<f8", _NAV_FLOATS).astype(float)
    return NavState(float(v[0]), float(v[1]), float(v[2]), float(v[3]), v[4:7].copy(),
                    v[7:11].copy(), v[11:14].copy(), v[14:17].copy(), v[17:20].copy(),
                    v[20:].reshape(15, 15).copy(), json.loads(bytes(b[n:]) or b"{}"))


def encode_frame_time(f: FrameTime) -> bytes:
    return _FRAME_TIME.pack(f.t_s, f.height, f.width) + f.camera_id.encode()


def decode_frame_time(b: bytes) -> FrameTime:
    t_s, h, w = _FRAME_TIME.unpack_from(b)
    return FrameTime(t_s, bytes(b[_FRAME_TIME.size:]).decode(), h, w)


def encode_frame_jpeg(t_s: float, camera_id: str, jpeg: bytes) -> bytes:
    cam = camera_id.encode()[:255]
    return _FRAME_JPEG.pack(t_s, len(cam)) + cam + jpeg


def decode_frame_jpeg(b: bytes) -> FrameJpeg:
    t_s, n = _FRAME_JPEG.unpack_from(b)
    at = _FRAME_JPEG.size
    return FrameJpeg(t_s, bytes(b[at:at + n]).decode(), bytes(b[at + n:]))


def encode_json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":")).encode()


def encode_text(text: str) -> bytes:
    return str(text).encode()


# payload encoders by record type; FRAME_JPEG is the recorder's (it JPEG-encodes an image)
PAYLOAD_ENCODERS: dict[int, Callable[[Any], bytes]] = {
    RecordType.META: encode_json,
    RecordType.NOTE: encode_json,
    RecordType.MAV_RX: bytes,
    RecordType.MAV_TX: bytes,
    RecordType.FRAME_TIME: encode_frame_time,
    RecordType.NAV_STATE: encode_state,
    RecordType.EV_IMU: encode_imu,
    RecordType.EV_GNSS: encode_gnss,
    RecordType.EV_ATTITUDE: encode_attitude,
    RecordType.EV_VISION: encode_vision,
    RecordType.EV_VISION_LOS: encode_vision_los,
    RecordType.EV_RESET: encode_text,
    RecordType.EV_REPOSITION: encode_reposition,
    RecordType.EV_BLOCK_GNSS: encode_text,
    RecordType.EV_UNBLOCK_GNSS: encode_text,
    RecordType.EV_SPEED: encode_speed,
    RecordType.EV_BARO: encode_baro,
}


def decode_payload(rtype: int, t_rec_s: float, b: bytes) -> Any:
    """The typed payload of one record: an ``Event`` for pipeline events, else per type."""
    if rtype == RecordType.EV_IMU:
        return Event("imu", decode_imu(b))
    if rtype == RecordType.EV_GNSS:
        return Event("gnss", decode_gnss(b))
    if rtype == RecordType.EV_ATTITUDE:
        return Event("attitude", decode_attitude(b))
    if rtype == RecordType.EV_VISION:
        return Event("vision", decode_vision(b))
    if rtype == RecordType.EV_VISION_LOS:
        return Event("vision", decode_vision_los(b))
    if rtype in (RecordType.EV_RESET, RecordType.EV_BLOCK_GNSS, RecordType.EV_UNBLOCK_GNSS):
        return Event(TEXT_EVENT_KINDS[rtype], bytes(b).decode())
    if rtype == RecordType.EV_REPOSITION:
        return Event("reposition", decode_reposition(b))
    if rtype == RecordType.EV_SPEED:
        return Event("speed", decode_speed(b))
    if rtype == RecordType.EV_BARO:
        return Event("baro", decode_baro(b))
    if rtype == RecordType.NAV_STATE:
        return decode_state(b)
    if rtype in (RecordType.MAV_RX, RecordType.MAV_TX):
        return RawMavlink(t_rec_s, rtype == RecordType.MAV_RX, bytes(b))
    if rtype == RecordType.FRAME_TIME:
        return decode_frame_time(b)
    if rtype == RecordType.FRAME_JPEG:
        return decode_frame_jpeg(b)
    if rtype in (RecordType.META, RecordType.NOTE):
        return json.loads(bytes(b))
    raise FormatError(f"unknown record type {rtype}")


def same_floats(a: Any, b: Any) -> bool:
    """Bit-identical comparison of two numbers/arrays (NaN equals NaN of the same bits)."""
    x = np.ascontiguousarray(np.asarray(a, dtype=float))
    y = np.ascontiguousarray(np.asarray(b, dtype=float))
    return x.shape == y.shape and x.tobytes() == y.tobytes()


def same_state(a: NavState, b: NavState) -> bool:
    """Whether two states are bit-identical in every number (health ignored)."""
    return all(same_floats(getattr(a, k), getattr(b, k)) for k in (
        "t_s", "lat_deg", "lon_deg", "height_m", "vel_ned_mps", "q_nb", "euler_rad",
        "accel_bias_mps2", "gyro_bias_radps", "cov"))

