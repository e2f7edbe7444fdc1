"""Controllers that switch on/off directional valves to move cylinders to their targets.

One interface for all, vectorised over N cylinders (one controller for a face's supports):
:meth:`Controller.start` with each cylinder's target and known start position (or none: then
from where the controller believes it is, as between a face's moves), then every
control period (0.5 ms) :meth:`Controller.command` takes the sensor readings (SI, arrays of
shape (N,), as :class:`hydrapos.sim.plant.Readings` gives them) and returns the commands
(−1, 0 or +1 each). It runs unchanged against the simulator and, later, real I/O.

- :class:`TimeBased` — today's practice on faces: the valve on for distance / speed, the speed
  calibrated at one reference pressure (to a stop with a margin more); optionally scaled with
  the supply pressure read at rest by the orifice law.
- :class:`PressureBased` — the paper's method: the stroke estimated from inlet and return
  pressure, the valve off when the estimate plus the predicted run-on (estimated speed × the
  identified off delay, corrected for the estimated load where the load observer runs)
  reaches the target; a move shorter than that run-on a pulse, off before its flow has started
  where the estimator, run on with the valve off, ends at the target.
- :class:`SensorFeedback` — the same cut-off on a displacement sensor.

Safety in every one (:class:`Controller`): one command per cylinder (never both solenoids); a
maximum on-time per move; a sensor fault (NaN, out of range, or a signal frozen for 25 ms away
from 0, where a sensor clips a tank pressure) de-energises that valve and latches its
``fault``; a target short of a stop is never driven into (targets must lie inside the stroke,
and every cut-off aims at the target); a target at a stop is a move to it (pressure-based: on
until the estimator detects the stop, as a face drives its cylinders home; time-based: on for
its time and a margin more; sensor feedback: on until its sensor reads the stop). The
pressure-based controller also de-energises a move whose flow has stopped far from any stop for
``stall_time`` (a blocked ram: the estimator holds its estimate there) and reports where; sensor
feedback one whose sensor shows the piston standing short of its target for as long. Time-based
control has nothing to judge a stall by: its on-time alone bounds such a move.
"""

from __future__ import annotations

import numpy as np

from hydrapos.calibration.learning import LAST_STOP, StrokeLearner
from hydrapos.calibration.model import Calibration, FlowModel
from hydrapos.estimation import EstimatorSettings, StrokeEstimator
from hydrapos.estimation import kernel as EK

FROZEN_SAMPLES = 50  # 25 ms at 2 kHz of an exactly repeated value: a frozen sensor
P_RANGE = (-0.5e6, 40e6)


def _each(a, n: int, dtype=None) -> np.ndarray:
    """``a`` as an array (n,): itself where it has that shape (a closed loop's readings, every
    period: np.broadcast_to costs more than the rest of a check), else broadcast."""
    a = np.asarray(a, dtype=dtype)
    return a if a.shape == (n,) else np.broadcast_to(a, (n,))


