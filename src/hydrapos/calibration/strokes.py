"""Calibration from logs: steady strokes with a displacement sensor, and self-calibration
from full strokes with none.

**With a displacement sensor** (:func:`points_from_logs`): each move's steady part — where the
measured position lies between 20 % and 80 % of the stroke — gives an operating point:
mean p_in, mean p_out, and the flow A·dL/dt (Eq. 31), dL/dt fitted by least squares.

**Without one** (:func:`full_strokes`, :func:`self_calibrate`): a stop is a known position.
A move that starts at one stop and ends at the other has filled exactly stroke × A_in, so

    k · ∫ max(A_in·p_in − A_out·p_out − F, 0)^½ dt = stroke · A_in

over the time the fluid flowed. One stroke fixes k for an assumed F; strokes at several
pressures fix F too (least squares on the strokes' relative volume error). This is what lets
a face recalibrate itself as valves and emulsion age.

**Per cylinder** (:func:`cylinder_factors`): a face's cylinders share one fit, and each then
gets its own k from its own full strokes, F kept the face's. Assumed: what ages apart is the
flow coefficient (a valve's worn or fouled ports, a hose's deposits), not the opposing force
(friction and cracking pressures of one design); and the cylinders see the same supply, so the
full strokes' own bias (their window runs a little long) is the same for all and cancels in
the ratio.

Stops are found from the pressure signature: in hold p_in shows the supply pressure; while
the piston moves the supply line and the pump's relief characteristic drop it; when the
piston stops that drop vanishes. The flow starts where the drop (20 ms means) rises through
half its level during the move and ends where it falls through it and stays below for 50 ms.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.optimize import least_squares

from hydrapos.calibration.chamber import compression_settings
from hydrapos.calibration.model import Calibration, CalibrationError, CylinderK, FlowModel
from hydrapos.calibration.supply import fit_supply_strokes, line_factors
from hydrapos.io.tables import Log, Points
from hydrapos.params import Circuit
from hydrapos.sim.sensors import moving_average

SETTLE = 0.3  # s after a command before the drop's level is read (valve transient, ringing)
MEAN = 0.02  # s: running mean of p_in for the signature
BELOW = 0.05  # s the drop must stay below half its level
HOLD = 0.5  # s of hold before a move over which the supply pressure at rest is read


def _moves(cmd: np.ndarray) -> list[tuple[int, int]]:
    """(first, end) sample indices of the runs of one non-zero command."""
    edges = np.flatnonzero(np.diff(cmd)) + 1
    bounds = np.r_[0, edges, len(cmd)]
    return [(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if cmd[a] != 0]


def points_from_logs(logs: list[Log], circuit: Circuit, pipe: str, window=(0.2, 0.8)) -> Points:
    """Operating points from the steady part of each move of logs with ``x`` (Eq. 31)."""
    rows: list[tuple] = []
    stroke = circuit.cylinder.stroke
    for log in logs:
        if "x" not in log.channels:
            raise CalibrationError(f"{log.name}: no x_mm column; use self-calibration (--self) for logs "
                                   "without a displacement sensor")
        x = log.channels["x"]
        holds = hold_levels(log)
        for a, b in _moves(log.valve_cmd):
            cmd = int(log.valve_cmd[a])
            area = circuit.cylinder.area_rodless if cmd > 0 else circuit.cylinder.area_rod
            seg = slice(a, b)
            sel = np.isfinite(x[seg]) & (x[seg] > window[0] * stroke) & (x[seg] < window[1] * stroke)
            if sel.sum() < 400:  # at least 0.2 s at 2 kHz of steady motion
                continue
            t = log.time[seg][sel]
            slope = np.polyfit(t, x[seg][sel], 1)[0]
            if slope * cmd <= 0:
                continue
            p_in = np.nanmean(log.channels["p_in"][seg][sel])
            p_out = np.nanmean(log.channels["p_out"][seg][sel])
            rows.append((pipe, "extend" if cmd > 0 else "retract", p_in, p_out, abs(slope) * area,
                         holds[a] - p_in))
    if not rows:
        raise CalibrationError("no steady stroke found in the logs (a move must cross 20-80 % of the stroke)")
    cols = list(zip(*rows))
    return Points("logs", np.array(cols[0]), np.array(cols[1]), np.array(cols[2]), np.array(cols[3]),
                  np.array(cols[4]), np.zeros(len(rows)), np.array(cols[5]))


def _hold_level(log: Log, a: int) -> float:
    """The supply pressure at rest before the move starting at sample ``a``: the mean p_in over
    the last 0.5 s of the hold before it (NaN without such a hold)."""
    hold = slice(max(0, a - int(HOLD * log.sample_rate)), a)
    if a == 0 or not (log.valve_cmd[hold] == 0).all():
        return np.nan
    return float(np.nanmean(log.channels["p_in"][hold]))


SETTLED = 1.0  # s of rest before a hold level counts as the supply's own: after a stop it takes > 0.5 s to settle
AGREE = 4.0  # standard errors within which the settled rests of a log must agree to be pooled


def settled(log: Log, a: int) -> bool:
    """Whether the move starting at sample ``a`` follows a rest of at least ``SETTLED`` s."""
    rest = int(SETTLED * log.sample_rate)
    return a >= rest and not log.valve_cmd[a - rest:a].any()


def hold_levels(log: Log) -> dict[int, float]:
    """The supply pressure at rest before each move (first sample -> Pa) that follows a hold: the
    mean over the last 0.5 s of the holds of the log that lasted ``SETTLED`` s or more, pooled,
    where those agree within ``AGREE`` standard errors of each (a supply that held still: on a
    bench one pressure per log); else each move's own (:func:`_hold_level`). A 0.5 s mean of
    0.1 MPa noise is 3 kPa uncertain; the three 1 s rests of a bench sweep's log read it to
    1.8 kPa together (on the presets' runs the per-rest means missed the true rest level by up
    to 5.8 kPa, the pooled by up to 2.7), which is most of what a supply relation's drop at
    DN10's and a retraction's small flows is uncertain by. Assumed: the supply at rest does not
    move within the log by less than that test sees (a few kPa)."""
    rate, cmd, p_in = log.sample_rate, log.valve_cmd, log.channels["p_in"]
    own, rests = {}, []
    for a, _ in _moves(cmd):
        own[a] = _hold_level(log, a)
        if settled(log, a) and np.isfinite(own[a]):
            samples = p_in[a - int(HOLD * rate):a]
            rests.append((a, own[a], np.nanstd(samples) / np.sqrt(np.isfinite(samples).sum())))
    if len(rests) < 2:
        return own
    pooled = float(np.mean([m for _, m, _ in rests]))  # windows of equal length: the mean of the means
    if any(abs(m - pooled) > AGREE * se for _, m, se in rests):
        return own
    pooled_at = {a for a, _, _ in rests}
    return {a: pooled if a in pooled_at else level for a, level in own.items()}


@dataclass(frozen=True)
class FullStroke:
    """A move from one stop to the other: what flowed, and where it came from."""

    log: str
    direction: str
    cylinder: str | None  # of a face's log; None for one cylinder's
    start: int  # first sample of the flow (the supply drop rising through half its level)
    stop: int  # the sample where the piston reached the stop (the drop falling through it)
    p_in: np.ndarray
    p_out: np.ndarray
    dt: np.ndarray
    p_hold: float  # the supply pressure at rest before the move


LEVEL = 0.5  # s over which the drop's level is read, after SETTLE
MIN_LEVEL = 0.05e6  # Pa: a smaller level is no move's signature
MIN_READ = 0.1  # s of samples, at least, the level is read from


def _flow_window(time, p_in, a, b, p_hold, rate) -> tuple[int, int] | None:
    """The samples [start, stop) of a move during which fluid flowed, from the signature:
    the supply drop rises through half its level when the flow starts and falls through it
    (for ``BELOW``) when the piston stops. Both crossings lag by the same running mean, so
    the window's length is unbiased: the samples before the command count in it at the hold
    level (the valve closed, no drop), so that it is a full mean from the command on. (Restarted
    at the command, its first samples were a mean of one, two, ...: a retraction's half level,
    0.17 MPa at 18 MPa, is 1.7 standard deviations of one sample's 0.1 MPa noise, and one
    retraction in eight to sixteen took its first sample's noise for the start, 16-33 ms before
    the rise, its k 0.2-0.45 % low.) None if the move did not end on a stop."""
    width = max(1, int(MEAN * rate))
    d = p_hold - moving_average(np.concatenate([np.full(width - 1, p_hold), p_in[a:b]]), width)[width - 1:]
    t = time[a:b] - time[a]
    window = (t > SETTLE) & (t <= SETTLE + LEVEL)
    if window.sum() < int(MIN_READ * rate):
        return None
    level = np.nanmedian(d[window])
    if not level > MIN_LEVEL:
        return None
    half = 0.5 * level
    below = (d < half) & (t > SETTLE + LEVEL)  # a stop comes after the level was read
    run = int(BELOW * rate)
    stop = None
    for i in np.flatnonzero(below):
        if i + run <= len(below) and below[i:i + run].all():
            stop = int(i)
            break
    if stop is None:
        return None
    rising = np.flatnonzero(d[:stop] >= half)
    return (a + int(rising[0]), a + stop) if rising.size else None


def full_strokes(log: Log) -> list[FullStroke]:
    """The full strokes of a log (no displacement sensor needed)."""
    rate = log.sample_rate
    cmd, time, p_in, p_out = log.valve_cmd, log.time, log.channels["p_in"], log.channels["p_out"]
    out = []
    last_stop: int | None = None  # the command direction of the stop the piston rests at
    holds = hold_levels(log)
    for a, b in _moves(cmd):
        hold = slice(max(0, a - int(0.5 * rate)), a)
        before = np.nanmedian(p_in[hold]) if a > 0 and (cmd[hold] == 0).all() else np.nan
        window = _flow_window(time, p_in, a, b, before, rate) if np.isfinite(before) else None
        direction = int(cmd[a])
        if window is not None and last_stop == -direction:
            start, stop = window
            seg = slice(start, stop)
            dt = np.diff(time[start - 1:stop])
            out.append(FullStroke(log.name, "extend" if direction > 0 else "retract", log.cylinder, start, stop,
                                  p_in[seg], p_out[seg], dt, holds[a]))
        last_stop = direction if window is not None else None
    return out


def _integrals(strokes: list[FullStroke], areas, force: float, exponent: float = 0.5) -> np.ndarray:
    """∫ max(A_in·p_in − A_out·p_out − F, 0)^n dt over each stroke's flow: k times it is the volume."""
    a_in, a_out = areas
    return np.array([np.nansum(np.maximum(a_in * s.p_in - a_out * s.p_out - force, 0.0) ** exponent * s.dt)
                     for s in strokes])


