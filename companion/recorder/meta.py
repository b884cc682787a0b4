"""What a recording's META record says about the pipeline, so a replay rebuilds the same one.

``companion.replay.recording.pipeline_from_meta`` reads it back.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from companion.config import section_values
from companion.core.pipeline import Pipeline


def pipeline_meta(pipeline: Pipeline) -> dict[str, Any]:
    """What ``Recorder.start(meta=...)`` should carry so a replay builds the same pipeline."""
    options = {k: v for k, v in asdict(pipeline.options).items() if k != "record"}
    return {"pipeline": {"nav": pipeline.params.to_dict(),
                         "init": section_values(pipeline.init_cfg),  # what section_from_dict reads
                         "options": options}}
