"""Replay: flight logs (``companion.logs``) and recordings through the deterministic pipeline,
scored against references.

* ``reader``, ``recording``, ``recording_log``, ``export``: reading a recording, its exact and
  raw-MAVLink replays, a recording as ``LogData``, its stored frames as files;
* ``runner``, ``estimates``, ``compare``, ``report``, ``calibrate``, ``progress``: a log's
  replay, its estimates against the reference, the report.
"""
