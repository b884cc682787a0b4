"""A recording as ``LogData``, so ``companion replay``'s summary, report and comparison take
recordings like any other log: the recorded pipeline inputs as streams, the recorded estimates
as the reference, the reader's damage as issues. Estimates to compare come from
``replay_recording`` (exact), not from ``run_replay`` (which drops vision fixes and resets).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from companion.logs.model import AttitudeSample, BaroSample, LogData, ParseIssue
from companion.recorder.format import FormatError, RecordType
from companion.replay.estimates import Estimates
from companion.replay.reader import RecordingReader
from companion.replay.recording import PIPELINE_TYPES


def read_recording_log(path: str | Path) -> LogData:
    """The recording at ``path`` (folder or segment) as ``LogData`` (format ``recording``)."""
    reader = RecordingReader(path)
    data = LogData(format="recording", path=str(path))
    states = []
    kinds: dict[str, int] = {}
    for rec in reader.records((*PIPELINE_TYPES, RecordType.NAV_STATE)):
        if rec.type == RecordType.NAV_STATE:
            states.append(rec.payload)
            continue
        ev = rec.payload
        kinds[ev.kind] = kinds.get(ev.kind, 0) + 1
        if ev.kind == "imu":
            data.imu.append(ev.payload)
        elif ev.kind == "gnss":
            data.gnss.append(ev.payload)
        elif ev.kind == "attitude":
            data.attitude.append(AttitudeSample(ev.payload[0], np.asarray(ev.payload[1])))
        elif ev.kind == "baro":
            data.baro.append(BaroSample(*ev.payload))
    data.messages = sum(kinds.values()) + len(states)
    if states:
        data.reference = Estimates.from_states(states).to_reference("recorded estimates")
    data.issues = [ParseIssue(str(reader.path), issue) for issue in reader.damage.issues]
    if not reader.damage.clean:
        data.issues.append(ParseIssue(str(reader.path), reader.damage.summary()))
    try:
        recorded = reader.meta()
    except FormatError as exc:
        recorded = None
        data.issues.append(ParseIssue(str(reader.path), str(exc)))
    data.meta.update(recording=recorded, events=kinds, damage=reader.damage.summary())
    return data