class Controller:
    """Base: the moves' bookkeeping and the safety rules; subclasses decide when to stop.

    ``status`` per cylinder is ``idle``, ``moving``, ``done`` or ``fault`` (then ``fault``
    says why); ``switchings`` counts the off commands of the move.
    """

    #: the channels a controller reads (for fault detection)
    channels: tuple[str, ...] = ("p_in", "p_out")

    def __init__(self, stroke: float, n: int = 1, max_on_time: float = 60.0, tolerance: float = 1e-3):
        self.stroke = stroke
        self.n = n
        self.max_on_time = max_on_time
        self.tolerance = tolerance
        self.status = np.full(n, "idle", dtype=object)
        self.fault = np.full(n, "", dtype=object)
        self.direction = np.zeros(n, dtype=np.int8)
        self.switchings = np.zeros(n, dtype=np.int64)
        self.target = np.full(n, np.nan)  # no move yet
        self.to_stop = np.zeros(n, dtype=bool)

    def start(self, target, x0=None, t0: float = 0.0) -> None:
        """Begin a move of every cylinder from ``x0`` to ``target`` [m] (scalars or (N,)).
        ``x0`` None: from where the controller believes each cylinder is
        (:meth:`believed_position`), as on a face between moves, where nobody tells it."""
        target = np.broadcast_to(np.asarray(target, dtype=float), (self.n,)).copy()
        x0 = self.believed_position() if x0 is None else np.broadcast_to(np.asarray(x0, dtype=float), (self.n,)).copy()
        if not np.all(np.isfinite(x0)):
            raise ValueError("no start position: the first move needs x0 (the controller has no belief yet)")
        bad = np.flatnonzero(~((target >= 0.0) & (target <= self.stroke)))
        if bad.size:
            raise ValueError(f"target {target[bad[0]] * 1e3:g} mm (cylinder {bad[0]}) is outside the stroke "
                             f"0..{self.stroke * 1e3:g} mm")
        self.target, self.x0, self.t0 = target, x0, t0
        self.direction = np.where(np.abs(target - x0) <= self.tolerance, 0, np.sign(target - x0)).astype(np.int8)
        self.status = np.where(self.direction != 0, "moving", "done").astype(object)
        self.fault = np.full(self.n, "", dtype=object)
        self.switchings = np.zeros(self.n, dtype=np.int64)
        # a target at a stop (0 or the stroke) is a move to the stop, each strategy its own way
        self.to_stop = (self.direction != 0) & ((target <= 0.0) | (target >= self.stroke))
        self._driving = np.zeros(self.n, dtype=bool)  # (``_ready``)
        self._last = {ch: np.full(self.n, np.nan) for ch in self.channels}
        self._same = {ch: np.zeros(self.n, dtype=np.int64) for ch in self.channels}
        self._begin()

    def believed_position(self) -> np.ndarray:
        """Where the controller believes each cylinder is [m]: with nothing that measures it,
        where its last move was sent (time-based control assumes it got there); NaN before
        the first move."""
        return self.target.copy()

    def _begin(self) -> None:
        """Subclass hook at the start of a move."""

    def _faults(self, measured: dict) -> tuple[np.ndarray, np.ndarray | None]:
        """Per cylinder, whether its readings are wrong, and what is wrong ('' where nothing; None
        where nothing is wrong with any: the words are made only for a fault). The frozen counts
        are kept every sample."""
        wrong, found = np.zeros(self.n, dtype=bool), None
        for ch in self.channels:
            v = _each(measured[ch], self.n, float)
            lo, hi = (P_RANGE if ch.startswith("p_") else (-0.05, self.stroke + 0.05))
            same = v == self._last[ch]
            self._same[ch] = np.where(same, self._same[ch] + 1, 0)
            self._last[ch] = v.copy()
            # a reading pinned at 0 is a return at tank pressure clipped by the sensor, not a frozen
            # sensor (the full grid's DN10 runs faulted on it)
            frozen = (self._same[ch] >= FROZEN_SAMPLES) & (v != 0.0)
            bad = ~np.isfinite(v) | ~((v >= lo) & (v <= hi)) | frozen
            if not bad.any():
                continue
            found = np.full(self.n, "", dtype=object) if found is None else found
            for i in np.flatnonzero(bad & ~wrong):  # the first channel found wrong names it
                if not np.isfinite(v[i]):
                    found[i] = f"{ch} is NaN"
                elif not lo <= v[i] <= hi:
                    found[i] = f"{ch} = {v[i]:g} is out of range"
                else:
                    found[i] = f"{ch} is frozen at {v[i]:g}"
            wrong |= bad
        return wrong, found

    def command(self, time: float, valve_cmd_now, measured: dict) -> np.ndarray:
        """The valve commands for the next period, (N,) in {−1, 0, +1}."""
        now = _each(valve_cmd_now, self.n)
        self._observe(time, now, measured)
        moving = self.status == "moving"
        if not moving.any():
            return np.zeros(self.n, dtype=np.int8)
        wrong, words = self._faults(measured)
        faulted = moving & wrong
        if faulted.any():
            self.status[faulted], self.fault[faulted] = "fault", words[faulted]
        late = moving & ~faulted & (time - self.t0 > self.max_on_time)
        self.status[late] = "fault"
        self.fault[late] = f"the move exceeded its maximum on-time {self.max_on_time:g} s"
        going = moving & ~faulted & ~late
        words = self._trouble(time)
        if words is not None:
            stuck = going & (words != "")
            self.status[stuck], self.fault[stuck] = "fault", words[stuck]
            going &= ~stuck
        ready = self._ready(time)
        if ready is not None:  # a move that may not drive yet waits with its valve off; once on, it drives
            self._driving |= going & ready
            going &= self._driving
        stop = going & self._should_stop(time, measured)
        self.status[stop] = "done"
        self.switchings[stop] += 1
        return np.where(going & ~stop, self.direction, 0).astype(np.int8)

    def _observe(self, time: float, valve_cmd_now: np.ndarray, measured: dict) -> None:
        """Subclass hook: every sample, moving or not (estimators keep integrating)."""

    def _ready(self, time: float) -> np.ndarray | None:
        """Subclass hook: per cylinder whether its move may drive yet (None: every one may); one
        that may not waits, moving but with its valve off, its on-time counting."""
        return None

    def _trouble(self, time: float) -> np.ndarray | None:
        """Subclass hook: per cylinder what its own judgement finds wrong with the move ('' where
        nothing; None where nothing for any): that valve is de-energised and the words reported."""
        return None

    def _should_stop(self, time: float, measured: dict) -> np.ndarray:
        raise NotImplementedError


