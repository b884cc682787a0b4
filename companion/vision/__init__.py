"""Optical scene matching (the paper's ОПС): camera, map store, matcher; docs/vision.md."""
