"""Reading recordings: records of every segment in order, with the damage found on the way.

A record failing its length or CRC check is skipped and counted; the reader then looks for the
next valid record (sync word, sane length, CRC) and carries on. Damage with no valid record
after it is a truncated tail (what a crash or power cut leaves). Missing segment indices (the
disk budget deleted the oldest ones, or a file was lost) and the recorder's own drop notes are
reported too, because each of them makes a replay inexact.
"""

from __future__ import annotations

import contextlib
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from companion.recorder.format import (
    CRC,
    HEADER,
    MAGIC,
    MAX_PAYLOAD,
    RECORD_HEAD,
    SEGMENT_SUFFIX,
    SYNC,
    FormatError,
    RecordType,
    decode_payload,
    parse_segment_header,
    record_crc_ok,
)
from companion.recorder.storage import SEGMENT_RE, segment_files, session_dirs

MAX_ISSUES = 20
DETECT_BYTES = 64 * 1024  # read to recognise a segment whose header is damaged
_SYNC_BYTES = struct.pack("<H", SYNC)


@dataclass
class Damage:
    """What was wrong with a recording; ``clean`` when nothing was."""

    corrupt_records: int = 0  # failed length/CRC checks, valid records after them
    truncated_segments: int = 0  # a segment ending inside a record (crash, power cut)
    skipped_bytes: int = 0
    bad_segments: int = 0  # unreadable (another version, or no valid record at all)
    damaged_headers: int = 0  # a segment header damaged, the records after it read
    undecodable: int = 0  # CRC fine but the payload did not decode (or an unknown type)
    missing_segments: list[int] = field(default_factory=list)
    dropped_records: int = 0  # the recorder's queue was full (from its NOTE records)
    issues: list[str] = field(default_factory=list)

    @property
    def clean(self) -> bool:
        return not (self.corrupt_records or self.truncated_segments or self.bad_segments
                    or self.damaged_headers or self.undecodable or self.missing_segments
                    or self.dropped_records)

    def note(self, text: str) -> None:
        if len(self.issues) < MAX_ISSUES:
            self.issues.append(text)
        elif len(self.issues) == MAX_ISSUES:
            self.issues.append("... more issues not listed")

    def summary(self) -> str:
        if self.clean:
            return "clean"
        parts = [f"{n} {what}" for n, what in (
            (self.corrupt_records, "corrupt record(s) skipped"),
            (self.truncated_segments, "truncated segment(s)"),
            (self.bad_segments, "unreadable segment(s)"),
            (self.damaged_headers, "damaged segment header(s)"),
            (self.undecodable, "undecodable record(s)"),
            (len(self.missing_segments), "missing segment(s)"),
            (self.dropped_records, "record(s) dropped while recording")) if n]
        return ", ".join(parts)


@dataclass(frozen=True, slots=True)
class Record:
    type: int  # a RecordType value (unknown types are skipped, counted as undecodable)
    t_rec_s: float
    payload: Any
    segment: int


def is_recording(path: str | Path) -> bool:
    """Whether ``path`` is a recording folder or one segment file (for ``--format auto``): a
    segment's magic, or its name (NNNNNN.crec), so a damaged header still reads as one."""
    path = Path(path)
    if path.is_file():
        return _looks_like_segment(path)
    if path.is_dir():
        return any(_looks_like_segment(p) for _, p in segment_files(path))
    return False


