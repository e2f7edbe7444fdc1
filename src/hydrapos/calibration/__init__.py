"""Calibration of the flow model from operating points (and, later, logs and full strokes)."""
