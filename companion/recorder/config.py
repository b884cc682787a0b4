"""The ``[recorder]`` settings: the recorder's own section of the configuration kit.

Field metadata carries each option's documentation and range (``companion.config``);
``ServiceConfig.recorder`` is this class, so ``companion config --print-default`` documents it.
This module imports nothing of the service, so ``companion.service.config`` can import it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from companion.config import ConfigError, option, section_from_dict

MB = 1024 * 1024


@dataclass(frozen=True)
class RecorderConfig:
    enabled: bool = option(False, "record every input (raw MAVLink, pipeline events, vision fixes, "
                                  "states, frames) for exact replay")
    directory: str = option("/var/lib/companion/recordings",
                            "folder holding one sub-folder per recording (per service start)")
    segment_mb: float = option(64.0, "a segment file is closed and the next begun at this size",
                               gt=0, max=2048)
    budget_mb: float = option(2048.0, "total size of all recordings in the folder; the oldest "
                                      "segments are deleted beyond it (at least 2 segments)", gt=0)
    min_free_mb: float = option(256.0, "recording stops (with an event) when the file system has "
                                       "less free space than this", min=0)
    frame_every_s: float = option(1.0, "store a JPEG of at most one frame per this interval "
                                       "(0 = no images; capture times are always recorded)", min=0)
    jpeg_quality: int = option(85, "JPEG quality of stored frames", min=1, max=100)
    state_rate_hz: float = option(10.0, "NavState records per second (0 = none); replay checks "
                                        "its estimates against these", min=0, max=1000)
    flush_s: float = option(1.0, "written data is fsync'ed at least this often: a power cut "
                                 "loses at most this much", gt=0, max=60)
    queue_size: int = option(50000, "records waiting for the writer thread; beyond it records are "
                                    "dropped and counted", min=100)
    raw_mavlink: bool = option(True, "also record the raw MAVLink bytes in and out")

    def __post_init__(self) -> None:
        if self.budget_mb < 2.0 * self.segment_mb:
            raise ConfigError("recorder.budget_mb",
                              f"{self.budget_mb} must be at least 2 x segment_mb "
                              f"({2.0 * self.segment_mb})")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RecorderConfig:
        """Validate a ``[recorder]`` table; unknown keys and bad values raise ``ConfigError``."""
        return section_from_dict("recorder", cls, data)

    @property
    def segment_bytes(self) -> int:
        return int(self.segment_mb * MB)

    @property
    def budget_bytes(self) -> int:
        return int(self.budget_mb * MB)

    @property
    def min_free_bytes(self) -> int:
        return int(self.min_free_mb * MB)
