"""Calibration of the flow model: from operating points (``points``), component drops (``drops``),
logs with a displacement sensor and full strokes without one (``strokes``, ``closure``), the
valve's response (``delays``, ``valve``), the supply relation (``supply``), and each cylinder's k
learnt from its full strokes in service (``learning``); the calibration file (``model``)."""
