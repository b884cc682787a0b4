"""Stored frames out of a recording, as files the service's ``dir:`` camera source reads."""

from __future__ import annotations

from pathlib import Path

from companion.recorder.format import RecordType
from companion.replay.reader import RecordingReader


def export_frames(path: str | Path, out_dir: str | Path, camera_id: str | None = None) -> int:
    """Write every stored frame as ``OUT/<capture t_s>.jpg`` (the recorded JPEG bytes, not
    re-encoded); ``camera.source = "dir:OUT"`` then plays them back. Returns the count."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for rec in RecordingReader(path).records((RecordType.FRAME_JPEG,)):
        frame = rec.payload
        if camera_id is not None and frame.camera_id != camera_id:
            continue
        (out / f"{frame.t_s:.6f}.jpg").write_bytes(frame.jpeg)
        n += 1
    return n
