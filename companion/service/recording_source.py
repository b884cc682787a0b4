"""Adapters that feed the recorder from the service's inputs without changing them."""

from __future__ import annotations

from companion.recorder.recorder import Recorder
from companion.service.camera import FrameSource
from companion.types import Frame


class RecordingFrameSource:
    """A ``FrameSource`` that records every frame it hands on (capture time always, the image
    at the recorder's reduced rate), in the capture thread: the loop is not involved."""

    def __init__(self, source: FrameSource, recorder: Recorder) -> None:
        self.source = source
        self.recorder = recorder

    def read(self) -> Frame | None:
        frame = self.source.read()
        if frame is not None:
            self.recorder.record_frame(frame)
        return frame

    def close(self) -> None:
        self.source.close()
