"""The ULog topics the reader takes, found past damaged definitions, one instance of each.

A ULog defines every topic by text (``name:type field;...``); one flipped bit in it renamed a
field (``timestamp`` -> ``timestqmp``: a KeyError out of the reader) or the topic itself
(``sensor_combined`` -> ``censor_combined``: the IMU silently "missing"). pyulog parses what the
damaged text says, so the damage is mended here by name: a topic or field the reader needs that
is absent is taken from the one present whose name is a near miss of it (one or two characters
off, and not itself needed), and said; a topic left without a time stamp is dropped, and said.
"""

from __future__ import annotations

import difflib
import re
import struct
from collections.abc import Iterable

import numpy as np

from companion.logs.model import ParseIssue

MESSAGE_TYPES = frozenset(b"BFIMPQARDLCSO")  # every type of the ULog file format
NEAR_MISS = 0.85  # difflib ratio: one or two characters off in a name of ten or more
TYPE_NEAR_MISS = 0.7  # one character off in a type name of the same length (flobt: float)
# fields each topic is read by (companion.logs.ulog), for mending damaged names
NEEDED = {
    "sensor_combined": ("timestamp", *(f"gyro_rad[{i}]" for i in range(3)),
                        *(f"accelerometer_m_s2[{i}]" for i in range(3))),
    "vehicle_gps_position": ("timestamp", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s", "eph", "epv",
                             "fix_type"),
    "sensor_gps": ("timestamp", "vel_n_m_s", "vel_e_m_s", "vel_d_m_s", "eph", "epv",
                   "fix_type"),
    "vehicle_attitude": ("timestamp", *(f"q[{i}]" for i in range(4))),
    "vehicle_local_position": ("timestamp", "x", "y", "z", "vx", "vy", "vz", "xy_valid",
                               "z_valid", "v_xy_valid", "v_z_valid", "ref_lat", "ref_lon",
                               "ref_alt"),
    "vehicle_global_position": ("timestamp", "lat", "lon", "alt"),
    "vehicle_air_data": ("timestamp", "baro_alt_meter"),
}


BASIC_TYPES = frozenset({"int8_t", "uint8_t", "int16_t", "uint16_t", "int32_t", "uint32_t",
                         "int64_t", "uint64_t", "float", "double", "bool", "char"})
_FIELD = re.compile(rb"([^ ;:\[]+)(\[\d+\])? ")  # a field's type (and array size) in a definition


def mend_definitions(blob: bytes, header_len: int, issues: list[ParseIssue]
                     ) -> tuple[bytes, list[str] | None]:
    """``blob`` with damaged names in its definitions section mended in place (same length, so
    the framing holds): a field type that is neither a basic type nor a defined topic, a
    ``timestamp`` field, and a topic named by an add-logged message but defined under a
    near-miss name. pyulog drops a topic whose definition it cannot resolve, without a word,
    and a recorded topic without a ``timestamp`` field derails its reading of the rest: the
    second value lists the topics to read (None: all), without those."""
    out = bytearray(blob)
    formats: dict[bytes, int] = {}  # name -> offset of its definition text
    logged: set[bytes] = set()
    pos = header_len
    while pos + 3 <= len(out):
        size = _mend_size(out, pos, issues)
        kind = out[pos + 2]
        body = pos + 3
        if kind == ord("F"):
            formats[bytes(out[body:body + size]).split(b":", 1)[0]] = body
        elif kind == ord("A") and size > 3:
            logged.add(bytes(out[body + 3:body + size]))
        elif kind == ord("D"):
            break
        pos = body + size
    for name in sorted(logged - formats.keys()):
        spare = [n.decode("latin-1") for n in formats if n not in logged]
        if (near := _near_miss(name.decode("latin-1"), spare)) is not None and len(near) == len(
                name):
            at = formats.pop(near.encode("latin-1"))
            out[at:at + len(name)] = name
            formats[name] = at
            issues.append(ParseIssue(f"byte {at}", f"definition of {near!r} read as "
                                                   f"{name.decode('latin-1')!r}, the topic the log "
                                                   "records (damaged name)"))
    known = BASIC_TYPES | {n.decode("latin-1") for n in formats}
    untimed: list[str] = []
    for name, at in formats.items():
        text_end = at + struct.unpack_from("<H", out, at - 3)[0]
        colon = out.index(b":", at, text_end) if b":" in out[at:text_end] else text_end
        if not _mend_timestamp(out, name, colon + 1, text_end, issues):
            untimed.append(name.decode("latin-1"))
        for m in _FIELD.finditer(out, colon + 1, text_end):
            kind = m.group(1).decode("latin-1")
            if kind in known:
                continue
            near = _near_miss(kind, known, TYPE_NEAR_MISS)
            if near is not None and len(near) == len(kind):
                out[m.start(1):m.end(1)] = near.encode()
                issues.append(ParseIssue(f"byte {m.start(1)}", f"{name.decode('latin-1')}: "
                                                               f"field type {kind!r} read as "
                                                               f"{near!r} (damaged definition)"))
    for name in untimed:
        if name.encode("latin-1") in logged:
            issues.append(ParseIssue(f"topic {name}", "no time stamp field (its definition is "
                                                      "damaged): topic skipped"))
    if not untimed:
        return bytes(out), None
    return bytes(out), [n.decode("latin-1") for n in formats if n.decode("latin-1") not in untimed]