#: time-based control's margin on a move to a stop: the valve on for (1 + margin) × distance / speed,
#: so that a slower move still gets there (an assumption for today's practice; a face's sequence
#: sets its own, and a margin short of the speed's fall at a low supply leaves the piston short)
STOP_MARGIN = 0.25


#: s: how long the flow must stay stopped far from any stop before the pressure-based controller takes
#: it for a blocked ram and switches the valve off: past the 0.4 s in which the estimator tells a dip
#: of the supply drop from a stall (``estimation.kernel.STALL_SETTLE``); sensor feedback's the same
STALL_TIME = 0.5

#: sensor feedback's stall: the piston (its sensor's 50 ms mean) has gone less than STALL_DISTANCE [m]
#: the move's way in ``stall_time``, counted from START_ALLOWANCE [s] after the command at the
#: earliest: the valve's response and the chamber's filling (the slowest start of the full grid's
#: circuits, DN10 at 5 MPa with a 150 ms valve, first moves 2 mm 0.35 s after the command). The
#: mean's noise is 0.05 mm (the laser's 0.5 mm over 100 samples), so noise cannot fake the progress
STALL_DISTANCE = 2e-3
START_ALLOWANCE = 0.5
#: a move to a stop that stands within this fraction of the stroke of the stop (by its sensor) has
#: reached it: a sensor mounted or scaled off by up to 1 % of the stroke reads the stop there
STOP_READING = 0.01

#: s: how far ahead the pressure-based controller runs its estimator with the valve off to see where a
#: pulse would end: past any stop delay (the presets' 45-125 ms, longer under a load) and the run-on
PULSE_HORIZON = 0.5

REST_TAU = 0.2  # s: the running mean of p_in at rest a pressure-scaled time-based controller reads the supply from


