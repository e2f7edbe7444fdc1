"""Self-calibration of the flow coefficients and the valve's stop delays from the stops, with
no displacement sensor.

A stop is a known position. Between two stops the estimator integrates each move's flow
from its command + ``delay_on`` to its command's end + ``delay_off`` (Eq. 18); the move that
reaches the next stop flows until the piston arrives there. So every stretch of a log from
one detected stop to the next is an equation, a *closure*:

    Σ_moves ± (k_d / A_d) · ∫ f_d(p_in, p_out) dt = x_stop_end − x_stop_start,

f_d = max(A_in·p_in − A_out·p_out − F_d, 0)^½ (Eqs. 15, 27). A full stroke is a closure of
one move (it fixes k and, at several pressures, F); a partial move followed by a move to the
stop adds the stop delay (to first order a partial move ends off by its flow × the error in
δ_off − δ_on).

Where the last move ends is not seen directly: the estimator detects the stop when the supply
drop has vanished for its ``stop_hold``, a lag ``L`` after the piston arrived. ``L`` is
measured on each final move from the inlet pressure at the valve: the arrival stops the flow,
and one wave travel later (half the round trip the opening's dip and returning peak show) the
pressure leaves the level it held during the move. The closures alone cannot tell ``L`` from
δ_on (only their sum enters a full stroke: a valley of equal residuals); with ``L`` measured
they fix δ_on too. Where ``L`` cannot be measured it is fitted and δ_on stays as given.

Least squares on the closures' residuals [m], all unknowns at once: k, F, δ_on and δ_off per
direction (δ_off only where a direction has partial moves to tell it; otherwise it keeps its
lead over δ_on). Assumed: the flow model's form (orifice, n = ½), constant delays (no drift
with the supply pressure), the load during the logs is the one F absorbs.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from hydrapos.calibration.model import Calibration, CalibrationError, CylinderK, FlowModel
from hydrapos.calibration.strokes import _hold_level, _moves, hold_levels, settled
from hydrapos.calibration.supply import fit_supply_points
from hydrapos.estimation.estimator import FLAGS, EstimatorSettings, StrokeEstimator
from hydrapos.io.tables import Log
from hydrapos.sim.sensors import moving_average

DIRECTIONS = ("extend", "retract")
DELAY_BOUNDS = (0.0, 0.4)  # s: a stop delay
LAG_BOUNDS = (-0.05, 0.4)  # s: from arrival to the detected stop
RISE = (3.0, 6.0)  # σ: the two crossings of the rise after an arrival that are extrapolated to its onset
FAST = 0.005  # s: running mean of p_in for the wave and arrival signatures
STEADY = (0.6, 0.3)  # s before a detected stop: where the drop's level before the arrival is read
SUPPLY_FROM, SUPPLY_MIN = 0.5, 0.3  # s: a move's steady part for the supply relation starts, and lasts at least


@dataclass(frozen=True)
class Move:
    """One move of a closure: its direction (+1/−1), command start and end [s]; ``final``
    moves end at the detected stop (``end`` is the detection's time)."""

    log: int
    direction: int
    start: float
    end: float
    final: bool
    lag: float = float("nan")  # final moves: the detection's lag behind the arrival, as measured [s]


@dataclass(frozen=True)
class Closure:
    """The moves from one detected stop to the next, and how far the piston went [m]."""

    moves: tuple[Move, ...]
    travel: float

    @property
    def partial(self) -> bool:
        return len(self.moves) > 1


@dataclass(frozen=True)
class ClosureFit:
    """What the closures gave: per direction the flow model, δ_on, δ_off and the detector's lag
    L [s]; the closures' RMS residual [m] before and after the fit, and the largest after."""

    closures: list[Closure]
    models: dict[str, FlowModel]  # per direction, with the standard errors of k and F
    delay_on: dict[str, float]
    delay_off: dict[str, float]
    lag: dict[str, float]  # the detection's lag behind the arrival, median of the measured ones per direction
    lag_fitted: float  # where some could not be measured, the one lag fitted for them (else NaN)
    rms_before: float
    rms_after: float
    worst_after: float


def _wave_time(t, fast, runs, rate) -> float:
    """The pressure wave's travel time along the hose [s]: when a valve opens the inlet
    pressure dips, the wave runs to the closed cylinder and back, and returns as a peak; half
    the dip-to-peak time (within 0.2 s of the command), the median over the moves that start
    from rest. NaN without one."""
    halves = []
    for a, _ in runs:
        seg = fast[a:a + int(0.2 * rate)]
        if a == 0 or len(seg) < 20:
            continue
        dip = int(np.argmin(seg[: len(seg) // 2 + 1]))
        peak = dip + int(np.argmax(seg[dip:]))
        if peak > dip:
            halves.append(0.5 * (t[a + peak] - t[a + dip]))
    return float(np.median(halves)) if halves else np.nan


def _detection_lag(t, fast, det, wave) -> float:
    """How long after the piston arrived the estimator detected the stop at sample ``det``:
    the inlet pressure leaves its level one wave travel after the arrival. Where its 5 ms mean
    last rose through 3 σ and 6 σ above the level it held 0.6-0.3 s before the detection, the
    rise is extrapolated back to the level (a threshold alone would see it ~10 ms late). NaN
    where the level cannot be read or the pressure never rose (then the fit finds the lag)."""
    steady = (t > t[det] - STEADY[0]) & (t < t[det] - STEADY[1])
    if steady.sum() < 20 or not np.isfinite(wave):
        return np.nan
    level, sigma = np.median(fast[steady]), np.std(fast[steady])

    def last_below(n_sigma):  # the last sample before det under level + n σ
        k = det - 1
        while k > 0 and fast[k] > level + n_sigma * sigma:
            k -= 1
        return k

    low, high = last_below(RISE[0]), last_below(RISE[1])
    if det - low < 2 or t[low] < t[det] - STEADY[1]:
        return np.nan
    onset = t[low] - (t[high] - t[low])
    return float(t[det] - onset + wave)


def find_closures(logs: list[Log], calibration: Calibration, stroke: float, pipe: str | None) -> list[Closure]:
    """The closures of the logs: the estimator (with ``calibration``) finds the stops; the
    moves between two of them, in order, make one closure."""
    out = []
    for n, log in enumerate(logs):
        est = StrokeEstimator.from_calibration(calibration, stroke, pipe=pipe)
        o = est.update(log.time, log.valve_cmd, log.channels["p_in"], log.channels["p_out"])
        detected = np.flatnonzero(o["flags"] & FLAGS["stop_detected"])
        runs = _moves(log.valve_cmd)
        t = log.time
        fast = moving_average(_filled(log.channels["p_in"]), max(1, int(FAST * log.sample_rate)))
        wave = _wave_time(t, fast, runs, log.sample_rate)
        for prev, det in zip(detected[:-1], detected[1:]):
            moves = []
            at_stop = int(log.valve_cmd[prev])  # the direction of the stop the closure starts at
            for a, b in runs:
                if a <= prev or a > det:
                    continue  # before the stop the closure starts from (or the run that reached it)
                if not moves and log.valve_cmd[a] == at_stop:
                    continue  # pushing into the stop it rests at: nothing flows (the estimator clamps)
                final = a <= det < b
                lag = _detection_lag(t, fast, det, wave) if final else np.nan
                moves.append(Move(n, int(log.valve_cmd[a]), float(t[a]), float(t[det] if final else t[b]), final, lag))
            if not moves or not moves[-1].final:
                continue
            x_start = stroke if log.valve_cmd[prev] > 0 else 0.0
            x_end = stroke if log.valve_cmd[det] > 0 else 0.0
            out.append(Closure(tuple(moves), x_end - x_start))
    return out


def fit_closures(logs: list[Log], calibration: Calibration, stroke: float,
                 pipe: str | None = None, keep_delays: bool = False,
                 fit_force: bool = True) -> tuple[Calibration, ClosureFit]:
    """The calibration with k, F, delay_on (and delay_off where there are partial moves) per
    direction refitted on the closures of ``logs``; no displacement sensor needed. Starts from
    ``calibration`` (the full strokes' fit of :func:`strokes.self_calibrate`), whose stop
    detection finds the closures. ``keep_delays``: the calibration's delays (with their drift
    with pressure and load) are kept and only k and F fitted — delays identified on a cylinder
    with a displacement sensor and the same valve and hoses, which the closures alone cannot
    pin down (delay_on, module docstring). Without ``fit_force`` F stays as given too (k alone:
    one cylinder of a face, whose two pressures' closures are too few for its own F)."""
    closures = find_closures(logs, calibration, stroke, pipe)
    if not closures:
        raise CalibrationError("no stretch from one detected stop to the next in the logs: closures need "
                               "two stops with the moves between them")
    used = {_direction(m) for c in closures for m in c.moves}
    if used != set(DIRECTIONS):
        raise CalibrationError(f"closures found only for {', '.join(sorted(used))}: both directions need one")
    with_partial = {_direction(m) for c in closures if c.partial for m in c.moves if not m.final}
    models = {d: calibration.model(pipe, d) for d in DIRECTIONS}
    base = EstimatorSettings()
    delays = calibration.delays
    on0 = {"extend": delays.get("delay_on", base.delay_on)}
    on0["retract"] = delays.get("delay_on_retract", on0["extend"])
    off0 = {"extend": delays.get("delay_off", base.delay_off)}
    off0["retract"] = delays.get("delay_off_retract", off0["extend"])

    # per log and direction the drive without F and the time steps; f follows per trial F
    drives = []
    for log in logs:
        p_in, p_out = _filled(log.channels["p_in"]), _filled(log.channels["p_out"])
        dt = np.diff(log.time, prepend=log.time[0])  # the estimator's rectangle rule: q_i * (t_i - t_(i-1))
        drives.append({d: (models[d].area_in * p_in - models[d].area_out * p_out, dt) for d in DIRECTIONS})

    # a move's start delay by where it starts from, as the estimator's (kernel.run): an extension's
    # delay_on_undrained and a retraction's from the extended stop, as leads over delay_on. The
    # leads stay as given: the closures cannot tell a lead from its level (partial moves fix each
    # group's delay_off - delay_on, the full strokes each group's start, and the level of the
    # mid-stroke groups is left free: fitted, the retraction's lead came out 62 ms on the estimation
    # benchmark's field logs and 109 ms on test_closure's, where a sensor finds 48)
    groups = _start_groups(closures)
    leads = {"undrained": delays.get("delay_on_undrained", on0["extend"]) - on0["extend"],
             "stop": delays.get("delay_on_retract_stop", on0["retract"]) - on0["retract"]}

    # theta: log k-ratio, F [kN], delay_on, delay_off (per direction), one lag
    names = ["k", "F", "on", "off"]
    theta0 = np.array([0.0, 0.0, models["extend"].force / 1e3, models["retract"].force / 1e3,
                       on0["extend"], on0["retract"], off0["extend"], off0["retract"], 0.1])
    lower = np.array([-0.5, -0.5, -200.0, -200.0, *DELAY_BOUNDS[:1] * 4, LAG_BOUNDS[0]])
    upper = np.array([0.5, 0.5, 200.0, 200.0, *DELAY_BOUNDS[1:] * 4, LAG_BOUNDS[1]])
    # delay_on is fitted if every detection's lag was measured; else the lag is fitted and
    # delay_on stays as given (the closures fix only their sum: a valley along delay_on + L)
    unmeasured = any(m.final and not np.isfinite(m.lag) for c in closures for m in c.moves)
    partial = ["extend" in with_partial, "retract" in with_partial]
    free = np.array([True] * 2 + [fit_force] * 2 + [not unmeasured and not keep_delays] * 2
                    + [f and not keep_delays for f in partial] + [unmeasured])
    shifts = {m: (0.0, 0.0) for c in closures for m in c.moves}
    holds = {m: _hold_level(logs[m.log], int(np.searchsorted(logs[m.log].time, m.start))) for m in shifts}
    if keep_delays:  # they drift with the hold pressure before each move, as the estimator's do
        for m in shifts:
            suffix, hold = "" if m.direction > 0 else "_retract", holds[m]
            dp = hold - delays.get("delay_pressure", base.delay_pressure) if np.isfinite(hold) else 0.0
            shifts[m] = (delays.get(f"delay_slope_on{suffix}", 0.0) * dp, delays.get(f"delay_slope_off{suffix}", 0.0) * dp)
    for m, g in groups.items():
        shifts[m] = (shifts[m][0] + leads.get(g, 0.0), shifts[m][1])
    theta0 = np.clip(theta0, lower, upper)
    # the filling chamber's compression, as the estimator has it: a move from mid-stroke first fills
    # it, one that ends short of a stop runs on by its release share (kernel._compression)
    chamber = _chamber(delays)

    def unpack(theta):
        got = {name: {d: float(theta[2 * i + j]) for j, d in enumerate(DIRECTIONS)} for i, name in enumerate(names)}
        got["k"] = {d: float(np.exp(v)) * models[d].k for d, v in got["k"].items()}
        got["F"] = {d: v * 1e3 for d, v in got["F"].items()}
        for d in DIRECTIONS:  # without a partial move the stop delay keeps its lead over delay_on
            if d not in with_partial:
                got["off"][d] = got["on"][d] + off0[d] - on0[d]
        return got, float(theta[8])

    def residuals(free_theta):
        theta = theta0.copy()
        theta[free] = free_theta
        p, lag = unpack(theta)
        cums = [{d: np.cumsum(np.sqrt(np.maximum(drive - p["F"][d], 0.0)) * dt) for d, (drive, dt) in dd.items()}
                for dd in drives]
        r = []
        for c in closures:
            travel = 0.0
            x0 = 0.0 if c.moves[0].direction > 0 else stroke  # a closure starts at a stop
            for m in c.moves:
                d = _direction(m)
                t, cum = logs[m.log].time, cums[m.log][d]
                a = m.start + p["on"][d] + shifts[m][0]
                b = m.end - (m.lag if np.isfinite(m.lag) else lag) if m.final else m.end + p["off"][d] + shifts[m][1]
                step = p["k"][d] * (np.interp(b, t, cum) - np.interp(a, t, cum)) / models[d].area_in if b > a else 0.0
                if chamber is not None:
                    step = max(step - _fill(chamber, m.direction, x0 + travel, stroke, holds[m]), 0.0)
                    if not m.final:
                        step += chamber[-1] * _fill(chamber, m.direction, x0 + travel + m.direction * step, stroke,
                                                    holds[m])
                travel += m.direction * step
            r.append(travel - c.travel)
        return np.array(r)

    before = residuals(theta0[free])
    fit = least_squares(residuals, theta0[free], bounds=(lower[free], upper[free]), x_scale="jac", diff_step=1e-4)
    if not _rms(fit.fun) < _rms(before):
        raise CalibrationError(f"the closures' fit did not lower their residual ({_rms(before) * 1e3:.2f} mm RMS)")
    theta = theta0.copy()
    theta[free] = fit.x
    p, lag = unpack(theta)
    sigma = _standard_errors(fit, free)
    new_models = dict(calibration.models)
    for j, (d, m) in enumerate(models.items()):
        n = sum(1 for c in closures for mv in c.moves if _direction(mv) == d)
        new_models[(m.pipe, d)] = replace(m, form="orifice", exponent=0.5, k=p["k"][d], force=p["F"][d],
                                          k_sigma=p["k"][d] * sigma[j], force_sigma=1e3 * sigma[2 + j], n_points=n)
    new_delays = dict(delays) if keep_delays else {
        **{k: v for k, v in delays.items() if k.startswith("compression_")},
        "delay_on": p["on"]["extend"], "delay_off": p["off"]["extend"],
        "delay_on_retract": p["on"]["retract"], "delay_off_retract": p["off"]["retract"]}
    if not keep_delays:  # the start delays of their own keep their leads
        new_delays.update({f"delay_on{s}": p["on"][d] + leads[g] for s, d, g in
                           (("_undrained", "extend", "undrained"), ("_retract_stop", "retract", "stop"))
                           if f"delay_on{s}" in delays})
    source = ((calibration.source + "; " if calibration.source else "") + f"closures between stops ({len(closures)})"
              + (", delays kept" if keep_delays else ""))
    cal = replace(calibration, models=new_models, delays=new_delays, source=source)
    cal = replace(cal, supply=_supply(logs, closures, cal, pipe, lag) or calibration.supply)
    measured = {d: float(np.median(lags)) if (lags := [m.lag for c in closures for m in c.moves
                                                       if m.final and _direction(m) == d and np.isfinite(m.lag)])
                else np.nan for d in DIRECTIONS}
    fitted = {d: new_models[(m.pipe, d)] for d, m in models.items()}
    return cal, ClosureFit(closures, fitted, p["on"], p["off"], measured, lag if unmeasured else np.nan,
                           _rms(before), _rms(fit.fun), float(np.max(np.abs(fit.fun))))


def cylinder_closure_factors(logs: list[Log], calibration: Calibration, stroke: float,
                             pipe: str) -> dict[tuple[str, str, str], CylinderK]:
    """Each cylinder's factor (:attr:`Calibration.cylinders`, from its full strokes) refitted on
    the closures of its own logs (a face's: ``cylinder`` set), k alone per direction, with what
    its estimator integrates with: its k, its valve's delays (:meth:`Calibration.of_cylinder`), the
    face's F. The full strokes' factors come from each stroke's own window, which runs long by
    more for a slower valve (its drop rises later), so a slow valve's factor came out low against
    what its estimate integrates (seed 2026's face: the × 2.57 valve 1.2 % extending); its
    closures, from the detected stop to the next, are the estimator's own sums. A cylinder whose
    logs close no stretch of both directions keeps its strokes' factor. A refitted factor's
    standard error is the closures' (the strokes' where they cannot judge it)."""
    out = dict(calibration.cylinders)
    for c in dict.fromkeys(lg.cylinder for lg in logs):
        own = calibration.of_cylinder(c)
        try:
            fitted = fit_closures([lg for lg in logs if lg.cylinder == c], own, stroke, pipe, keep_delays=True,
                                  fit_force=False)[0]
        except CalibrationError:
            continue
        for d in DIRECTIONS:
            was = out.get((c, pipe, d))
            if was is None:
                continue
            before, after = own.model(pipe, d), fitted.model(pipe, d)
            ratio = after.k / before.k
            face_k = calibration.model(pipe, d).k
            sigma = after.k_sigma / face_k if np.isfinite(after.k_sigma) and after.k_sigma > 0 else was.sigma * ratio
            out[(c, pipe, d)] = replace(was, factor=was.factor * ratio, sigma=float(sigma))
    return out


def _start_groups(closures: list[Closure]) -> dict[Move, str]:
    """Each move's start as the estimator's delays tell them apart (``kernel.run``): an extension
    "drained" after a retraction from mid-stroke (not at a reversal, which keeps both chambers
    pressurised), else "undrained"; a retraction from the extended stop (a closure's first
    move) "stop", else "mid"."""
    out = {}
    for c in closures:
        prev = None
        for m in c.moves:
            if m.direction > 0:
                out[m] = ("drained" if prev is not None and prev.direction < 0 and prev.end < m.start
                          else "undrained")
            else:
                out[m] = "stop" if prev is None else "mid"
            prev = m
    return out


def _standard_errors(fit, free) -> np.ndarray:
    """Each parameter's standard error from the fit's Jacobian (the residuals' variance over
    the degrees of freedom); 0 for the fixed ones, NaN when there are no degrees left."""
    out = np.zeros(len(free))
    dof = len(fit.fun) - int(free.sum())
    if dof <= 0:
        out[free] = np.nan
        return out
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * float(fit.fun @ fit.fun) / dof
    except np.linalg.LinAlgError:
        out[free] = np.nan
        return out
    out[free] = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return out


def _supply(logs, closures, calibration, pipe, lag_fitted):
    """The supply relation refitted against the closures' own flow model: per move from rest,
    its steady part (0.5 s after the command to 0.2 s before it ends, or before the arrival)
    gives the drop below the hold level and the model's mean flow there (the load observer
    compares exactly these two). None with fewer than two such moves."""
    drops, flows, p_ins, dirs = [], [], [], []
    holds = {}
    for c in closures:
        for m in c.moves:
            log = logs[m.log]
            if m.log not in holds:
                holds[m.log] = hold_levels(log)
            t = log.time
            a = int(np.searchsorted(t, m.start))
            end = m.end - (m.lag if np.isfinite(m.lag) else lag_fitted) if m.final else m.end
            steady = (t >= m.start + SUPPLY_FROM) & (t <= end - 0.2)
            hold = holds[m.log].get(a, np.nan) if settled(log, a) else np.nan  # after a stop the supply takes > 0.5 s
            if steady.sum() < int(SUPPLY_MIN * log.sample_rate) or not np.isfinite(hold):
                continue
            model = calibration.model(pipe, _direction(m))
            p_in, p_out = log.channels["p_in"][steady], log.channels["p_out"][steady]
            drops.append(hold - float(np.nanmean(p_in)))
            flows.append(float(np.nanmean(model.flow(p_in, p_out))))
            p_ins.append(float(np.nanmean(p_in)))
            dirs.append(m.direction)
    prior = calibration.supply  # its line factors (from the circuit, strokes.self_calibrate)
    g = (prior.g_extend, prior.g_retract) if prior is not None else (0.0, 0.0)
    try:
        return fit_supply_points(drops, flows, p_in=p_ins, direction=dirs, g=g)
    except CalibrationError:
        return None


def describe_closures(fit: ClosureFit, pipe: str) -> str:
    """What the closures gave, for the terminal."""
    n_partial = sum(c.partial for c in fit.closures)
    lines = [f"refit on {len(fit.closures)} closures between stops ({n_partial} with partial moves): residual "
             f"RMS {fit.rms_before * 1e3:.2f} -> {fit.rms_after * 1e3:.2f} mm, worst {fit.worst_after * 1e3:.2f} mm"]
    for d in DIRECTIONS:
        lag = fit.lag[d] if np.isfinite(fit.lag[d]) else fit.lag_fitted
        m = fit.models[d]
        lines.append(f"{pipe} {d:8s} from closures: k = {m.k:.4g} +/- {m.k_sigma:.2g} m3/s/sqrt(N), "
                     f"F = {m.force / 1e3:.2f} +/- {m.force_sigma / 1e3:.2f} kN, delay on {fit.delay_on[d] * 1e3:.0f} "
                     f"ms, off {fit.delay_off[d] * 1e3:.0f} ms; stops detected {lag * 1e3:.0f} ms after the arrival")
    return "\n".join(lines)


def _chamber(delays: dict[str, float]) -> tuple[float, ...] | None:
    """The compression settings of a calibration's delays (air, modulus, shares, release), or
    None where it has none."""
    if delays.get("compression_modulus", 0.0) <= 0.0:
        return None
    base = EstimatorSettings()
    return tuple(float(delays.get(f"compression_{k}", getattr(base, f"compression_{k}")))
                 for k in ("air", "modulus", "share_extend", "share_retract", "release"))


def _fill(chamber: tuple[float, ...], direction: int, x: float, stroke: float, p_hold: float) -> float:
    """How far [m] a move in ``direction`` from ``x`` starts short for its chamber's compression
    (no load; ``kernel._compression``)."""
    from hydrapos.estimation.kernel import _compression

    air, modulus, share_e, share_r, _ = chamber
    x = min(max(x, 0.0), stroke)
    return float(_compression(float(direction), x, stroke, p_hold if np.isfinite(p_hold) else 0.0, 0.0, air, modulus,
                              share_e, share_r, 1.0))


def _direction(m: Move) -> str:
    return DIRECTIONS[0] if m.direction > 0 else DIRECTIONS[1]


def _rms(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(r))))


def _filled(p: np.ndarray) -> np.ndarray:
    """Non-finite samples replaced by the last finite one before them (as the estimator holds
    its flow through a dropout); leading ones by the first finite sample."""
    p = np.asarray(p, dtype=float)
    good = np.isfinite(p)
    if good.all():
        return p
    if not good.any():
        raise CalibrationError("a pressure channel has no finite sample")
    idx = np.where(good, np.arange(len(p)), 0)
    np.maximum.accumulate(idx, out=idx)
    out = p[idx]
    out[: np.argmax(good)] = p[np.argmax(good)]
    return out
