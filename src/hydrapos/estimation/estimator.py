"""The stroke estimator: pressures in, stroke with its uncertainty out, for N cylinders.

``StrokeEstimator.update(time, valve_cmd, p_in, p_out)`` takes a chunk of samples (shape
(M,) for one cylinder or (M, N) for N), carries its state to the next chunk, and returns the
estimate at every sample; :meth:`StrokeEstimator.update_by_cylinder` does the same for arrays
(N, M), one row per cylinder, the fast way through whole logs.

What it does at each sample (``estimation/kernel.py``):

- flow from the calibrated model of the commanded direction (Eqs. 15 and 27), with the load
  estimated as the move goes from the supply relation (``calibration/supply.py``) where the
  calibration has one;
- stroke by integrating flow over area (Eq. 18), clamped to [0, stroke];
- uncertainty ±σ growing by ``sigma_rel`` × |Δx| (a flow model's error is mostly bias, so
  it accumulates linearly), and at 100 % of |Δx| through a dropout;
- a stop detector: in hold the inlet pressure shows the supply pressure; while the piston
  moves the supply line (and the pump's relief characteristic) drop it; when that drop
  vanishes for ``stop_hold`` during a move, and the samples' evidence says it has gone
  (``stop_evidence``: a small drop in noise), the piston has reached a stop. If the estimate is
  within 4σ (or 5 % of the stroke) of that stop, or within what an unknown load of twice
  ``load_sigma`` (the observer's posterior where it runs) would have carried the piston ahead,
  it re-zeros there and σ shrinks to ``stop_sigma``; otherwise the cylinder stalled (a blocked
  ram): it is flagged, and the estimate holds while the drop stays gone (what the model's flow
  would have integrated meanwhile is restored if the drop comes back within 0.4 s: a dip, no
  stall);
- faults: a NaN or out-of-range pressure is flagged per sample; the last good flow is held
  and the uncertainty grows; no sample is dropped, reordered or invented.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from hydrapos.calibration.model import Calibration, FlowModel
from hydrapos.errors import HydraposError
from hydrapos.estimation import kernel as EK

#: flag name -> bit, as written to ``flags`` per sample
FLAGS = {
    "bad_sample": EK.BAD_SAMPLE,
    "stop_detected": EK.STOP_DETECTED,
    "at_stop": EK.AT_A_STOP,
    "stalled": EK.STALLED,
    "no_hold_reference": EK.NO_HOLD_REFERENCE,
}


@dataclass(frozen=True)
class EstimatorSettings:
    """Tuning of the estimator; every default with its reason.

    - ``sigma_rel`` 0.01: the flow model's relative error, 1 σ (replace with the calibration's
      leave-one-out error);
    - ``p_max`` 40 MPa: the pressure sensors' range (Table 2);
    - ``tau_fast`` 20 ms, ``tau_slow`` 50 ms: filters of the inlet pressure for the stop detector,
      σ of 0.1 MPa noise at 2 kHz falls to about 0.01 MPa;
    - ``stop_fraction`` 0.3: a stop is a supply drop below 30 % of its peak during the move;
    - ``stop_min_drop`` 0.02 MPa: below this level of the supply drop (the peak of the drop
      filtered over 0.2 s, past the first 0.5 s) the signature is too weak to trust: about ten
      times the hold level's own error after a 1 s rest at Table 2's noise (2.2 kPa). Nor is
      a level below 5 σ of those 0.2 s means (σ² = the samples' scatter at rest × dt / 0.4 s:
      3.5 kPa at Table 2's noise, so 20 kPa decides there), which noise alone gives their peak
      in a long move (3-4 σ);
    - ``stop_evidence`` 25: and the drop must have gone by the evidence of the samples (the
      log-likelihood ratio of "no drop" against "the drop at that level", summed by Page's
      CUSUM, with the noise's scatter at rest before the move). A drop large against the noise
      gives it at once; DN10's 35 kPa at 5 MPa against 0.1 MPa after 0.12-0.21 s. Against
      noise alone a 35 kPa drop then passed for a stop twice in 2.6 h of moving (a 25 kPa one
      7 times; 32 cylinders' 300 s moves, one run), where the filtered drop alone did about
      once a minute (DN10's 5 MPa retractions: 18 stalls and false stops in 24 moves of 36 s);
    - ``stop_min_time`` 0.3 s: the valve's opening transient and the lines' ringing after it
      (water hammer, ~60 ms period on the presets) are ignored;
    - ``stop_hold`` 50 ms: longer than a half period of that ringing;
    - ``stop_sigma`` 1 mm: how well a stop fixes the position;
    - ``delay_on`` 35 ms, ``delay_off`` 40 ms: from a command to the flow starting and ending,
      the valve's dead time plus half its travel (the presets' 20 + 30/2 and 20 + 40/2 ms);
      ``delay_on_retract``, ``delay_off_retract`` the same for retraction (default: as
      extension). Identify them from data (``calibration.delays``): the hoses and, retracting,
      the check valve's pilot add to the valve's own times; ``delay_slope_*`` [s/Pa] let each
      drift linearly with the supply pressure (the hold level before the move) around
      ``delay_pressure``, as identified from logs at several pressures; ``delay_load_off``,
      ``delay_load_off_retract`` [s/N] let the stop delays change linearly with the load the
      estimator assumes (the observer's estimate, or ``load0``), as identified from logs at
      several loads (where the valve closes to a rest; at a reversal the old side opens to the
      return at once and its flow ends as soon under a load as without, so there they do not
      apply): on the presets a load pushing the rod in stops an extension sooner and
      carries a retraction on (at 10 MPa, 0 -> 15 -> 30 kN: extending 124 -> 98 -> 82 ms,
      retracting 55 -> 86 -> 99 ms: concave, so a line through 0 and 15 kN overstates the change
      at 30 kN by about a quarter). The start delays change by 0-25 ms, not the same way at
      every pressure (a line in the load made the test runs worse): they stay as they are.
      Loads pulling the rod out were not identified;
    - ``run_on_hold`` 40 ms: after a valve-off the estimate integrates the model's flow at full
      rate until the stop delay, while the piston slows from about this long after the command
      on (the valve's 20 ms dead time and the first half of its 40 ms closing on the presets;
      the simulated stop at 31.5 MPa extending: full speed ~40 ms, then close to an exponential
      of 71 ms; self-calibration takes it from the valve it matched, per cylinder from each
      valve's own: ``calibration.valve.run_on_hold``). The output x follows that shape: the
      speed at ``run_on_hold`` decaying over delay_off - run_on_hold (so the same distance as
      that speed to the stop delay), what the
      integration ran beyond it held back and let go at the same pace. Only the output between
      the off command and the next: the end of a move, the state, what the controllers and the
      next move start from, are the integration's (``identify_delays`` fits the delays to it);
    - ``supply_a``, ``supply_b``: the load-independent supply relation (``calibration.supply``).
      With it and ``observe_load`` (off by default; the README has what it does to the
      errors with and without a load) a load observer runs. Where a move is steady
      (``load_min_time`` 0.15 s past its start extending, ``load_min_time_retract`` 0.5 s
      retracting, None: as extending; a move from mid-stroke not before ``load_min_time_mid``
      0.4 s, its chamber's fluid compressing for longer. While the hoses fill the supply
      relation and the model disagree: on DN20 extending by less than 5 % from 0.3 s on (0.2
      s at 25 MPa), retracting by up to 2.6 times until 0.5 s, as the check valve's pilot
      lifts; the times were chosen by the stroke error of held-out runs in open and closed
      loop, docs/estimation-log.md. No command pending; the filtered supply drop above
      ``load_fraction`` 0.6 of its level, so not running into a stop; the level is the peak
      of the drop filtered over 0.2 s, from 0.5 s into the move) each sample gives the load at
      which the cylinder model's flow equals the supply relation's, weighed by
      w = 1 - exp(-(t - t0)/``load_ramp``) from where the evidence starts, t0 (0.15 s: the
      supply line still rings after the opening. Noise-free on DN20, no load, a first 1.5 s
      extension from the stop read +3.8 / +4.8 kN at 27 / 31.5 MPa with every sample weighed
      alike, +1.2 / +1.8 kN with the ramp; 0: no ramp); what was learnt in the last 0.1-0.2 s is
      taken back when the drop stays below that fraction for ``stop_hold`` (not at every
      brief dip of the noise on a small drop) or a stop is detected. A move's
      samples (once their weights sum to 0.2 s) update a Kalman filter of the load, of the error
      of the hold level the drops are measured from (it moves an extension's load and a
      retraction's in opposite directions, so moves of both directions tell them apart) and of
      the supply relation's error in each direction (one for every move of a direction at a
      supply pressure, so a changed load shows against it; docs/estimation.md): the prior (no
      load, spread ``load_sigma`` 15 kN, an assumption: a support's loads within about ±30 kN,
      which also bounds how far behind its piston an estimate may be at a stop, observer or not;
      the hold level's error with its standard error from the samples at rest; the relation's
      error with its own, err² = rel² + abs²/d², rel and abs the fit's error model where it has
      one (``SupplyModel.rel_sigma`` at least 0.3 %, ``drop_sigma`` at least 2 kPa), else
      ``supply_error`` 1 % and ``supply_drop_error`` 8 kPa (the fit's error at small drops);
      then the last move's estimate, the load's variance grown by ``load_step`` 2 kN per move,
      and by as much more as a move's evidence needs where it lies beyond 2 standard
      deviations of its spread about that prior: the load has changed) against the move's
      mean, whose own variance is its scatter over independent samples. The relation's
      error is small at 5 MPa and large at 30 MPa, where a load matters less to the flow. The
      part of the move already integrated is corrected to the new load (first order). Bounded
      by ``load_max`` 300 kN;
    - ``tau_hold`` 0.5 s: the short mean of the supply pressure at rest (0.1 MPa noise falls to
      0.002 MPa, 0.5 % of the smallest supply drop of the DN20 preset), read from
      ``hold_settle`` 0.6 s after the valve closed: the water hammer in the supply line rings
      for that long (±2 MPa at 0.1 s, 0.4 MPa at 0.25 s, 0.07 MPa at 0.4 s on the DN20 preset);
    - ``hold_memory`` 30 s, ``hold_drift`` 4: the hold level is a second mean of the same
      samples over up to ``hold_memory`` (a plain mean until then), across rests, for as long
      as it stays within ``hold_drift`` standard errors of the ``tau_hold`` mean; where it
      leaves them the supply has moved and it starts again from the short mean. On a steady
      supply a 10 s rest reads the level to 0.7 kPa instead of 2.2 (0.1 MPa noise): what the
      load observer needs on DN10, whose drops a 20 kN load moves by 4-6 kPa. At 4 standard
      errors the noise alone restarts it in 2-4 % of 30 s rests (at 3: half of them); a supply
      that moves by less than about 4 × 2.2 kPa is not seen move and biases the level by up to
      that much. ``hold_memory`` = ``tau_hold`` is the single short mean.
    """

    sigma_rel: float = 0.01
    p_max: float = 40e6
    tau_fast: float = 0.02
    tau_slow: float = 0.05
    stop_fraction: float = 0.3
    stop_min_drop: float = 0.02e6
    stop_min_time: float = 0.3
    stop_sigma: float = 1e-3
    stop_hold: float = 0.05
    stop_evidence: float = 25.0
    delay_on: float = 0.035
    delay_off: float = 0.040
    delay_on_retract: float | None = None
    delay_off_retract: float | None = None
    delay_on_retract_stop: float | None = None  # a retraction from the extended stop (None: delay_on_retract)
    # an extension whose rod-less chamber is not drained: from the retracted stop, after an
    # extension, at a reversal or before any move (None: delay_on, which is then after a
    # retraction from mid-stroke only)
    delay_on_undrained: float | None = None
    delay_slope_on: float = 0.0  # s/Pa: each delay's change with the supply pressure ...
    delay_slope_off: float = 0.0
    delay_slope_on_retract: float = 0.0
    delay_slope_off_retract: float = 0.0
    delay_pressure: float = 20e6  # Pa: ... around this hold pressure
    delay_load_off: float = 0.0  # s/N: the stop delays' change with the estimated load
    delay_load_off_retract: float = 0.0
    supply_a: float = 0.0  # the supply relation d = a·Q + b·Q·|Q| (calibration.supply); 0, 0: no observer
    supply_b: float = 0.0
    supply_g_extend: float = 0.0  # 1/Pa: the line's flow per piston flow, 1 + g·p_in (calibration.supply)
    supply_g_retract: float = 0.0
    observe_load: bool = False
    load_step: float = 2e3
    load_max: float = 300e3
    load_fraction: float = 0.6
    load_min_time: float = 0.15
    load_min_time_retract: float | None = 0.5
    load_min_time_mid: float = 0.4  # s: the evidence of a move from mid-stroke starts no earlier (its chamber fills longer)
    load_ramp: float = 0.15  # s: each sample's evidence weighs 1 - exp(-(t - t0)/load_ramp) from its start t0
    run_on_hold: float = 0.04  # s after a valve-off the output's run-on keeps full speed, then slows
    load_sigma: float = 15e3
    supply_error: float = 0.01
    supply_drop_error: float = 8e3
    tau_hold: float = 0.5
    hold_settle: float = 0.6
    hold_memory: float = 30.0
    hold_drift: float = 4.0
    compression_air: float = 0.0  # the fluid's entrained air at atmospheric pressure (share of volume) ...
    compression_modulus: float = 0.0  # Pa: ... and its liquid's bulk modulus; 0: no chamber compression
    compression_share_extend: float = 0.16  # the filling chamber's pressure during a move per hold pressure
    compression_share_retract: float = 0.87
    compression_release: float = 0.5  # the share of the compressed volume that expands into the run-on


#: kernel parameter column -> the EstimatorSettings field it holds (the same for every cylinder);
#: the retraction's delays and observer start default to the extension's and are set apart
SETTING_COLUMNS = {
    EK.SIG_REL: "sigma_rel", EK.P_MAX: "p_max", EK.TAU_F: "tau_fast", EK.TAU_D: "tau_slow",
    EK.STOP_FRAC: "stop_fraction", EK.STOP_MIN_DROP: "stop_min_drop", EK.STOP_MIN_TIME: "stop_min_time",
    EK.STOP_SIGMA: "stop_sigma", EK.STOP_HOLD: "stop_hold", EK.DELAY_ON_E: "delay_on", EK.DELAY_OFF_E: "delay_off",
    EK.SLOPE_ON_E: "delay_slope_on", EK.SLOPE_OFF_E: "delay_slope_off", EK.SLOPE_ON_R: "delay_slope_on_retract",
    EK.SLOPE_OFF_R: "delay_slope_off_retract", EK.DELAY_P_REF: "delay_pressure", EK.SUP_A: "supply_a",
    EK.SUP_B: "supply_b", EK.SUP_G_E: "supply_g_extend", EK.SUP_G_R: "supply_g_retract",
    EK.OBSERVE: "observe_load", EK.LOAD_STEP: "load_step", EK.LOAD_MAX: "load_max",
    EK.LOAD_FRAC: "load_fraction", EK.LOAD_MIN_TIME: "load_min_time", EK.LOAD_SIGMA: "load_sigma",
    EK.SUP_ERR: "supply_error", EK.SUP_DROP_ERR: "supply_drop_error", EK.TAU_HOLD: "tau_hold",
    EK.HOLD_SETTLE: "hold_settle", EK.LOAD_OFF_E: "delay_load_off",
    EK.LOAD_OFF_R: "delay_load_off_retract", EK.HOLD_MEMORY: "hold_memory", EK.HOLD_DRIFT: "hold_drift",
    EK.AIR: "compression_air", EK.MODULUS: "compression_modulus", EK.SHARE_E: "compression_share_extend",
    EK.SHARE_R: "compression_share_retract", EK.RELEASE: "compression_release",
    EK.LOAD_MIN_TIME_MID: "load_min_time_mid", EK.LOAD_RAMP: "load_ramp", EK.RUN_HOLD: "run_on_hold",
    EK.STOP_EVIDENCE: "stop_evidence",
}


def _fill_settings(prm: np.ndarray, st: EstimatorSettings) -> None:
    """Write the settings into the parameter rows ``prm`` (a view: all cylinders', or some)."""
    for column, name in SETTING_COLUMNS.items():
        prm[:, column] = getattr(st, name)
    prm[:, EK.DELAY_ON_R] = st.delay_on if st.delay_on_retract is None else st.delay_on_retract
    prm[:, EK.DELAY_OFF_R] = st.delay_off if st.delay_off_retract is None else st.delay_off_retract
    prm[:, EK.DELAY_ON_RS] = prm[:, EK.DELAY_ON_R] if st.delay_on_retract_stop is None else st.delay_on_retract_stop
    prm[:, EK.DELAY_ON_EU] = st.delay_on if st.delay_on_undrained is None else st.delay_on_undrained
    prm[:, EK.LOAD_MIN_TIME_R] = st.load_min_time if st.load_min_time_retract is None else st.load_min_time_retract


#: the estimate's outputs and their types
OUTPUTS = {"x": np.float64, "sigma": np.float64, "flow": np.float64, "load": np.float64, "flags": np.uint8}


def _rows(out, shape, loop_shape, to_loop):
    """The arrays of ``out`` (a dict of :data:`OUTPUTS`, each of ``shape``) as the loop writes
    them, (N, M) C-ordered through ``to_loop``; anything else is a clear error."""
    if not isinstance(out, dict) or set(out) != set(OUTPUTS):
        raise HydraposError(f"out: expected a dict with the keys {', '.join(OUTPUTS)} (as outputs() makes it)")
    rows = []
    for name, dtype in OUTPUTS.items():
        a = out[name]
        row = to_loop(a) if isinstance(a, np.ndarray) and a.dtype == dtype and a.shape == shape else None
        if row is None or row.shape != loop_shape or not row.flags.c_contiguous or not row.flags.writeable:
            raise HydraposError(f"out[{name!r}]: expected a writable {np.dtype(dtype).name} array of shape {shape} "
                                f"laid out as outputs() makes it")
        if any(np.may_share_memory(row, other) for other in rows):
            raise HydraposError(f"out[{name!r}]: shares its memory with another output")
        rows.append(row)
    return rows


def _time_major(a, m, n, name) -> np.ndarray:
    """Readings (M, N), or (M,) for one cylinder, as a C-ordered 2-D float array (M, N): not
    copied when it is one already (the loop is compiled for that layout, and for its own)."""
    a = np.ascontiguousarray(a, dtype=float)
    if not (a.shape == (m, n) or (n == 1 and a.shape == (m,))):
        raise HydraposError(f"{name}: expected shape ({m}, {n}) (samples, cylinders){' or (M,)' if n == 1 else ''}, "
                            f"got {a.shape}")
    return a.reshape(m, n)


class StrokeEstimator:
    """Streaming stroke estimator for N cylinders (arrays of shape (N,)).

    Parameters
    ----------
    extend, retract : FlowModel or sequence of FlowModel
        Each cylinder's calibrated models (one for all, or one per cylinder).
    stroke : float or array
        Stroke [m].
    n : int
        Number of cylinders (when single models are given).
    x0, sigma0 : float or array
        Initial position [m] and its uncertainty [m].
    load0 : float or array
        The load [N] (+ pushes the rod in) assumed from the start: without the load observer
        the load throughout, with it the mean of its prior.
    settings : EstimatorSettings
    """

    def __init__(self, extend, retract, stroke, *, n: int = 1, x0=0.0, sigma0=0.0, load0=0.0,
                 settings: EstimatorSettings | None = None):
        ext = [extend] * n if isinstance(extend, FlowModel) else list(extend)
        ret = [retract] * n if isinstance(retract, FlowModel) else list(retract)
        if len(ext) != len(ret):
            raise HydraposError("as many extend as retract models are needed")
        self.n = len(ext)
        self.settings = st = settings or EstimatorSettings()
        stroke = np.broadcast_to(stroke, (self.n,)).astype(float)
        self.prm = np.zeros((self.n, EK.N_PARAM))
        for j, (e, r) in enumerate(zip(ext, ret)):
            if e.direction != "extend" or r.direction != "retract":
                raise HydraposError("models must be given as (extend, retract)")
            self.prm[j, [EK.K_E, EK.F_E, EK.N_E, EK.AIN_E, EK.AOUT_E]] = e.k, e.force, e.exponent, e.area_in, e.area_out
            self.prm[j, [EK.K_R, EK.F_R, EK.N_R, EK.AIN_R, EK.AOUT_R]] = r.k, r.force, r.exponent, r.area_in, r.area_out
        self.prm[:, EK.STROKE] = stroke
        _fill_settings(self.prm, st)
        self.state = np.zeros((self.n, EK.N_STATE))
        self.place(x0)
        self.state[:, EK.SIG] = np.broadcast_to(sigma0, (self.n,))
        self.state[:, EK.LOAD] = self.state[:, EK.LOAD_PRIOR] = np.broadcast_to(load0, (self.n,))
        # no command has changed yet: a valve that closed before the first sample is no reason to
        # wait for the supply to settle (else the hold level's first hold_settle of samples were
        # left out wherever the clock starts at 0)
        self.state[:, EK.T_CHANGE] = -np.inf
        self.samples_seen = 0

    def place(self, x0) -> None:
        """Say where the pistons are [m] (N,): the estimate, with no uncertainty; a piston at 0
        or at the stroke rests at its stop (its next move starts as a move from the stop does)."""
        x0 = np.broadcast_to(np.asarray(x0, dtype=float), (self.n,))
        self.state[:, EK.X] = x0
        self.state[:, EK.SIG] = 0.0
        self.state[:, EK.AT_STOP] = (x0 <= 0.0) | (x0 >= self.prm[:, EK.STROKE])

    def knows_the_rest(self, dt) -> np.ndarray:
        """Per cylinder, whether it has seen ``MIN_EVIDENCE`` (0.2 s) of samples at rest, ``dt`` [s]
        apart: the noise at rest that every judgement of a stop or a stall weighs the supply drop's
        evidence by. Without it a stop is taken only within 4 sigma or 5 % of the stroke of the
        estimate, and a stall is flagged now and then but not held (docs/estimation.md, "A stop or
        a stall")."""
        return EK.knows_rest.py_func(self.state[:, EK.N_FAST], dt)

    def end_if_off(self, which, p_in, p_out, dt: float, seconds: float) -> np.ndarray:
        """Where the estimate of each cylinder ``which`` ((N,) booleans) would end [m] if its
        valve were commanded off at the next sample and its pressures stayed ``p_in``, ``p_out``
        ((N,) [Pa]) for ``seconds``, samples ``dt`` apart: the loop run on a copy of their state,
        so the pending flow of a command not yet effective, its chamber's fill and the run-on
        come as the estimator itself would take them. The estimator's own state is left as it
        is. (A controller asks it before the flow has started: :class:`PressureBased`.)"""
        sel = np.flatnonzero(np.broadcast_to(np.asarray(which, dtype=bool), (self.n,)))
        out = np.full(self.n, np.nan)
        if not sel.size:
            return out
        m = max(int(np.ceil(seconds / dt)), 1)
        t0 = self.state[sel[0], EK.T_LAST] if self.state[sel[0], EK.HAVE_T] > 0.0 else 0.0
        time = t0 + dt * np.arange(1, m + 1)
        state = self.state[sel]  # (a copy: the estimator's own is left as it is)
        shape = (len(sel), m)
        readings = [np.zeros(shape), np.repeat(np.asarray(p_in, dtype=float)[sel, None], m, axis=1),
                    np.repeat(np.asarray(p_out, dtype=float)[sel, None], m, axis=1)]
        rows = [np.empty(shape, dtype) for dtype in OUTPUTS.values()]
        EK.run(time, *readings, self.prm[sel], state, *rows)
        out[sel] = state[:, EK.X]
        return out

    def set_k(self, extend, retract) -> None:
        """Give the cylinders new flow coefficients k [m³/s per N^n], (N,) or one for all, per
        direction: learnt ones (:class:`hydrapos.calibration.learning.StrokeLearner`), from the
        next sample on. F, the exponents and the rest stay."""
        for column, name, k in ((EK.K_E, "extend", extend), (EK.K_R, "retract", retract)):
            k = np.broadcast_to(np.asarray(k, dtype=float), (self.n,))
            if not (np.isfinite(k) & (k > 0.0)).all():
                raise HydraposError(f"set_k: every {name} k must be positive and finite")
            self.prm[:, column] = k

    @classmethod
    def from_calibration(cls, calibration: Calibration, stroke: float, pipe: str | None = None,
                         cylinders: Sequence[str | None] | None = None, **kw):
        """An estimator with a calibration's models; its leave-one-out error as ``sigma_rel`` and
        its identified valve delays, where it has them. ``cylinders``: the names of a face's
        cylinders, one estimator column each, each with its own k and valve delays where the
        calibration has them (:attr:`Calibration.cylinders`, :attr:`Calibration.cylinder_valves`),
        else the pipe layout's. The estimator's ``settings`` stay the face's."""
        from dataclasses import replace

        face = calibration.model(pipe, "extend"), calibration.model(pipe, "retract")
        if cylinders is None:
            ext, ret = face
        else:
            if kw.pop("n", len(cylinders)) != len(cylinders):
                raise HydraposError("n and cylinders disagree: give one of them")
            ext = [calibration.model(pipe, "extend", c) for c in cylinders]
            ret = [calibration.model(pipe, "retract", c) for c in cylinders]
        settings = kw.pop("settings", None) or EstimatorSettings()
        sigma = max(m.loo_rms_error_pct for m in face) / 100.0
        if np.isfinite(sigma):
            settings = replace(settings, sigma_rel=max(sigma, 1e-3))
        if calibration.delays:
            settings = replace(settings, **calibration.delays)
        if calibration.supply is not None:
            sup = calibration.supply
            err, drop_err = settings.supply_error, settings.supply_drop_error
            if np.isfinite(sup.rel_sigma) and np.isfinite(sup.drop_sigma):  # the fit's own error model
                err, drop_err = sup.rel_sigma, max(sup.drop_sigma, 2e3)
            elif np.isfinite(sup.rms_error_pct):
                err = sup.rms_error_pct / 100.0
            settings = replace(settings, supply_a=sup.a, supply_b=sup.b, supply_error=max(err, 0.003),
                               supply_drop_error=drop_err, supply_g_extend=sup.g_extend, supply_g_retract=sup.g_retract)
        est = cls(ext, ret, stroke, settings=settings, **kw)
        for j, c in enumerate(cylinders or ()):  # a cylinder's own valve: its delays in its row
            if c in calibration.cylinder_valves:
                _fill_settings(est.prm[j:j + 1], replace(settings, **calibration.valve_delays(c)))
        return est

    def update(self, time, valve_cmd, p_in, p_out, out=None) -> dict[str, np.ndarray]:
        """Estimate over a chunk of samples (SI). ``time`` (M,); the others (M,) or (M, N): one
        row per sample with every cylinder's reading, as a stream comes.

        Returns ``x`` [m] (after a valve-off its run-on slows as a piston does: ``run_on_hold``),
        ``sigma`` [m], ``flow`` [m³/s], ``load`` [N] (the observer's estimate, + pushes the rod in)
        and ``flags`` (bits of :data:`FLAGS`), each shaped like ``p_in``: new arrays, or written
        into ``out``, the arrays :meth:`outputs` makes for M samples (a stream, or a log taken
        block by block, reuses them: no fresh memory for the system to map and clear per chunk).
        Non-increasing time is an error naming the sample.
        """
        time = np.ascontiguousarray(time, dtype=float)
        m, n = len(time), self.n
        readings = [_time_major(valve_cmd, m, n, "valve_cmd"), _time_major(p_in, m, n, "p_in"),
                    _time_major(p_out, m, n, "p_out")]
        one = np.ndim(p_in) == 1
        if out is None:
            out, rows = self._fresh(m, one)
        else:
            rows = _rows(out, (m,) if one else (m, n), (n, m), (lambda a: a[None, :]) if one else (lambda a: a.T))
        if m > EK.TIME_CHUNK:
            self._check_time(time)  # whole, before the first stretch changes the state
        for k in range(0, m, EK.TIME_CHUNK):
            # the loop reads each stretch of the time-major readings in place, through its transpose;
            # where its columns' samples lie far apart and it fits in the cache, read in memory order first
            stretch = [a[k:k + EK.TIME_CHUNK] for a in readings]
            if len(stretch[0]) > 1 and stretch[0].strides[0] >= EK.PRE_READ_ROW and 3 * stretch[0].nbytes <= EK.PRE_READ_BYTES:
                EK.pre_read(*stretch)
            self._run(time[k:k + EK.TIME_CHUNK], *(a.T for a in stretch), rows, k)
        return out

    def update_by_cylinder(self, time, valve_cmd, p_in, p_out, out=None) -> dict[str, np.ndarray]:
        """As :meth:`update`, for arrays (N, M): one row per cylinder, as a face's log grouped by
        cylinder comes. The kernel's own layout, so nothing is rearranged: the fast way through
        whole logs. Returns (N, M) arrays (or writes them into ``out``: C-ordered, float64, the
        flags uint8)."""
        time = np.ascontiguousarray(time, dtype=float)
        arrays = [np.ascontiguousarray(a, dtype=float) for a in (valve_cmd, p_in, p_out)]
        for name, a in zip(("valve_cmd", "p_in", "p_out"), arrays):
            if a.shape != (self.n, len(time)):
                raise HydraposError(f"{name}: expected shape ({self.n}, {len(time)}) (cylinders, samples), got "
                                    f"{a.shape}")
        if out is None:
            out = {name: np.empty(arrays[0].shape, dtype) for name, dtype in OUTPUTS.items()}
        self._run(time, *arrays, _rows(out, arrays[0].shape, arrays[0].shape, lambda a: a))
        return out

    def outputs(self, m: int, single: bool = False) -> dict[str, np.ndarray]:
        """Empty arrays for :meth:`update`'s results over ``m`` samples, to pass as its ``out``:
        (M, N), or (M,) with ``single`` (one cylinder's readings given as (M,)); each is the
        transpose of a C-ordered (N, M) array, the loop's layout."""
        if single and self.n != 1:
            raise HydraposError(f"(M,) outputs are for one cylinder; this estimator has {self.n}")
        return self._fresh(m, single)[0]

    def _fresh(self, m: int, single: bool) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        """New outputs for ``m`` samples as :meth:`outputs` gives them, and the loop's (N, M) rows
        behind them (no check to make: they are laid out as the loop writes)."""
        rows = [np.empty((self.n, m), dtype) for dtype in OUTPUTS.values()]
        return dict(zip(OUTPUTS, (r[0] if single else r.T for r in rows))), rows

    def _time_error(self, time, bad):
        prev = time[bad - 1] if bad > 0 else self.state[0, EK.T_LAST]
        return HydraposError(f"sample {self.samples_seen + bad} (counting from 0): time {time[bad]:g} s does not "
                             f"follow {prev:g} s; time must strictly increase")

    def _check_time(self, time):
        steps = np.diff(time, prepend=self.state[0, EK.T_LAST] if self.state[0, EK.HAVE_T] > 0.0 else -np.inf)
        bad = np.flatnonzero(~(steps > 0.0))  # a NaN time fails too
        if len(bad):
            raise self._time_error(time, bad[0])

    def _run(self, time, cmd, pin, pout, rows, at=0):
        """The loop over one stretch of samples (N, c), into the (N, M) arrays ``rows`` (in the
        order of :data:`OUTPUTS`) from column ``at``."""
        bad = EK.run(time, cmd, pin, pout, self.prm, self.state, *rows, at)
        if bad >= 0:
            raise self._time_error(time, bad)
        self.samples_seen += len(time)

    @property
    def x(self) -> np.ndarray:
        return self.state[:, EK.X].copy()

    @property
    def sigma(self) -> np.ndarray:
        return self.state[:, EK.SIG].copy()
