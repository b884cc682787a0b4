"""Flight recorder: crash-safe rotating recordings of every input (reading and replaying them
is ``companion.replay``).

* ``config``: ``RecorderConfig`` (the ``[recorder]`` section);
* ``format``: the versioned record stream (docs/recorder.md), shared with the reader;
* ``storage``: folders, segment files, the disk budget;
* ``recorder``: ``Recorder`` (non-blocking ``record_*``, writer thread);
* ``meta``: ``pipeline_meta`` (the pipeline configuration a recording carries).
"""
