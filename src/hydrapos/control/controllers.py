"""Controllers that switch an on/off directional valve to move a cylinder to a target.

One interface for all: :meth:`Controller.start` with the target and the known start position,
then every control period (0.5 ms) :meth:`Controller.command` takes the sensor readings of one
cylinder (SI, as :class:`hydrapos.sim.plant.Readings` gives them) and returns −1, 0 or +1. It
runs unchanged against the simulator and, later, real I/O.

- :class:`TimeBased` — today's practice on faces: the valve on for distance / speed, the speed
  calibrated at one reference pressure.
- :class:`PressureBased` — the paper's method: the stroke estimated from inlet and return
  pressure, the valve off when the estimate plus the predicted run-on (estimated speed × the
  identified off delay) reaches the target.
- :class:`SensorFeedback` — the same cut-off on a displacement sensor.

Safety in every one (:class:`Controller`): one command at a time (never both solenoids); a
maximum on-time per move; a sensor fault (NaN, out of range, or a signal frozen for 25 ms)
de-energises the valve and latches ``fault``; a target short of a stop is never driven into.
"""

from __future__ import annotations

import math

import numpy as np

from hydrapos.calibration.model import Calibration
from hydrapos.estimation import StrokeEstimator
from hydrapos.estimation import kernel as EK

FROZEN_SAMPLES = 50  # 25 ms at 2 kHz of an exactly repeated value: a frozen sensor
P_RANGE = (-0.5e6, 40e6)


class Controller:
    """Base: the move's bookkeeping and the safety rules; subclasses decide when to stop."""

    #: the channels a controller reads (for fault detection)
    channels: tuple[str, ...] = ("p_in", "p_out")

    def __init__(self, stroke: float, max_on_time: float = 60.0, tolerance: float = 1e-3):
        self.stroke = stroke
        self.max_on_time = max_on_time
        self.tolerance = tolerance
        self.status = "idle"
        self.fault = ""

    def start(self, target: float, x0: float, t0: float = 0.0) -> None:
        if not 0.0 <= target <= self.stroke:
            raise ValueError(f"target {target * 1e3:g} mm is outside the stroke 0..{self.stroke * 1e3:g} mm")
        self.target, self.x0, self.t0 = target, x0, t0
        self.direction = 0 if abs(target - x0) <= self.tolerance else (1 if target > x0 else -1)
        self.status = "moving" if self.direction else "done"
        self.fault = ""
        self.switchings = 0
        self._last: dict[str, float] = {}
        self._same: dict[str, int] = {}
        self._begin()

    def _begin(self) -> None:
        """Subclass hook at the start of a move."""

    def _faulty(self, measured: dict) -> str:
        for ch in self.channels:
            v = float(measured[ch])
            lo, hi = (P_RANGE if ch.startswith("p_") else (-0.05, self.stroke + 0.05))
            if not math.isfinite(v):
                return f"{ch} is NaN"
            if not lo <= v <= hi:
                return f"{ch} = {v:g} is out of range"
            if self._last.get(ch) == v:
                self._same[ch] = self._same.get(ch, 0) + 1
                if self._same[ch] >= FROZEN_SAMPLES:
                    return f"{ch} is frozen at {v:g}"
            else:
                self._same[ch] = 0
            self._last[ch] = v
        return ""

    def command(self, time: float, valve_cmd_now: int, measured: dict) -> int:
        """The valve command for the next period (−1, 0, +1)."""
        self._observe(time, valve_cmd_now, measured)
        if self.status != "moving":
            return 0
        fault = self._faulty(measured)
        if fault:
            self.status, self.fault = "fault", fault
            return 0
        if time - self.t0 > self.max_on_time:
            self.status, self.fault = "fault", f"the move exceeded its maximum on-time {self.max_on_time:g} s"
            return 0
        if self._should_stop(time, measured):
            self.status = "done"
            self.switchings += 1
            return 0
        return self.direction

    def _observe(self, time: float, valve_cmd_now: int, measured: dict) -> None:
        """Subclass hook: every sample, moving or not (estimators keep integrating)."""

    def _should_stop(self, time: float, measured: dict) -> bool:
        raise NotImplementedError


class TimeBased(Controller):
    """The valve on for |target − x0| / speed, the speed measured once at a reference pressure."""

    channels = ("p_in",)

    def __init__(self, stroke: float, speed_extend: float, speed_retract: float, **kw):
        super().__init__(stroke, **kw)
        self.speeds = {1: speed_extend, -1: speed_retract}

    def _begin(self) -> None:
        if self.direction:
            self.on_time = abs(self.target - self.x0) / self.speeds[self.direction]

    def _should_stop(self, time, measured) -> bool:
        return time - self.t0 >= self.on_time


class _CutOff(Controller):
    """Off when the position plus the predicted run-on reaches the target."""

    def __init__(self, stroke: float, run_on_time: float, **kw):
        super().__init__(stroke, **kw)
        self.run_on_time = run_on_time

    def _position_speed(self, time, measured) -> tuple[float, float]:
        raise NotImplementedError

    def _should_stop(self, time, measured) -> bool:
        x, v = self._position_speed(time, measured)
        predicted = x + v * self.run_on_time
        return (predicted - self.target) * self.direction >= 0.0


class PressureBased(_CutOff):
    """The paper's controller: the stroke from pressure (a :class:`StrokeEstimator` on the
    calibration), off when it plus speed × the identified off delay reaches the target."""

    def __init__(self, calibration: Calibration, stroke: float, pipe: str | None = None, **kw):
        self.estimator = StrokeEstimator.from_calibration(calibration, stroke, pipe=pipe)
        st = self.estimator.settings
        run_on = {1: st.delay_off, -1: st.delay_off if st.delay_off_retract is None else st.delay_off_retract}
        super().__init__(stroke, run_on_time=run_on[1], **kw)
        self._run_on = run_on
        self._x = 0.0
        self._v = 0.0

    def start(self, target, x0, t0=0.0):
        self.estimator.state[:, EK.X] = x0  # a move starts from a known position ...
        self.estimator.state[:, EK.SIG] = 0.0
        super().start(target, x0, t0)
        if self.direction:
            self.run_on_time = self._run_on[self.direction]

    def _observe(self, time, valve_cmd_now, measured):
        # ... and the estimator follows every sample, moving or not
        o = self.estimator.update([time], [valve_cmd_now], [measured["p_in"]], [measured["p_out"]])
        self._x = float(o["x"][0])
        d = self.direction if self.status == "moving" else 0
        area = self.estimator.prm[0, EK.AIN_E] if d >= 0 else self.estimator.prm[0, EK.AIN_R]
        self._v = d * float(o["flow"][0]) / area

    def _position_speed(self, time, measured):
        return self._x, self._v


class SensorFeedback(_CutOff):
    """The same cut-off on a displacement sensor (the reference a sensor-equipped cylinder
    gives): position and speed from a 10 ms running fit of the sensor."""

    channels = ("x",)

    def __init__(self, stroke: float, run_on_time: float, window: int = 20, **kw):
        super().__init__(stroke, run_on_time, **kw)
        self.window = window
        self._t: list[float] = []
        self._x: list[float] = []

    def _observe(self, time, valve_cmd_now, measured):
        self._t.append(time)
        self._x.append(float(measured["x"]))
        if len(self._t) > self.window:
            del self._t[0], self._x[0]

    def _position_speed(self, time, measured):
        if len(self._t) < 3:
            return float(measured["x"]), 0.0
        t = np.asarray(self._t) - self._t[-1]
        slope, intercept = np.polyfit(t, np.asarray(self._x), 1)
        return float(intercept), float(slope)