def _chain(out: bytearray, pos: int, most: int = 8) -> int:
    """How many message headers follow one another from ``pos`` (up to ``most``; the end of the
    file counts as the rest)."""
    for n in range(most):
        if pos == len(out):
            return most
        if pos + 3 > len(out) or out[pos + 2] not in MESSAGE_TYPES:
            return n
        pos += 3 + struct.unpack_from("<H", out, pos)[0]
    return most if pos <= len(out) else most - 1


def _best_flip(out: bytearray, pos: int) -> tuple[int, int]:
    """(chain, size) of the best one-bit change of the size at ``pos``: the longest chain."""
    size = struct.unpack_from("<H", out, pos)[0]
    chained, mended = max((_chain(out, pos + 3 + (size ^ (1 << bit))), -(size ^ (1 << bit)))
                          for bit in range(16))
    return chained, -mended


def _mend_size(out: bytearray, pos: int, issues: list[ParseIssue]) -> int:
    """The size of the message at ``pos``. One with a flipped bit (two headers do not follow it,
    unless the next message's own size is the damaged one; three or more follow the size with
    one bit back, the longest chain winning) is mended in place and said."""
    size = struct.unpack_from("<H", out, pos)[0]
    after = _chain(out, pos + 3 + size, 2)
    if after == 2 or out[pos + 2] not in MESSAGE_TYPES or (
            after == 1 and _best_flip(out, pos + 3 + size)[0] >= 3):
        return size
    chained, mended = _best_flip(out, pos)
    if chained < 3:
        return size
    struct.pack_into("<H", out, pos, mended)
    issues.append(ParseIssue(f"byte {pos}", f"message size {size} read as {mended} (one damaged "
                                            "bit; the next messages follow it)"))
    return mended


def _mend_timestamp(out: bytearray, name: bytes, start: int, end: int,
                    issues: list[ParseIssue]) -> bool:
    """pyulog finds each sample's time by the field name ``timestamp``: mend a near miss;
    whether the definition has one now."""
    fields = list(re.finditer(rb" ([^;]+);?", out[start:end]))
    if any(m.group(1) == b"timestamp" for m in fields):
        return True
    for m in fields:
        got = m.group(1).decode("latin-1")
        if len(got) == len("timestamp") and _near_miss(got, ["timestamp"]) is not None:
            out[start + m.start(1):start + m.end(1)] = b"timestamp"
            issues.append(ParseIssue(f"byte {start + m.start(1)}", f"{name.decode('latin-1')}: "
                                     f"field {got!r} read as 'timestamp' (damaged definition)"))
            return True
    return False


def _near_miss(name: str, candidates: Iterable[str], cutoff: float = NEAR_MISS) -> str | None:
    found = difflib.get_close_matches(name, list(candidates), n=1, cutoff=cutoff)
    return found[0] if found else None


def mend(data_list: list, issues: list[ParseIssue]) -> list:
    """``data_list`` (pyulog ``Data``) with damaged topic and field names mended, and topics
    without a time stamp dropped; each change is an issue."""
    names = {d.name for d in data_list}
    for d in data_list:
        if d.name not in NEEDED and (want := _near_miss(
                d.name, [n for n in NEEDED if n not in names])) is not None:
            issues.append(ParseIssue(f"topic {d.name}", f"read as {want} (its name in the log's "
                                                        "definitions is damaged)"))
            d.name = want
    kept = []
    for d in data_list:
        needed = NEEDED.get(d.name, ("timestamp",))
        for field in needed:
            if field in d.data:
                continue
            spare = [k for k in d.data if k not in needed]
            if (near := _near_miss(field, spare)) is not None:
                issues.append(ParseIssue(f"topic {d.name}", f"field {near} read as {field} (its "
                                                            "definition is damaged)"))
                d.data[field] = d.data.pop(near)
        if "timestamp" in d.data:
            kept.append(d)
        else:
            issues.append(ParseIssue(f"topic {d.name}", "no time stamp field (its definition is "
                                                        "damaged): topic skipped"))
    return kept


def instances(data_list: list, name: str) -> dict[int, dict[str, np.ndarray]]:
    """multi_id -> data of topic ``name`` (non-empty instances only)."""
    return {d.multi_id: d.data for d in data_list
            if d.name == name and len(d.data["timestamp"])}