def _fit_direction(strokes: list[FullStroke], areas, volume: float, force0: float) -> tuple[float, float, float, float]:
    """k, F and their standard errors from full strokes (F fixed to force0 with one stroke)."""
    a_in, a_out = areas

    def integral(force):
        return _integrals(strokes, areas, force)

    if len(strokes) == 1:
        k = volume / float(integral(force0)[0])
        return k, force0, np.nan, np.nan
    drives = [np.nanmedian(a_in * s.p_in - a_out * s.p_out) for s in strokes]
    upper = 0.95 * min(drives)

    def residual(theta):
        k, force = np.exp(theta[0]), theta[1] * upper
        return k * integral(force) / volume - 1.0

    k0 = volume / float(np.mean(integral(0.0)))
    res = least_squares(residual, [np.log(k0), force0 / upper], bounds=([-np.inf, -0.5], [np.inf, 0.99]))
    k, force = float(np.exp(res.x[0])), float(res.x[1] * upper)
    sigma = (np.nan, np.nan)
    if len(strokes) > 2:
        s2 = float(res.fun @ res.fun) / (len(strokes) - 2)
        try:
            cov = np.linalg.inv(res.jac.T @ res.jac) * s2
            sigma = (k * np.sqrt(cov[0, 0]), upper * np.sqrt(cov[1, 1]))
        except np.linalg.LinAlgError:
            pass
    return k, force, sigma[0], sigma[1]