def _looks_like_segment(path: Path) -> bool:
    """A segment's magic, or a segment's name and a valid record in its first bytes."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(DETECT_BYTES)
    except OSError:
        return False
    if head.startswith(MAGIC):
        return True
    return (SEGMENT_RE.match(path.name) is not None
            and RecordingReader._resync(head, memoryview(head), 0) is not None)


class RecordingReader:
    """``for rec in RecordingReader(path)``: records in order; ``damage`` fills as it reads."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if path.is_file():
            m = SEGMENT_RE.match(path.name)
            self.segments = [(int(m.group(1)) if m else 0, path)]
        elif path.is_dir():
            self.segments = segment_files(path)
            if not self.segments:
                sessions = session_dirs(path)
                hint = (f"it holds {len(sessions)} recording(s), the latest {sessions[-1]}"
                        if sessions else f"a recording folder holds NNNNNN{SEGMENT_SUFFIX} files")
                raise FormatError(f"{path}: no {SEGMENT_SUFFIX} segments ({hint})")
        else:
            raise FileNotFoundError(f"{path}: no such recording")
        self.path = path
        self.damage = Damage()
        self._check_indices()

    def _check_indices(self) -> None:
        indices = [i for i, _ in self.segments]
        expected = range(0, indices[-1] + 1)
        self.damage.missing_segments = sorted(set(expected) - set(indices))
        if self.damage.missing_segments:
            self.damage.note(f"segment(s) {_ranges(self.damage.missing_segments)} missing "
                             "(deleted by the disk budget, or lost)")

    def __iter__(self) -> Iterator[Record]:
        return self.records()

    def records(self, types: Iterable[int] | None = None) -> Iterator[Record]:
        """Decoded records, optionally only of ``types``; damage is counted, never raised."""
        wanted = None if types is None else {int(t) for t in types}
        for index, path in self.segments:
            for rtype, t_rec, payload in self._segment_records(index, path):
                if rtype == RecordType.NOTE:
                    self._note_drops(payload)
                if wanted is not None and rtype not in wanted:
                    continue
                try:
                    value = decode_payload(rtype, t_rec, payload)
                except (FormatError, ValueError, struct.error, UnicodeError) as exc:
                    self.damage.undecodable += 1
                    self.damage.note(f"{path.name}: record type {rtype} at t {t_rec:.3f} s: "
                                     f"{exc}")
                    continue
                yield Record(rtype, t_rec, value, index)

    def meta(self) -> dict[str, Any]:
        """The first readable META record (settings, software, pipeline configuration): every
        segment starts with one, so only its first bytes are read; when every first record is
        damaged, the segments are searched past the damage (damage counted as it reads)."""
        found = self._first_meta()
        if found is not None:
            return found
        counted, self.damage = self.damage, Damage()  # reading records counts their damage
        try:
            for index, path in self.segments:
                for rtype, t_rec, payload in self._segment_records(index, path):
                    if rtype == RecordType.META:
                        with contextlib.suppress(FormatError, ValueError, UnicodeError):
                            return decode_payload(rtype, t_rec, payload)
        finally:
            self.damage = counted
        raise FormatError(f"{self.path}: no readable META record (the recorded configuration is "
                          "damaged in every segment)")

    def _first_meta(self) -> dict[str, Any] | None:
        for _, path in self.segments:
            try:
                with open(path, "rb") as fh:
                    head = fh.read(HEADER.size + RECORD_HEAD.size)
                    parse_segment_header(head)
                    _, rtype, length, t_rec = RECORD_HEAD.unpack_from(head, HEADER.size)
                    if rtype != RecordType.META or length > MAX_PAYLOAD:
                        continue
                    data = head + fh.read(length + CRC.size)
            except (OSError, FormatError, struct.error):
                continue
            if len(data) == len(head) + length + CRC.size and record_crc_ok(
                    data, HEADER.size, length):
                return decode_payload(rtype, t_rec, data[len(head):len(head) + length])
        return None

    def _note_drops(self, payload: bytes) -> None:
        import json

        try:
            note = json.loads(bytes(payload))
        except ValueError:
            return
        if note.get("kind") == "dropped":  # totals: keep the largest seen
            self.damage.dropped_records = max(self.damage.dropped_records, int(note["total"]))

    def _segment_records(self, index: int, path: Path) -> Iterator[tuple[int, float, bytes]]:
        try:
            data = path.read_bytes()
        except OSError as exc:
            self.damage.bad_segments += 1
            self.damage.note(f"{path.name}: {exc.strerror}")
            return
        view = memoryview(data)
        pos, n = HEADER.size, len(data)
        try:
            header_index = parse_segment_header(data)
        except FormatError as exc:
            # an intact magic with another version is not ours to guess at; damage is skipped
            pos = None if data.startswith(MAGIC) else self._resync(data, view, 0)
            if pos is None:
                self.damage.bad_segments += 1
                self.damage.note(f"{path.name}: {exc}")
                return
            self.damage.damaged_headers += 1
            self.damage.note(f"{path.name}: {exc}; records read from byte {pos}")
            header_index = index
        if header_index != index and SEGMENT_RE.match(path.name):
            self.damage.note(f"{path.name}: header says segment {header_index}")
        while pos < n:
            length = self._valid_at(data, view, pos)
            if length is None:
                nxt = self._resync(data, view, pos + 1)
                self.damage.skipped_bytes += (nxt if nxt is not None else n) - pos
                if nxt is None:
                    self.damage.truncated_segments += 1
                    self.damage.note(f"{path.name}: ends inside a record at byte {pos} "
                                     f"({n - pos} byte(s) skipped)")
                    return
                self.damage.corrupt_records += 1
                self.damage.note(f"{path.name}: damaged bytes {pos}..{nxt} skipped")
                pos = nxt
                continue
            _, rtype, _, t_rec = RECORD_HEAD.unpack_from(data, pos)
            start = pos + RECORD_HEAD.size
            yield rtype, t_rec, view[start:start + length]
            pos = start + length + CRC.size

    @staticmethod
    def _valid_at(data: bytes, view: memoryview, pos: int) -> int | None:
        """The payload length of a valid record at ``pos``, else None."""
        if len(data) - pos < RECORD_HEAD.size + CRC.size:
            return None
        sync, _, length, _ = RECORD_HEAD.unpack_from(data, pos)
        if sync != SYNC or length > MAX_PAYLOAD:
            return None
        if pos + RECORD_HEAD.size + length + CRC.size > len(data):
            return None
        return length if record_crc_ok(view, pos, length) else None

    @staticmethod
    def _resync(data: bytes, view: memoryview, pos: int) -> int | None:
        """The next position holding a valid record, or None."""
        while (pos := data.find(_SYNC_BYTES, pos)) >= 0:
            if RecordingReader._valid_at(data, view, pos) is not None:
                return pos
            pos += 1
        return None


def _ranges(indices: list[int]) -> str:
    out, start, prev = [], indices[0], indices[0]
    for i in [*indices[1:], None]:
        if i is not None and i == prev + 1:
            prev = i
            continue
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
        if i is not None:
            start = prev = i
    return ", ".join(out)
