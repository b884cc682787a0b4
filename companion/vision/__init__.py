"""Optical scene matching (the paper's ОПС): camera model, map store, matcher; see docs/vision.md."""