def fit_mean(k: np.ndarray) -> float:
    """The one k a least-squares fit of residuals k/k_i − 1 makes of the k_i (d/dk Σ (k/k_i − 1)² = 0):
    Σ(1/k_i) / Σ(1/k_i²), the face's fit's mean of its cylinders (:func:`cylinder_factors`)."""
    return float(np.sum(1.0 / k) / np.sum(1.0 / k ** 2))


SPREAD = 0.1  # the least relative spread of 1/T within a cylinder's strokes that tells the window's lag


def stroke_levels(strokes: list[FullStroke], model: FlowModel, volume: float) -> tuple[dict, float]:
    """What each cylinder's full strokes read in ``model``'s direction, and the strokes' window
    lag: ({cylinder: exp(a_c)}, stroke_lag). Each stroke's k_s = V / ∫ max(A_in·p_in − A_out·p_out
    − F, 0)^n dt (V = ``volume``) over its window of duration T; assumed, ln k_s = a_c −
    stroke_lag/T: the window runs long by a lag the same for every stroke of a direction (the aged
    face's full strokes at 8-30 MPa against each circuit's steady flow: 96 ms extending, 57 ms
    retracting, to 0.2 % rms; docs/estimation.md), and a_c is the cylinder's. stroke_lag is fitted
    within each cylinder's strokes (a cylinder's own k does not enter it); the strokes of
    one-cylinder logs are one cylinder's (key None). ({}, NaN) unless some cylinder stroked at
    durations ``SPREAD`` apart."""
    own = [s for s in strokes if s.direction == model.direction]
    if len(own) < 2:
        return {}, np.nan
    y = np.log(volume * _integrals(own, (model.area_in, model.area_out), model.force, model.exponent) ** -1.0)
    x = np.array([1.0 / float(np.sum(s.dt)) for s in own])
    names = list(dict.fromkeys(s.cylinder for s in own))
    groups = [np.array([s.cylinder == c for s in own]) for c in names]
    if not any(np.ptp(x[g]) >= SPREAD * x[g].mean() for g in groups):
        return {}, np.nan
    xc, yc = x.copy(), y.copy()
    for g in groups:
        xc[g] -= x[g].mean()
        yc[g] -= y[g].mean()
    lag = -float(xc @ yc) / float(xc @ xc)
    return {c: float(np.exp(y[g].mean() + lag * x[g].mean())) for c, g in zip(names, groups)}, lag


