"""Valve controllers and the closed loop with a plant (issue 5, first part)."""

from hydrapos.control.controllers import PressureBased, SensorFeedback, TimeBased
from hydrapos.control.loop import MoveResult, run_move, run_moves, run_sequence

__all__ = ["PressureBased", "SensorFeedback", "TimeBased", "MoveResult", "run_move", "run_moves", "run_sequence"]