class TimeBased(Controller):
    """The valve on for |target − x0| / speed, the speed measured once at a reference pressure;
    a target at a stop (0 or the stroke) with ``stop_margin`` more (:data:`STOP_MARGIN`), held
    on against the stop for whatever the move did not need of it.

    ``reference_pressure`` [Pa] (the supply pressure the speeds were measured at): each move's
    speeds scaled by √(p_supply / reference), the supply read as the running mean of p_in at rest
    (over ``REST_TAU``) before the move: the orifice law (Eq. 3) with the whole supply pressure
    as the drop, what an engineer who logs the supply pressure would do. Assumed: the load, the
    return pressure, the cylinder's friction and the valve's response are left out, as the
    plain time-based controller leaves them."""

    channels = ("p_in",)

    def __init__(self, stroke: float, speed_extend: float, speed_retract: float, stop_margin: float = STOP_MARGIN,
                 reference_pressure: float | None = None, **kw):
        super().__init__(stroke, **kw)
        if not stop_margin >= 0.0:
            raise ValueError(f"stop_margin {stop_margin:g}: must be 0 or more")
        if reference_pressure is not None and not reference_pressure > 0.0:
            raise ValueError(f"reference_pressure {reference_pressure:g} Pa: must be positive")
        self.speeds, self.stop_margin, self.reference = (speed_extend, speed_retract), stop_margin, reference_pressure
        self._rest = np.full(self.n, np.nan)  # the running mean of p_in at rest [Pa]
        self._t_last = np.nan

    def _observe(self, time, valve_cmd_now, measured):
        if self.reference is None:
            return
        p = _each(measured["p_in"], self.n, float)
        g = min((time - self._t_last) / REST_TAU, 1.0) if np.isfinite(self._t_last) else 1.0
        self._t_last = time
        at_rest = (valve_cmd_now == 0) & np.isfinite(p)
        self._rest = np.where(at_rest, np.where(np.isfinite(self._rest), self._rest + g * (p - self._rest), p), self._rest)

    def _begin(self) -> None:
        speed = np.where(self.direction >= 0, self.speeds[0], self.speeds[1])
        if self.reference is not None:  # (no reading at rest yet: the reference's speeds)
            speed = speed * np.sqrt(np.where(self._rest > 0.0, self._rest, self.reference) / self.reference)
        self.on_time = np.abs(self.target - self.x0) / speed * np.where(self.to_stop, 1.0 + self.stop_margin, 1.0)

    def _should_stop(self, time, measured):
        return time - self.t0 >= self.on_time


class _CutOff(Controller):
    """Off when the position plus the predicted run-on reaches the target."""

    def __init__(self, stroke: float, run_on_time: float, run_on_retract: float | None = None, **kw):
        super().__init__(stroke, **kw)
        self.run_on = (run_on_time, run_on_time if run_on_retract is None else run_on_retract)

    def _position_speed(self, time, measured) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _should_stop(self, time, measured):
        x, v = self._position_speed(time, measured)
        run_on = np.where(self.direction >= 0, self.run_on[0], self.run_on[1])
        return (x + v * run_on - self.target) * self.direction >= 0.0