def stroke_reference(strokes: list[FullStroke], model: FlowModel, volume: float) -> tuple[float, float]:
    """(stroke_k, stroke_lag) of ``model``'s direction from ``strokes``: what a full stroke of a
    cylinder with the model's k reads (:attr:`FlowModel.stroke_k`): the mean of the cylinders'
    levels (:func:`stroke_levels`) the face's fit makes of them (:func:`fit_mean`, each cylinder
    once; :func:`cylinder_factors` says why). NaN, NaN where the strokes cannot say."""
    levels, lag = stroke_levels(strokes, model, volume)
    return (fit_mean(np.array(list(levels.values()))), lag) if levels else (np.nan, np.nan)


def with_stroke_reference(cal: Calibration, strokes: list[FullStroke], stroke: float) -> Calibration:
    """``cal`` with each model's :attr:`FlowModel.stroke_k` and ``stroke_lag`` from ``strokes``, read
    with its final F and n (after any refit: the full strokes' own fit of F takes up the lag)."""
    return replace(cal, models={key: replace(m, **dict(zip(("stroke_k", "stroke_lag"),
                                                           stroke_reference(strokes, m, stroke * m.area_in))))
                                for key, m in cal.models.items()})


def self_calibrate(logs: list[Log], circuit: Circuit, pipe: str, prior: Calibration | None = None,
                   closures: bool = True, delays: dict[str, float] | None = None,
                   per_cylinder: bool = False) -> tuple[Calibration, list[FullStroke]]:
    """Flow models from the full strokes of logs, without a displacement sensor.

    With one stroke in a direction F is taken from ``prior`` (or the circuit's Coulomb
    friction); with several, F is fitted too. Then, with ``closures`` (where the logs have
    them), k and F are refitted on every stretch from one detected stop to the next
    (:mod:`calibration.closure`; the full strokes' own flow window runs long, the closures' is
    the estimator's) with the valve's delays kept: ``delays`` (a :attr:`Calibration.delays`,
    from a cylinder with a displacement sensor and the same valve and hoses) or, without them,
    the circuit's own with its valve matched to the logs' opening dips
    (:func:`valve.circuit_delays`: the closures cannot pin the delays themselves).
    ``per_cylinder`` (a face's logs): each cylinder's k (:func:`cylinder_factors`) and, where
    the delays are the circuit's, its valve's delays from its own opening dips
    (:func:`valve.cylinder_delays`).
    """
    if per_cylinder:
        need_cylinders([lg.name for lg in logs if lg.cylinder is None])
    strokes = [s for log in logs for s in full_strokes(log)]
    cyl = circuit.cylinder
    models = {}
    for direction in ("extend", "retract"):
        own = [s for s in strokes if s.direction == direction]
        if not own:
            raise CalibrationError(f"no full {direction} stroke (stop to stop) found in the logs")
        areas = (cyl.area_rodless, cyl.area_rod) if direction == "extend" else (cyl.area_rod, cyl.area_rodless)
        force0 = prior.model(pipe, direction).force if prior else circuit.load.coulomb_friction
        k, force, k_sig, f_sig = _fit_direction(own, areas, cyl.stroke * areas[0], force0)
        models[(pipe, direction)] = FlowModel(pipe, direction, "orifice", areas[0], areas[1], k, force, 0.5,
                                              k_sigma=float(np.nan_to_num(k_sig)),
                                              force_sigma=float(np.nan_to_num(f_sig)), n_points=len(own))
    volumes = [cyl.stroke * models[(pipe, s.direction)].area_in for s in strokes]
    supply = fit_supply_strokes(strokes, volumes, line_factors(circuit)) if len(strokes) >= 2 else None
    # the filling chamber's compression from the circuit, as the operating points' calibration has it
    cal = Calibration(models, source="self-calibration from full strokes",
                      delays={**compression_settings(circuit), **(delays or {})}, supply=supply)
    matched = None
    if closures:
        from hydrapos.calibration.closure import fit_closures
        from hydrapos.calibration.valve import with_circuit_delays

        if delays is None:
            cal, _, matched = with_circuit_delays(cal, logs, circuit, pipe)
        try:
            cal = fit_closures(logs, cal, cyl.stroke, pipe, keep_delays=True)[0]
        except CalibrationError:
            pass  # no closure with both directions: the full strokes' fit stands
    cal = with_stroke_reference(cal, strokes, cyl.stroke)
    if per_cylinder:
        cal = per_cylinder_calibration(cal, strokes, logs, pipe, matched, cyl.stroke)
    return cal, strokes


