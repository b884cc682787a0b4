"""Recording folders on disk: naming, the disk budget and the segment file being written.

Layout: ``ROOT/SSSSSS-YYYYmmddTHHMMSSZ/NNNNNN.crec``. ``SSSSSS`` is a sequence number one above
the highest in ``ROOT``, so recordings sort in start order even when the clock is wrong (a Pi has
no real-time clock before NTP); the UTC stamp is for people. ``NNNNNN`` is the segment index.
"""

from __future__ import annotations

import errno
import os
import re
import time
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from companion.recorder.format import HEADER, SEGMENT_SUFFIX, segment_header

SESSION_RE = re.compile(r"^(\d{6,})-[0-9TZ]+$")
SEGMENT_RE = re.compile(r"^(\d{6,})" + re.escape(SEGMENT_SUFFIX) + "$")

FileOpener = Callable[[Path], BinaryIO]


def open_segment_file(path: Path) -> BinaryIO:
    """Unbuffered exclusive create: the writer batches itself, and never overwrites a file."""
    return open(path, "xb", buffering=0)


def session_dirs(root: Path) -> list[Path]:
    """Recording folders in ``root``, oldest first."""
    if not root.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in root.iterdir()
             if p.is_dir() and (m := SESSION_RE.match(p.name))]
    return [p for _, p in sorted(found)]


def segment_files(session: Path) -> list[tuple[int, Path]]:
    """(index, path) of a recording's segments in index order."""
    found = [(int(m.group(1)), p) for p in session.iterdir()
             if p.is_file() and (m := SEGMENT_RE.match(p.name))]
    return sorted(found)


def segment_path(session: Path, index: int) -> Path:
    return session / f"{index:06d}{SEGMENT_SUFFIX}"


def new_session_dir(root: Path) -> Path:
    """Create the next recording folder."""
    root.mkdir(parents=True, exist_ok=True)
    existing = session_dirs(root)
    seq = int(SESSION_RE.match(existing[-1].name).group(1)) + 1 if existing else 1
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    path = root / f"{seq:06d}-{stamp}"
    path.mkdir()
    return path


def enforce_budget(root: Path, budget_bytes: int, keep: Path | None) -> list[Path]:
    """Delete the oldest segments until all recordings in ``root`` fit ``budget_bytes``.

    ``keep`` (the segment being written) is never deleted; emptied folders are removed.
    Returns the deleted files.
    """
    segments = [p for s in session_dirs(root) for _, p in segment_files(s)]
    sizes = {p: _size(p) for p in segments}
    total = sum(sizes.values())
    deleted: list[Path] = []
    for p in segments:
        if total <= budget_bytes:
            break
        if p == keep:
            continue
        try:
            p.unlink()
        except FileNotFoundError:
            pass
        total -= sizes[p]
        deleted.append(p)
        if not any(p.parent.iterdir()):
            p.parent.rmdir()
    return deleted


def _size(p: Path) -> int:
    try:
        return p.stat().st_size
    except FileNotFoundError:
        return 0


class SegmentFile:
    """The segment being appended to. ``write`` either writes all bytes or raises ``OSError``
    after cutting the file back to its last complete record (so ENOSPC leaves no partial one).
    """

    def __init__(self, session: Path, index: int, opener: FileOpener = open_segment_file) -> None:
        self.path = segment_path(session, index)
        self.index = index
        self._fh = opener(self.path)
        self.size = 0
        self.write(segment_header(index))

    def write(self, data: bytes | bytearray | memoryview) -> None:
        view = memoryview(data)
        good = self.size
        try:
            while view:
                n = self._fh.write(view)
                if not n:
                    raise OSError(errno.ENOSPC, "no space left on device (short write)")
                view = view[n:]
                self.size += n
        except OSError:
            self._truncate(good)
            raise

    def _truncate(self, size: int) -> None:
        try:
            self._fh.truncate(size)
            self.size = size
        except OSError:
            pass  # the reader skips a partial last record anyway

    def sync(self) -> None:
        """Data to the device (fdatasync where there is one: metadata is not needed)."""
        fd = self._fh.fileno()
        (getattr(os, "fdatasync", None) or os.fsync)(fd)

    def close(self, sync: bool = True) -> None:
        try:
            if sync:
                self.sync()
        finally:
            self._fh.close()

    @property
    def empty(self) -> bool:
        return self.size <= HEADER.size


def sync_dir(path: Path) -> None:
    """fsync a folder so a new or deleted file's name survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