class PressureBased(_CutOff):
    """The paper's controller: the stroke from pressure (a :class:`StrokeEstimator` on the
    calibration), off when it plus speed × the identified off delay reaches the target.
    ``observe_load`` runs the estimator's load observer (``calibration.supply`` needed);
    ``run_on_per_load`` [s/N] is how the run-on changes with that load (a sensor log's), by
    default the calibration's stop delays' change with it. ``cylinders``: the names of a face's
    cylinders (``n`` of them), each estimated with its own k and valve delays where the
    calibration has them, and each cut off with its own valve's off delay.

    A target at a stop (0 or the stroke) is a move to the stop: the valve stays on until the
    estimator detects the stop from the pressures (the supply line's drop vanishing), then goes
    off, as a face drives its cylinders to their stops; the maximum on-time still bounds it.
    ``learn``: each cylinder's k learnt from those full strokes as it works
    (:class:`hydrapos.calibration.learning.StrokeLearner` on every sample, at ``sample_rate``),
    the estimator given it after each; :attr:`learner` holds what was learnt.

    A move whose flow stops far from any stop (the estimator's ``stalled`` flag: the drop gone
    where neither the estimate's uncertainty nor an unknown load can put the stop) for
    ``stall_time`` [s] is a blocked ram: the valve goes off and the move is a fault that says
    where. Pushing on would change nothing the pressures could see, and the estimate, held at the
    stall, would never reach the target.

    Every judgement of a stop or a stall weighs the supply line's drop against the noise of the
    supply pressure at rest, so a move waits, its valve off, until the estimator has seen
    ``MIN_EVIDENCE`` (0.2 s) of rest (:meth:`StrokeEstimator.knows_the_rest`): a controller
    started and sent at once watches the supply that long first; one that has watched a face's
    rests drives at once."""

    def __init__(self, calibration: Calibration, stroke: float, pipe: str | None = None,
                 observe_load: bool = False, run_on_per_load: tuple[float, float] | None = None,
                 cylinders=None, learn: bool = False, sample_rate: float = 2000.0,
                 stall_time: float = STALL_TIME, **kw):
        n = kw.setdefault("n", 1 if cylinders is None else len(cylinders))
        settings = EstimatorSettings(observe_load=observe_load)
        self.estimator = StrokeEstimator.from_calibration(calibration, stroke, pipe=pipe, n=n, cylinders=cylinders,
                                                          settings=settings)
        self.learner = None
        if learn:
            self.learner = StrokeLearner(calibration, pipe, [str(j) for j in range(n)] if cylinders is None else cylinders,
                                         stroke, sample_rate)
        # each cylinder's off delays (its own valve's, where the calibration has them)
        super().__init__(stroke, run_on_time=self.estimator.prm[:, EK.DELAY_OFF_E].copy(),
                         run_on_retract=self.estimator.prm[:, EK.DELAY_OFF_R].copy(), **kw)
        # s/N, extending and retracting: given (from sensor logs at two loads), else the stop delays'
        # change with the load that the calibration's estimator follows (the same valve closing: each
        # cylinder's own valve's, in its parameter row, where the calibration has one)
        prm = self.estimator.prm
        self.run_on_per_load = ((prm[:, EK.LOAD_OFF_E].copy(), prm[:, EK.LOAD_OFF_R].copy()) if run_on_per_load is None
                                else run_on_per_load)
        self._x = np.zeros(n)
        self._v = np.zeros(n)
        self._stopped = np.zeros(n, dtype=bool)  # the stop detected in this move
        if not stall_time > 0.0:
            raise ValueError(f"stall_time {stall_time:g} s: must be positive")
        self.stall_time = stall_time
        self._stall_since = np.full(n, np.nan)  # when the flow stopped far from any stop
        self._stall_x = np.full(n, np.nan)  # the estimate when the stall began
        self._dt = np.nan  # s from one sample to the next, as the readings come

    def start(self, target, x0=None, t0=0.0):
        if x0 is not None:  # a move from a known position ...
            self.estimator.place(x0)
            if self.learner is not None:  # (a piston told to rest at a stop: its next move may be a full stroke)
                at = np.broadcast_to(np.asarray(x0, dtype=float), (self.n,))
                known = (at <= 0.0) | (at >= self.stroke)
                self.learner.state[known, LAST_STOP] = np.where(at[known] <= 0.0, -1.0, 1.0)
        super().start(target, x0, t0)
        self._stopped = np.zeros(self.n, dtype=bool)  # to a stop: on until the estimator detects it

    def believed_position(self) -> np.ndarray:
        return self.estimator.x  # ... or from where the estimate has it

    def _observe(self, time, valve_cmd_now, measured):
        # ... and the estimator follows every sample, moving or not
        cmd = valve_cmd_now[None, :]
        p_in = np.asarray(measured["p_in"], dtype=float).reshape(1, -1)
        p_out = np.asarray(measured["p_out"], dtype=float).reshape(1, -1)
        st = self.estimator.state  # (its last sample's time: the readings' step)
        self._dt = time - st[0, EK.T_LAST] if st[0, EK.HAVE_T] > 0.0 else np.nan
        o = self.estimator.update([time], cmd, p_in, p_out)
        self._p_in, self._p_out = p_in[0], p_out[0]
        self._x = o["x"][0]
        d = np.where(self.status == "moving", self.direction, 0)
        area = np.where(d >= 0, self.estimator.prm[:, EK.AIN_E], self.estimator.prm[:, EK.AIN_R])
        self._v = d * o["flow"][0] / area
        self._stopped |= (o["flags"][0] & EK.STOP_DETECTED) > 0
        # a stall: the estimator holds the estimate and flags every sample until the drop is back
        stalled = (o["flags"][0] & EK.STALLED) > 0
        began = stalled & np.isnan(self._stall_since)
        self._stall_x = np.where(began, self._x, self._stall_x)
        self._stall_since = np.where(stalled, np.where(began, time, self._stall_since), np.nan)
        if self.learner is not None and self.learner.update([time], cmd, p_in, p_out, load=o["load"]):
            self.estimator.set_k(*self.learner.k())

    def _position_speed(self, time, measured):
        return self._x, self._v

    def _ready(self, time):
        return self.estimator.knows_the_rest(self._dt)

    def _trouble(self, time):
        stuck = time - self._stall_since >= self.stall_time  # (NaN compares false)
        if not stuck.any():
            return None
        words = np.full(self.n, "", dtype=object)
        for i in np.flatnonzero(stuck):
            words[i] = (f"the flow stopped at {self._stall_x[i] * 1e3:.0f} mm (estimated), "
                        f"{abs(self.target[i] - self._stall_x[i]) * 1e3:.0f} mm short of the target and far from any "
                        f"stop, for {self.stall_time:g} s: a blocked ram")
        return words

    def _should_stop(self, time, measured):
        return np.where(self.to_stop, self._stopped, self._cut_off())

    def _cut_off(self):
        # the run-on grows with a load that helps the motion and shrinks with one against it
        # (``run_on_per_load``: a sensor's, or the stop delays' line); the load is the estimator's
        load = self.estimator.state[:, EK.LOAD]
        slope = np.where(self.direction >= 0, self.run_on_per_load[0], self.run_on_per_load[1])
        run_on = np.where(self.direction >= 0, self.run_on[0], self.run_on[1]) + slope * load
        # and the filling chamber's fluid expands into the run-on (the estimator's compression model)
        release = EK.release_at(self.estimator.prm, self.estimator.state, self.direction.astype(float),
                                np.asarray(self.target, dtype=float))
        cut = (self._x + self._v * np.maximum(run_on, 0.0) + release - self.target) * self.direction >= 0.0
        # before the flow has started a valve-off still lets it come (from the start delay to the stop
        # delay after the off), and until the filling chamber's compression is filled the piston does
        # not follow it: a move shorter than that gives is cut off as the estimator, run on from now
        # with the valve off, says it would end at the target (a pulse)
        # (asked only where it could matter: before the flow, where the target is within what a
        # valve-off now could still give; while the fill lasts, where the rule above would go off)
        st = self.estimator.state
        pending = self._driving & ~self.to_stop & (st[:, EK.CMD_RAW] == self.direction) & (
            ((st[:, EK.CMD] == 0.0) | (st[:, EK.FILL] > 0.0)))
        if pending.any():
            pending &= np.where(st[:, EK.CMD] == 0.0, np.abs(self.target - self._x) <= self._pulse_reach(), cut)
        if pending.any():
            end = self.estimator.end_if_off(pending, self._p_in, self._p_out, self._dt, PULSE_HORIZON)
            cut = np.where(pending, (end - self.target) * self.direction >= 0.0, cut)
        return cut

    def _pulse_reach(self) -> np.ndarray:
        """Per cylinder, a bound [m] on how far a valve-off now could still let the piston go: twice
        the model's speed at the pressures of the sample for the stop delay and the load's change
        of it (the flow of a pulse lasts at most its stop delay after the off). Only a move this
        short is run on as a pulse: a long one's start costs no run of the estimator."""
        prm, load = self.estimator.prm, self.estimator.state[:, EK.LOAD]
        reach = []
        for direction, (a_in, a_out, k, force, n, off, per_load) in (
                ("extend", (EK.AIN_E, EK.AOUT_E, EK.K_E, EK.F_E, EK.N_E, EK.DELAY_OFF_E, EK.LOAD_OFF_E)),
                ("retract", (EK.AIN_R, EK.AOUT_R, EK.K_R, EK.F_R, EK.N_R, EK.DELAY_OFF_R, EK.LOAD_OFF_R))):
            model = FlowModel("", direction, "", prm[:, a_in], prm[:, a_out], prm[:, k], prm[:, force], prm[:, n])
            speed = np.abs(model.speed(self._p_in, self._p_out, load))  # (each cylinder's own model, as arrays)
            reach.append(2.0 * speed * (prm[:, off] + np.abs(prm[:, per_load] * load)))
        return np.where(self.direction >= 0, *reach)