def per_cylinder_calibration(cal: Calibration, strokes: list[FullStroke], logs: list[Log], pipe: str,
                             matched: Circuit | None, stroke: float) -> Calibration:
    """``cal`` (a face's) with each cylinder's k from its full strokes, and with ``matched`` (the
    circuit with its valve matched to the logs' opening dips, whose delays ``cal`` has) each
    cylinder's valve delays from its own dips; without it (a sensor cylinder's delays kept) the
    delays stay the face's. Then, with its delays, each cylinder's k refitted on its own closures
    (:func:`closure.cylinder_closure_factors`), and what its full strokes read kept beside it
    (:attr:`CylinderK.stroke_k`, for the learner)."""
    from hydrapos.calibration.closure import cylinder_closure_factors

    cal = replace(cal, cylinders=cylinder_factors(strokes, cal, pipe))
    if matched is not None:
        from hydrapos.calibration.valve import cylinder_delays, valve_settings

        cal = replace(cal, cylinder_valves=cylinder_delays(logs, matched, pipe, valve_settings(cal.delays)))
    factors = cylinder_closure_factors(logs, cal, stroke, pipe)
    for d in ("extend", "retract"):
        m = cal.model(pipe, d)
        levels, _ = stroke_levels(strokes, m, stroke * m.area_in)
        for c, level in levels.items():
            if (c, pipe, d) in factors:
                factors[(c, pipe, d)] = replace(factors[(c, pipe, d)], stroke_k=level)
    return replace(cal, cylinders=factors)


def need_cylinders(unnamed: list[str]) -> None:
    """A calibration per cylinder names its cylinders: an error naming the first of ``unnamed``
    (logs, or strokes' logs, without a cylinder), if any."""
    if unnamed:
        raise CalibrationError(f"{unnamed[0]}: no cylinder column: a calibration per cylinder needs a face's "
                               "log (or logs) naming each row's cylinder")


