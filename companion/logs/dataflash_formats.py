"""DataFlash FMT records checked before DFReader indexes a log.

A DataFlash log defines each message type in an FMT record (type, length, name, format
characters, column names) and DFReader builds its index from them: one damaged byte in the
format string of a type the log never uses raised out of DFReader and lost the whole file. Here
the log is walked as DFReader walks it (header 0xA3 0x95 and type; known types step by their
length, anything else one byte) and every FMT it meets is checked; a damaged one is returned
with its byte offset so the reader can hide it (its messages are then skipped as damaged bytes,
and counted) instead of giving up.
"""

from __future__ import annotations

import re
import struct

from companion.mavlink._pymavlink import mavutil  # noqa: F401  (MAVLink 2 before DFReader)

HEAD = b"\xa3\x95"
FMT_TYPE = 0x80
FMT_BODY = struct.Struct("<BB4s16s64s")  # Type, Length, Name, Format, Columns
FMT_LEN = len(HEAD) + 1 + FMT_BODY.size
_NAME = re.compile(r"[A-Z][A-Z0-9]{0,3}")


def _text(raw: bytes) -> str | None:
    """A NUL-terminated ASCII field, None when it holds other bytes."""
    raw = raw.split(b"\0", 1)[0]
    return raw.decode("ascii") if raw.isascii() else None


def fmt_problem(body: bytes) -> tuple[int, int, str]:
    """(type defined, its length, what is wrong or "") for one FMT record's body."""
    from pymavlink.DFReader import FORMAT_TO_STRUCT

    mtype, length, raw_name, raw_format, raw_columns = FMT_BODY.unpack(body)
    name, fmt, columns = _text(raw_name), _text(raw_format), _text(raw_columns)
    if name is None or not _NAME.fullmatch(name):
        return mtype, length, f"name {raw_name!r} is not a message name"
    if fmt is None or any(c not in FORMAT_TO_STRUCT for c in fmt):
        return mtype, length, f"{name}: format {raw_format.rstrip(bytes(1))!r} is damaged"
    size = len(HEAD) + 1 + struct.calcsize("<" + "".join(FORMAT_TO_STRUCT[c][0] for c in fmt))
    if length < size:  # a longer record is tolerated (real logs have some), a shorter cannot be
        return mtype, length, f"{name}: length {length} but its format {fmt!r} takes {size}"
    if columns is None:
        return mtype, length, f"{name}: column names {raw_columns!r} are not text"
    return mtype, length, ""


def damaged_formats(blob: bytes | memoryview) -> list[tuple[int, str]]:
    """(byte offset, what) of every damaged FMT record on DFReader's walk through ``blob``."""
    lengths = {FMT_TYPE: FMT_LEN}
    damaged: list[tuple[int, str]] = []
    data = bytes(blob)
    pos, n = 0, len(data)
    while (pos := data.find(HEAD, pos)) >= 0 and pos + 3 <= n:
        length = lengths.get(data[pos + 2])
        if length is None or pos + length > n:
            pos += 1
            continue
        if data[pos + 2] == FMT_TYPE:
            mtype, mlen, problem = fmt_problem(data[pos + 3:pos + FMT_LEN])
            if problem:
                damaged.append((pos, problem))
                pos += 1
                continue
            lengths[mtype] = mlen
        pos += length
    return damaged
