"""Log readers: DataFlash, ULog, tlog, generic CSV (and RTKLIB files) -> ``LogData``.

``read_log`` picks the reader from the file's first bytes (``detect_format``), so a renamed file
still reads; every reader keeps what parsed of a damaged file and lists where it was damaged.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from companion.logs.model import LogData, LogError, ParseIssue, Reference

FORMATS = ("dataflash", "ulog", "tlog", "csv")
MAVLINK_STX = (0xFD, 0xFE)  # MAVLink 2 and 1 start bytes
HEAD_BYTES = 64 * 1024  # read to tell the format: room for a damaged tlog head and 3 packets
LOG_SUFFIXES = (".bin", ".ulg", ".tlog")  # the autopilot log files a folder is searched for

__all__ = ["FORMATS", "LOG_SUFFIXES", "LogData", "LogError", "ParseIssue", "Reference",
           "detect_format", "find_logs", "read_log"]


def find_logs(paths: list[Path]) -> list[Path]:
    """The files given, and every autopilot log under the folders given (by suffix, sorted)."""
    out: list[Path] = []
    for p in paths:
        out += (sorted(q for q in p.rglob("*") if q.is_file() and q.suffix.lower() in LOG_SUFFIXES)
                if p.is_dir() else [p])
    return out


def detect_format(path: str | Path) -> str:
    """``dataflash``, ``ulog``, ``tlog`` or ``csv`` from the content; LogError if none fits."""
    from companion.logs.dataflash import DATAFLASH_MAGIC
    from companion.logs.tlog import looks_like_tlog
    from companion.logs.ulog import ULOG_MAGIC

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(HEAD_BYTES)
    except OSError as exc:
        raise LogError(f"{path}: cannot read: {exc.strerror}") from exc
    if head.startswith(DATAFLASH_MAGIC):
        return "dataflash"
    if head.startswith(ULOG_MAGIC):
        return "ulog"
    if len(head) > 9 and head[8] in MAVLINK_STX:
        return "tlog"
    if head.lstrip().startswith((b"t_s", b"#")) or b"t_s," in head.split(b"\n", 1)[0]:
        return "csv"
    if looks_like_tlog(head):  # a tlog whose first packets are damaged
        return "tlog"
    raise LogError(f"{path}: unknown log format (not DataFlash, ULog, tlog or the CSV pair)")


def read_log(path: str | Path, fmt: str = "auto", gnss_csv: str | Path | None = None,
             undulation_m: float = 0.0, imu_instance: int | None = None,
             progress: Callable[[float], None] | None = None) -> LogData:
    """Read one log. ``undulation_m`` (geoid height N) turns MSL altitudes into ellipsoidal
    heights; ULog files carry both and ignore it. ``gnss_csv`` goes with the CSV format."""
    fmt = detect_format(path) if fmt == "auto" else fmt
    if fmt == "dataflash":
        from companion.logs.dataflash import read_dataflash

        return read_dataflash(path, undulation_m, imu_instance, progress)
    if fmt == "ulog":
        from companion.logs.ulog import read_ulog

        return read_ulog(path, None, undulation_m, progress)
    if fmt == "tlog":
        from companion.logs.tlog import read_tlog

        return read_tlog(path, undulation_m, progress)
    if fmt == "csv":
        from companion.logs.csvpair import read_csv_pair

        return read_csv_pair(path, gnss_csv, undulation_m)
    raise LogError(f"unknown format {fmt!r} (one of auto, {', '.join(FORMATS)})")