def cylinder_factors(strokes: list[FullStroke], cal: Calibration, pipe: str) -> dict[tuple[str, str, str], CylinderK]:
    """Each cylinder's k against the face's, per direction, from the full strokes of a face's
    logs (every stroke's ``cylinder`` set) and the face's calibration ``cal``.

    Per stroke, with the face's F and exponent, k_s = V / ∫ max(A_in·p_in − A_out·p_out − F, 0)^n dt
    (V = stroke × A_in, as in :func:`self_calibrate`); a cylinder's factor is the mean of its
    k_s over the k the face's fit makes of every stroke. That fit is one k by least squares on the
    strokes' relative volume errors k/k_s − 1 (the full strokes') or on closures of a stroke's
    travel each, stroke × (k/k_s − 1) (the closures'): both give Σ(1/k_s) / Σ(1/k_s²), a mean
    weighted towards the slower cylinders, below the plain mean by about twice the squared
    spread of the k_s (0.4 % for a spread of 4.5 %, the default face's at seed 8: taken against
    the plain mean, every cylinder's own k came out that much low, and each long move lagged). Its
    standard error is the pooled scatter of the strokes about their cylinder's mean (over the
    cylinders with two or more) over √(its strokes). Keyed (cylinder, pipe, direction), as
    :attr:`Calibration.cylinders`.
    """
    need_cylinders([s.log for s in strokes if s.cylinder is None])
    out = {}
    for direction in ("extend", "retract"):
        own = [s for s in strokes if s.direction == direction]
        if not own:
            continue
        m = cal.model(pipe, direction)
        # k_s up to V, which every stroke of a direction shares and the ratio cancels
        k = 1.0 / _integrals(own, (m.area_in, m.area_out), m.force, m.exponent)
        ratio = k / fit_mean(k)
        names = sorted({s.cylinder for s in own})
        groups = {c: ratio[[s.cylinder == c for s in own]] for c in names}
        spread = [g - g.mean() for g in groups.values() if len(g) > 1]
        dof = sum(len(g) - 1 for g in spread)
        scatter = float(np.sqrt(sum(float(g @ g) for g in spread) / dof)) if dof else np.nan
        for c, g in groups.items():
            out[(c, pipe, direction)] = CylinderK(float(g.mean()), scatter / np.sqrt(len(g)), len(g))
    return out


def factor_rows(factors: dict[tuple[str, str, str], CylinderK], cylinders: list[str],
                valves: dict[str, dict[str, float]] | None = None) -> list[dict]:
    """One record per cylinder (each of ``cylinders`` once, in the order given) and direction:
    ``cylinder``, ``direction``, ``k_factor``, ``k_factor_sigma``, ``n_strokes`` (no factor, no
    stroke: NaN and 0, the face's k); with ``valves`` (:attr:`Calibration.cylinder_valves`)
    also ``opening_dip_ms`` and the direction's ``delay_on_ms``, ``delay_off_ms`` (NaN: the face's)."""
    by_name = {(name, d): v for (name, _, d), v in factors.items()}  # (one pipe layout)
    rows = []
    for c in dict.fromkeys(cylinders):
        for d in ("extend", "retract"):
            own = by_name.get((c, d))
            row = {"cylinder": c, "direction": d, "k_factor": own.factor if own else float("nan"),
                   "k_factor_sigma": own.sigma if own else float("nan"), "n_strokes": own.n_strokes if own else 0}
            if valves is not None:
                v = valves.get(c, {})
                on, off = ("delay_on", "delay_off") if d == "extend" else ("delay_on_retract", "delay_off_retract")
                row.update({"opening_dip_ms": 1e3 * v.get("opening_dip", np.nan), "delay_on_ms": 1e3 * v.get(on, np.nan),
                            "delay_off_ms": 1e3 * v.get(off, np.nan)})
            rows.append(row)
    return rows


