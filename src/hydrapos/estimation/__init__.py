"""Stroke estimation from inlet and return pressure, for one cylinder or a whole face."""

from hydrapos.estimation.estimator import FLAGS, EstimatorSettings, StrokeEstimator

__all__ = ["FLAGS", "EstimatorSettings", "StrokeEstimator"]
