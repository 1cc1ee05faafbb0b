"""NudgeSeg: zero-shot object segmentation by repeated physical interaction."""

__version__ = "0.1.0"