def describe_factors(rows: list[dict]) -> str:
    """The per-cylinder table of :func:`factor_rows`: each cylinder's k against the face's ± its
    standard error (strokes) per direction, or the face's where it had no full stroke; and its
    valve's opening dip and delays (on / off per direction) where the rows have them."""
    valves = "opening_dip_ms" in rows[0] if rows else False
    lines = ["k per cylinder against the face's (from its own full strokes; F the face's)"
             + ("; its valve's opening dip and the delays read at it (ms):" if valves else ":"),
             f"  {'cylinder':12s} {'extend':24s} {'retract':24s}" + (" dip   extend on/off  retract on/off" if valves else "")]
    for i in range(0, len(rows), 2):
        cells = []
        for r in rows[i:i + 2]:
            if not r["n_strokes"]:
                cells.append("the face's: no stroke")
            else:
                sig = f" +/- {r['k_factor_sigma']:.3f}" if np.isfinite(r["k_factor_sigma"]) else ""
                cells.append(f"{r['k_factor']:.3f}{sig} ({r['n_strokes']})")
        line = f"  {rows[i]['cylinder']:12s} {cells[0]:24s} {cells[1]:24s}"
        if valves and np.isfinite(rows[i]["opening_dip_ms"]):
            e, r = rows[i], rows[i + 1]
            line += (f" {e['opening_dip_ms']:4.1f}  {e['delay_on_ms']:5.0f} / {e['delay_off_ms']:<5.0f} "
                     f"{r['delay_on_ms']:5.0f} / {r['delay_off_ms']:.0f}")
        elif valves:
            line += " the face's (no opening dip)"
        lines.append(line.rstrip())
    return "\n".join(lines)


STAND_OUT = 3.0  # robust standard deviations from the face's median beyond which a cylinder is named
FLOORS = {"k_factor": 0.005, "opening_dip_ms": 1.0}  # the spread's floor: 0.5 % of k, 1 ms of dip


def standing_out(rows: list[dict]) -> list[str]:
    """The cylinders of :func:`factor_rows` whose k (per direction) or valve dip lies more than
    STAND_OUT robust standard deviations (1.4826 x the median absolute deviation, at least
    FLOORS) from the face's median: the valves to look at first. One text per finding."""
    found = []
    for key, fmt in (("k_factor", "{:.3f}"), ("opening_dip_ms", "{:.1f} ms")):
        for d in ("extend", "retract") if key == "k_factor" else ("extend",):
            sub = [r for r in rows if r["direction"] == d and np.isfinite(r.get(key, np.nan))]
            if len(sub) < 3:
                continue
            v = np.array([r[key] for r in sub])
            mid = float(np.median(v))
            spread = max(1.4826 * float(np.median(np.abs(v - mid))), FLOORS[key])
            what = f"{d} k" if key == "k_factor" else "valve dip"
            found += [f"{r['cylinder']} {what} {fmt.format(r[key])} (face {fmt.format(mid)})" for r in sub
                      if abs(r[key] - mid) > STAND_OUT * spread]
    return found


def write_factor_report(rows: list[dict], out) -> list:
    """The per-cylinder table as CSV and a figure of each cylinder's k against the face's, with
    its standard error, in the folder ``out``: a valve that fouls shows as a falling bar."""
    from pathlib import Path

    import pandas as pd

    from hydrapos.report.figures import pyplot, save

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = pd.DataFrame(rows)
    csv = out / "cylinder_factors.csv"
    table.to_csv(csv, index=False, float_format="%.5f")
    names = list(dict.fromkeys(table["cylinder"]))
    fig, ax = pyplot().subplots(figsize=(max(6.0, 0.12 * len(names) + 2), 4))
    for shift, (d, sub) in zip((-0.18, 0.18), table.groupby("direction", sort=False)):
        ax.errorbar(np.arange(len(sub)) + shift, sub["k_factor"], yerr=np.nan_to_num(sub["k_factor_sigma"]), fmt="o",
                    ms=3, capsize=2, label=d)
    ax.axhline(1.0, color="k", lw=0.8)
    step = max(1, len(names) // 40)
    ax.set_xticks(range(0, len(names), step), names[::step], rotation=90 if len(names) > 12 else 0, fontsize=7)
    ax.set_xlabel("cylinder")
    ax.set_ylabel("k against the face's [-]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("each cylinder's flow coefficient from its own full strokes")
    return [csv, save(fig, out / "cylinder_factors.png")]
