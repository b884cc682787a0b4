"""Flight recorder: crash-safe rotating recordings of every input, and exact replay of them.

* ``config``: ``RecorderConfig`` (the ``[recorder]`` section);
* ``format``: the versioned record stream (docs/recorder.md);
* ``storage``: folders, segment files, the disk budget;
* ``recorder``: ``Recorder`` (non-blocking ``record_*``, writer thread);
* ``reader``: ``RecordingReader`` (records in order, damage counted), ``is_recording``;
* ``replay``: ``replay_recording`` (bit-identical estimates), ``check_replay``, and the raw
  MAVLink path (``decode_raw``, ``replay_raw``);
* ``taps``: ``RecordingFrameSource`` (frames recorded in the capture thread);
* ``logdata``: ``read_recording_log`` (a recording as ``LogData`` for ``companion replay``);
* ``export``: ``export_frames`` (stored frames as files for the ``dir:`` camera source).
"""

from importlib import import_module
from typing import Any

# Exports are imported on first use (PEP 562): ``companion.service.config`` can then import
# ``companion.recorder.config`` without a cycle through the service's pipeline.
_EXPORTS = {
    "RecorderConfig": "config",
    "Damage": "reader", "Record": "reader", "RecordingReader": "reader",
    "is_recording": "reader",
    "EventSink": "recorder", "Recorder": "recorder",
    "ReplayCheck": "replay", "check_replay": "replay", "decode_raw": "replay",
    "link_options_from_meta": "replay", "pipeline_events": "replay",
    "pipeline_from_meta": "replay", "pipeline_meta": "replay", "recorded_states": "replay",
    "replay_raw": "replay", "replay_recording": "replay",
    "RecordingFrameSource": "taps",
    "read_recording_log": "logdata",
    "export_frames": "export",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'companion.recorder' has no attribute {name!r}")
    value = getattr(import_module(f"companion.recorder.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value
