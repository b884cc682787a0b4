"""Flight recorder: crash-safe rotating recordings of every input, and exact replay of them.

* ``config``: ``RecorderConfig`` (the ``[recorder]`` section);
* ``format``: the versioned record stream (docs/recorder.md);
* ``storage``: folders, segment files, the disk budget;
* ``recorder``: ``Recorder`` (non-blocking ``record_*``, writer thread);
* ``reader``: ``RecordingReader`` (records in order, damage counted), ``is_recording``;
* ``replay``: ``replay_recording`` (bit-identical estimates), ``check_replay``, and the raw
  MAVLink path (``decode_raw``, ``replay_raw``);
* ``taps``: ``RecordingFrameSource`` (frames recorded in the capture thread);
* ``logdata``: ``read_recording_log`` (a recording as ``LogData`` for ``companion replay``).
"""

from companion.recorder.config import RecorderConfig
from companion.recorder.logdata import read_recording_log
from companion.recorder.reader import Damage, Record, RecordingReader, is_recording
from companion.recorder.recorder import EventSink, Recorder
from companion.recorder.replay import (
    ReplayCheck,
    check_replay,
    decode_raw,
    link_options_from_meta,
    pipeline_events,
    pipeline_from_meta,
    pipeline_meta,
    recorded_states,
    replay_raw,
    replay_recording,
)
from companion.recorder.taps import RecordingFrameSource

__all__ = [
    "Damage", "EventSink", "Record", "Recorder", "RecorderConfig", "RecordingFrameSource",
    "RecordingReader",
    "ReplayCheck", "check_replay", "decode_raw", "is_recording", "link_options_from_meta",
    "pipeline_events", "pipeline_from_meta", "pipeline_meta", "read_recording_log",
    "recorded_states", "replay_raw", "replay_recording",
]