class SensorFeedback(_CutOff):
    """The same cut-off on a displacement sensor (the reference a sensor-equipped cylinder
    gives): position and speed from a 50 ms least-squares line through the sensor (over 10 ms
    the laser's noise makes the speed 20 % noisy, and the first noisy prediction past the
    target stops the valve early). A target at a stop: on until the sensor reads the piston
    within ``tolerance`` of it, or until the piston stands (as for a stall, below) within
    :data:`STOP_READING` of the stroke from it: a sensor that reads the stop a few mm off.

    A piston that stands short of its target (its sensor's 50 ms mean less than
    :data:`STALL_DISTANCE` further the move's way) for ``stall_time`` [s], from
    :data:`START_ALLOWANCE` after the command on, is a blocked ram: the valve goes off and the
    move is a fault that says where."""

    channels = ("x",)

    def __init__(self, stroke: float, run_on_time: float, window: int = 100, stall_time: float = STALL_TIME, **kw):
        super().__init__(stroke, run_on_time, **kw)
        if not stall_time > 0.0:
            raise ValueError(f"stall_time {stall_time:g} s: must be positive")
        self.window, self.stall_time = window, stall_time
        self._last_x = np.full(self.n, np.nan)  # the latest reading
        self._begin()

    def _begin(self) -> None:
        self._t = np.full(self.window, np.nan)
        self._x = np.full((self.window, self.n), np.nan)
        self._k = 0

    def start(self, target, x0=None, t0=0.0):
        super().start(target, x0, t0)
        self._anchor, self._anchor_t = self.x0.copy(), np.full(self.n, t0)  # where the move last gained ground, when
        self._at_stop = np.zeros(self.n, dtype=bool)  # a move to a stop standing where its sensor reads it

    def _trouble(self, time):
        if self._k == 0:
            return None
        at = self._x[:min(self._k, self.window)].mean(axis=0)
        ahead = (at - self._anchor) * self.direction >= STALL_DISTANCE
        self._anchor = np.where(ahead, at, self._anchor)
        self._anchor_t = np.where(ahead, time, self._anchor_t)
        stuck = time - np.maximum(self._anchor_t, self.t0 + START_ALLOWANCE) >= self.stall_time
        at_stop = stuck & self.to_stop & (np.abs(self.target - at) <= STOP_READING * self.stroke)
        self._at_stop |= at_stop
        stuck &= ~at_stop
        if not stuck.any():
            return None
        words = np.full(self.n, "", dtype=object)
        for i in np.flatnonzero(stuck):
            words[i] = (f"the piston stands at {at[i] * 1e3:.0f} mm (sensor), {abs(self.target[i] - at[i]) * 1e3:.0f} mm "
                        f"short of the target, for {self.stall_time:g} s with the valve on: a blocked ram")
        return words

    def believed_position(self) -> np.ndarray:
        return self._last_x.copy()  # the sensor's

    def _observe(self, time, valve_cmd_now, measured):
        self._last_x = _each(measured["x"], self.n, float).copy()
        i = self._k % self.window
        self._t[i] = time
        self._x[i] = self._last_x
        self._k += 1

    def _should_stop(self, time, measured):
        cut = super()._should_stop(time, measured)
        if not self.to_stop.any():
            return cut
        arrived = (np.abs(_each(measured["x"], self.n, float) - self.target) <= self.tolerance) | self._at_stop
        return np.where(self.to_stop, arrived, cut)

    def _position_speed(self, time, measured):
        x_now = np.asarray(measured["x"], dtype=float)
        if self._k < self.window:  # a slope over a few noisy samples would stop the valve at once
            return x_now, np.zeros(self.n)
        m = min(self._k, self.window)
        t = self._t[:m] - time
        x = self._x[:m]
        tc = t - t.mean()
        slope = (tc[:, None] * (x - x.mean(axis=0))).sum(axis=0) / (tc @ tc)
        return x.mean(axis=0) - slope * t.mean(), slope
