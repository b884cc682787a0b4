"""Hostile MAVLink frames, seeded: what a stray or malicious sender on the link can put there.

A pool of frames of the messages the service reads (and some it does not) is encoded with the
autopilot's own system and component ids (unsigned MAVLink cannot tell them from the real
ones), with field values at the ends of their types, NaN and infinities, plausible forgeries
(an origin at 0,0, a GNSS fix 500 m away, a boot time that says "rebooted"), and then mutated
the way a noisy or hostile link does: bit flips, broken CRC and length, truncation, a fake
signature, MAVLink 1 and plain garbage.
"""

from __future__ import annotations

import math
import random
import re
import struct
from collections.abc import Callable, Iterator

from companion.mavlink._pymavlink import mavlink

AUTOPILOT_IDS = (1, 1)
MESSAGES = (
    "HEARTBEAT", "RAW_IMU", "SCALED_IMU", "HIGHRES_IMU", "GPS_RAW_INT", "GPS2_RAW",
    "GLOBAL_POSITION_INT", "ATTITUDE", "ATTITUDE_QUATERNION", "SYSTEM_TIME", "TIMESYNC",
    "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "LOCAL_POSITION_NED", "STATUSTEXT", "COMMAND_ACK",
    "EKF_STATUS_REPORT", "SCALED_PRESSURE", "VIBRATION", "AUTOPILOT_VERSION",
)
SPECIAL_FLOATS = (math.nan, math.inf, -math.inf, 0.0, -0.0, 3.4e38, -3.4e38, 1e-45)
START_LAT_E7, START_LON_E7 = 472_000_000, 85_000_000


def _int_range(ftype: str) -> tuple[int, int]:
    bits = int(re.sub(r"\D", "", ftype))
    if ftype.startswith("u"):
        return 0, (1 << bits) - 1
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def _value(rnd: random.Random, ftype: str) -> float | int:
    """A field value: the ends of the type, zero, NaN/inf for floats, or anything in range."""
    if ftype in ("float", "double"):
        if rnd.random() < 0.5:
            return rnd.choice(SPECIAL_FLOATS)
        return rnd.gauss(0.0, 1.0) * 10.0 ** rnd.randint(-3, 30)
    lo, hi = _int_range(ftype)
    r = rnd.random()
    return lo if r < 0.2 else hi if r < 0.4 else 0 if r < 0.5 else rnd.randint(lo, hi)


def _extreme(rnd: random.Random, name: str) -> mavlink.MAVLink_message:
    cls = getattr(mavlink, f"MAVLink_{name.lower()}_message")
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))
    args: list[object] = []
    for field, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = lengths.get(field, 0)
        if ftype == "char":
            args.append(bytes(rnd.randrange(1, 256) for _ in range(rnd.randint(0, n))))
        elif n:
            args.append([_value(rnd, ftype) for _ in range(n)])
        else:
            args.append(_value(rnd, ftype))
    return cls(*args)


def _forgery(rnd: random.Random) -> mavlink.MAVLink_message:
    """A frame a spoofer would send: plausible numbers that say something false."""
    kind = rnd.randrange(4)
    if kind == 0:  # the origin moved to 0,0 (or anywhere)
        lat, lon = rnd.choice(((0, 0), (rnd.randint(-900_000_000, 900_000_000),
                                        rnd.randint(-1_800_000_000, 1_800_000_000))))
        return mavlink.MAVLink_gps_global_origin_message(lat, lon, 0, 0)
    if kind == 1:  # a good-looking fix some hundreds of metres away
        d = rnd.choice((1, -1)) * rnd.randint(2_000, 50_000)
        return mavlink.MAVLink_gps_raw_int_message(
            rnd.randint(0, 1 << 40), 3, START_LAT_E7 + d, START_LON_E7 - d, 500_000, 80, 90,
            2_000, 9_000, 12)
    boot_ms = rnd.randint(0, 5_000)  # "the autopilot has just rebooted"
    if kind == 2:
        return mavlink.MAVLink_system_time_message(0, boot_ms)
    return mavlink.MAVLink_raw_imu_message(boot_ms * 1000, 0, 0, -1000, 0, 0, 0, 0, 0, 0)


def message_pool(rnd: random.Random, size: int) -> list[bytes]:
    """``size`` encoded frames, mostly with the autopilot's ids, a quarter forgeries."""
    encoders = {ids: mavlink.MAVLink(None, srcSystem=ids[0], srcComponent=ids[1])
                for ids in (AUTOPILOT_IDS, (255, 190), (1, 0))}
    pool: list[bytes] = []
    while len(pool) < size:
        msg = _forgery(rnd) if rnd.random() < 0.25 else _extreme(rnd, rnd.choice(MESSAGES))
        ids = AUTOPILOT_IDS if rnd.random() < 0.8 else rnd.choice(list(encoders))
        try:
            pool.append(msg.pack(encoders[ids]))
        except (OverflowError, ValueError, TypeError, struct.error):
            continue  # pymavlink refuses to encode it: not a frame anyone can send
    return pool


def _bitflip(rnd: random.Random, b: bytes) -> bytes:
    out = bytearray(b)
    for _ in range(rnd.randint(1, 4)):
        i = rnd.randrange(len(out))
        out[i] ^= 1 << rnd.randrange(8)
    return bytes(out)


def _crc(rnd: random.Random, b: bytes) -> bytes:
    return b[:-2] + bytes((rnd.randrange(256), rnd.randrange(256)))


def _length(rnd: random.Random, b: bytes) -> bytes:
    return b[:1] + bytes((rnd.randrange(256),)) + b[2:]


def _truncate(rnd: random.Random, b: bytes) -> bytes:
    return b[:rnd.randrange(1, len(b))]


def _signed(rnd: random.Random, b: bytes) -> bytes:
    """The "signed" flag with a signature nobody holds the key of."""
    return b[:2] + bytes((b[2] | 0x01,)) + b[3:] + rnd.randbytes(13)


def _garbage(rnd: random.Random, b: bytes) -> bytes:
    head = rnd.choice((b"\xfd", b"\xfe", b""))
    return head + rnd.randbytes(rnd.randint(1, 280))


def _valid(rnd: random.Random, b: bytes) -> bytes:
    return b


MUTATIONS: dict[str, Callable[[random.Random, bytes], bytes]] = {
    "valid": _valid, "bitflip": _bitflip, "crc": _crc, "length": _length,
    "truncate": _truncate, "signed": _signed, "garbage": _garbage,
}


def frames(seed: int, pool_size: int = 4096) -> Iterator[tuple[str, bytes]]:
    """An endless seeded stream of (mutation, frame bytes)."""
    rnd = random.Random(seed)
    pool = message_pool(rnd, pool_size)
    names = list(MUTATIONS)
    weights = [4, 2, 1, 1, 1, 1, 1]  # most valid: they reach the checks behind the parser
    while True:
        name = rnd.choices(names, weights)[0]
        yield name, MUTATIONS[name](rnd, rnd.choice(pool))

