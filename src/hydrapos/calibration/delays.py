"""The valve's response seen by the estimator, identified from logs with a displacement sensor.

The flow model is steady; around each valve switching the real flow lags the command (dead
time, spool travel, the hoses filling and the fluid column accelerating, and when
retracting the check valve's pilot) and runs on after it. The estimator models both as
delays from the command, per direction: before the flow starts (``delay_on``) and before it
ends (``delay_off``). The error over a move — estimated minus measured stroke from its command
to the next move, relative to where it began — depends only on its own direction's delays
(the start delay shapes it during the move, the stop delay after), so one grid over
(on, off) scores the extending and the retracting moves apart: a 10 ms grid, then a 1 ms
grid around each direction's best point. Moves that end on a stop are left out (the stop
re-zeros them).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from hydrapos.calibration.model import Calibration, CalibrationError
from hydrapos.estimation import kernel as EK
from hydrapos.estimation.estimator import EstimatorSettings, StrokeEstimator
from hydrapos.io.tables import Log
from hydrapos.sim.plant import Step


AT_STOP = 5e-3  # m: a log whose displacement starts this close to a stop starts at it
# the keys of the moves with a start delay of their own, by direction: a retraction from the
# extended stop, an extension whose rod-less chamber is not drained (all but those after a
# retraction from mid-stroke)
OWN_START = {1: 2, -1: -2}
# a working cycle with every kind of start: partial moves that alternate in direction from
# mid-stroke rests (as a face's cylinders move), a retraction from the extended stop, full strokes
WORKING_CYCLE = [Step(0, 1.0), Step(1, 1.5), Step(0, 1.0), Step(-1, 0.8), Step(0, 1.0), Step(1, 1.5), Step(0, 1.0),
                 Step(1, 12.0, True), Step(1, 0.5), Step(0, 1.0), Step(-1, 1.0), Step(0, 1.0), Step(1, 0.6),
                 Step(0, 1.0), Step(-1, 1.5), Step(0, 1.0), Step(-1, 30.0, True), Step(-1, 0.5), Step(0, 0.5)]


BLOCK = 32  # candidate delays run side by side as the columns of one estimator


def _move_errors(logs: list[Log], ext, ret, stroke, pairs, load=0.0, base=None) -> dict[int, tuple]:
    """For each candidate (delay_on, delay_off) of ``pairs`` (one for both directions), per
    direction (+1, −1; ``OWN_START`` for the moves with a start of their own): the sum of the
    squared stroke errors [m²] and their number over every sample of its moves, from each move's
    command to the next move, relative to the error the move started with (NaN for a candidate
    under which the estimator takes a stop the sensor shows for a stall). The candidates run as
    the columns of one estimator (``BLOCK`` at a time)."""
    n = len(pairs)
    out = {d: (np.zeros(n), np.zeros(n)) for d in (1, -1, 2, -2)}
    wrong = np.zeros(n, dtype=bool)
    settings = base or EstimatorSettings()
    for log in logs:
        x = log.channels["x"]
        x0 = float(np.nan_to_num(x[0]))
        if min(x0, stroke - x0) < AT_STOP:  # the log starts at a stop (the sensor's reading is noisy)
            x0 = 0.0 if x0 < stroke / 2 else stroke
        cmd = log.valve_cmd
        changes = np.flatnonzero(np.diff(cmd)) + 1
        bounds = np.r_[changes, len(cmd)]
        for k in range(0, n, BLOCK):
            cols = pairs[k:k + BLOCK]
            est = StrokeEstimator(ext, ret, stroke, x0=x0, load0=load, settings=settings, n=len(cols))
            for j, (on, off) in enumerate(cols):
                est.prm[j] = StrokeEstimator(ext, ret, stroke, settings=replace(settings, delay_on=on,
                                                                                 delay_off=off)).prm[0]
            o = est.update_by_cylinder(log.time, *(np.broadcast_to(a, (len(cols), len(a))) for a in
                                                   (cmd, log.channels["p_in"], log.channels["p_out"])))
            err = o["x"] - x
            stopped = (o["flags"] & EK.STOP_DETECTED) != 0
            stalled = (o["flags"] & EK.STALLED) != 0
            for a, b in zip(bounds[:-1], bounds[1:]):
                if cmd[a] == 0:
                    continue  # holds
                end = np.flatnonzero(cmd[b:] != 0)
                stop = b + (end[0] if end.size else len(cmd) - b) - 1  # the run-on lasts until the next move
                window = err[:, a:stop + 1] - err[:, a - 1:a]
                d = int(cmd[a])
                at_end = o["x"][:, a - 1] >= stroke if d < 0 else o["x"][:, a - 1] <= 0.0
                if d > 0:  # an extension starts apart unless it follows a retraction from mid-stroke (its
                    # rod-less chamber drained) after a rest: at the retracted stop, detected or only
                    # reached by the estimate, that chamber is its dead volume
                    last = cmd[:a][cmd[:a] != 0]
                    own_start = ((a > 0) & at_end) | (not (last.size and last[-1] < 0) or cmd[a - 1] < 0)  # (a reversal)
                else:  # a retraction from the extended stop, where the stop was detected (the valve held on
                    # against it, filling the rod-less chamber to the supply pressure)
                    own_start = (a > 0) & at_end & _ended_at_stop(cmd, stopped, a, x0, stroke)
                good = np.isfinite(window)
                sq, count = np.where(good, window, 0.0) ** 2 @ np.ones(window.shape[1]), good.sum(axis=1)
                keep = ~stopped[:, a:b].any(axis=1)  # moves that end on a stop are left out (the stop re-zeros them)
                # a candidate that leaves its estimate so far behind that it takes the piston's stop
                # (by the sensor) for a stall is none: it would never be re-zeroed there
                if min(x[b - 1], stroke - x[b - 1]) < AT_STOP:
                    wrong[k:k + len(cols)] |= stalled[:, b - 1]
                for group, mask in ((OWN_START[d], keep & own_start), (d, keep & ~own_start)):
                    out[group][0][k:k + len(cols)] += np.where(mask, sq, 0.0)
                    out[group][1][k:k + len(cols)] += np.where(mask, count, 0)
    for sq, _ in out.values():
        sq[wrong] = np.nan
    return out


def _ended_at_stop(cmd: np.ndarray, stopped: np.ndarray, a: int, x0: float, stroke: float) -> np.ndarray:
    """Per column of ``stopped`` (the estimator's stop flags, (N, M)): whether the piston rests at a
    stop at sample ``a`` as the estimator sees it: the last move before it ended with a detected
    stop, or there was none and the log starts at a stop."""
    moving = np.flatnonzero(cmd[:a] != 0)
    if not moving.size:
        return np.full(len(stopped), bool(np.nan_to_num(x0) <= 0.0 or x0 >= stroke))
    last = moving[-1]
    begin = np.flatnonzero(cmd[:last] != cmd[last])
    return stopped[:, (begin[-1] + 1 if begin.size else 0):a].any(axis=1)


def _hold_pressure(log: Log) -> float:
    """The supply pressure a log ran at: p_in at rest."""
    rest = log.valve_cmd == 0
    return float(np.nanmedian(log.channels["p_in"][rest])) if rest.any() else float("nan")


def identify_delays(logs: list[Log], calibration: Calibration, stroke: float, pipe: str | None = None,
                    max_delay: float = 0.3, loads=None) -> tuple[Calibration, float]:
    """The calibration with each direction's delays fitted to the moves of the logs, and the
    RMS stroke error [m] they leave over those moves.

    ``loads`` [N] is each log's load (+ pushes the rod in; a bench's applied load), 0 if not
    given; the estimator is run with it. Logs at supply pressures more than 5 MPa apart, or at
    loads more than 5 kN apart, are fitted one log at a time: each delay becomes a straight
    line in the supply pressure (``delay_slope_*``), each stop delay one in the load too
    (``delay_load_off*``), by least squares over the logs."""
    loads = np.zeros(len(logs)) if loads is None else np.asarray(loads, dtype=float)
    if loads.shape != (len(logs),):
        raise CalibrationError(f"{len(logs)} log(s) but {loads.size} load(s): give one load per log")
    pressures = np.array([_hold_pressure(log) for log in logs])
    by_pressure = bool(np.all(np.isfinite(pressures)) and np.ptp(pressures) > 5e6)
    by_load = bool(np.ptp(loads) > 5e3)
    if not (by_pressure or by_load):
        found, rms = _identify(logs, calibration, stroke, pipe, max_delay, float(np.mean(loads)))
        return replace(calibration, delays={**_compression(calibration), **found}), rms
    fits = [_identify([log], calibration, stroke, pipe, max_delay, load) for log, load in zip(logs, loads)]
    p_ref = float(np.mean(pressures)) if by_pressure else 0.0
    delays: dict[str, float] = {}
    for name in [n for n in fits[0][0] if all(n in f[0] for f in fits)]:
        if name in ("delay_on_undrained", "delay_on_retract_stop"):  # drifts with the pressure as the others' start
            slope = delays.get(name.replace("delay_on", "delay_slope_on").replace("_stop", ""), 0.0) * (
                pressures - p_ref) if by_pressure else 0.0
            delays[name] = float(np.mean(np.array([f[0][name] for f in fits]) - slope))
            continue
        columns = {name: np.ones(len(logs))}
        if by_pressure:
            columns[name.replace("delay_", "delay_slope_")] = pressures - p_ref
        if by_load and "off" in name:  # the run-on changes with the load (the start not consistently:
            columns[name.replace("delay_", "delay_load_")] = loads  # EstimatorSettings)
        design = np.column_stack(list(columns.values()))
        if np.linalg.matrix_rank(design) < design.shape[1]:
            raise CalibrationError(f"{len(logs)} log(s) cannot tell how {name} changes with "
                                   f"{' and '.join(k for k, v in (('pressure', by_pressure), ('load', by_load)) if v)}: "
                                   "more logs are needed, with pressures and loads that vary apart")
        coef = np.linalg.lstsq(design, np.array([f[0][name] for f in fits]), rcond=None)[0]
        delays.update({key: float(c) for key, c in zip(columns, coef)})
    if by_pressure:
        delays["delay_pressure"] = p_ref
    return replace(calibration, delays={**_compression(calibration), **delays}), float(max(f[1] for f in fits))


def _compression(calibration: Calibration) -> dict[str, float]:
    """The calibration's chamber compression settings (``calibration.chamber``): kept, and the
    delays are fitted with them."""
    return {k: v for k, v in calibration.delays.items() if k.startswith("compression_")}


def _identify(logs: list[Log], calibration: Calibration, stroke: float, pipe: str | None,
              max_delay: float, load: float = 0.0) -> tuple[dict[str, float], float]:
    """Constant delays per direction for a set of logs at one load [N]."""
    for log in logs:
        if "x" not in log.channels:
            raise CalibrationError(f"{log.name}: no x_mm column; identifying the valve's delays needs a displacement sensor")
    ext, ret = calibration.model(pipe, "extend"), calibration.model(pipe, "retract")
    # fitted to the integration, the run-on's shape off (run_on_hold beyond any stop delay tried): where
    # a move ends and what the controllers lead by are the integration's, not the shaped output's
    base = EstimatorSettings(**_compression(calibration), run_on_hold=max_delay + 1.0)

    # the moves of OWN_START have their own start delay; their stop delay is their direction's
    # (all end at a rest short of a stop). Where a direction has no other moves, one for all
    merge: list[int] = []

    def score(grid_on, grid_off):
        pairs = [(float(on), float(off)) for on in grid_on for off in grid_off]
        sums = _move_errors(logs, ext, ret, stroke, pairs, load, base)
        for d in merge:
            sums[d], sums[OWN_START[d]] = sums[OWN_START[d]], (np.zeros(len(pairs)), np.zeros(len(pairs)))
        rms = {d: np.where(c > 0, np.sqrt(sq / np.maximum(c, 1)), np.nan) for d, (sq, c) in sums.items()}
        return {pair: {d: float(r[i]) for d, r in rms.items()} for i, pair in enumerate(pairs)}

    coarse = np.arange(0.0, max_delay + 1e-9, 0.01)
    table = score(coarse, coarse)
    for d in (1, -1):
        if not any(np.isfinite(v[d]) for v in table.values()):
            merge.append(d)
            for v in table.values():
                v[d], v[OWN_START[d]] = v[OWN_START[d]], np.nan
    best = {}
    for d in (1, -1, 2, -2):
        scored = {k: v[d] for k, v in table.items() if np.isfinite(v[d])}
        if not scored:
            if abs(d) == 2:
                continue
            raise CalibrationError(f"the logs have no {'extending' if d > 0 else 'retracting'} move short of a stop")
        key0 = min(scored, key=scored.get)
        on0, off0 = key0
        if abs(d) == 2:  # its start delay alone, with its direction's stop delay
            off0 = best[d // 2][0][1]
            fine = score(np.clip(on0 + np.arange(-0.02, 0.0205, 0.001), 0, None), [off0])
        else:
            fine = score(np.clip(on0 + np.arange(-0.01, 0.0105, 0.001), 0, None),
                         np.clip(off0 + np.arange(-0.01, 0.0105, 0.001), 0, None))
        # a move's group follows where the estimator sees it start, which the delays can change:
        # where the fine grid leaves a group empty, the coarse grid's best stands
        found = [(k, v[d]) for k, v in fine.items() if np.isfinite(v[d])]
        best[d] = min(found, key=lambda kv: kv[1]) if found else (key0, scored[key0])
    (on_e, off_e), rms_e = best[1]
    (on_r, off_r), rms_r = best[-1]
    delays = {"delay_on": float(on_e), "delay_off": float(off_e),
              "delay_on_retract": float(on_r), "delay_off_retract": float(off_r)}
    for d, name in ((2, "delay_on_undrained"), (-2, "delay_on_retract_stop")):
        if d in best:
            delays[name] = float(best[d][0][0])
    return delays, float(max(rms_e, rms_r))


MIN_SPEED = 0.01  # m/s: slower than this before the off command, the piston was not moving


def identify_run_on(logs: list[Log], min_move: float = 0.5) -> dict[int, float]:
    """How long each direction runs on after the valve is switched off, from a displacement
    sensor: for every move of at least ``min_move`` seconds that the valve ended (not a stop),
    the distance travelled after the off command (to the mean position 0.3-0.5 s later) over
    the speed just before it, both from a line through the last 100 ms of the move (a single
    sample and a 10 ms slope are too noisy with the Table 2 sensor). Median per direction
    (+1, −1), in seconds — the lead a sensor-feedback cut-off needs."""
    found: dict[int, list[float]] = {1: [], -1: []}
    for log in logs:
        x, cmd, t = log.channels["x"], log.valve_cmd, log.time
        rate = log.sample_rate
        for i in np.flatnonzero((cmd[:-1] != 0) & (cmd[1:] == 0)) + 1:
            d = int(cmd[i - 1])
            begin = np.flatnonzero(cmd[:i] != d)
            if (i - (begin[-1] + 1 if begin.size else 0)) < min_move * rate:
                continue
            fit = slice(i - int(0.1 * rate), i)
            rest = slice(i + int(0.3 * rate), i + int(0.5 * rate))
            if rest.stop > len(x) or (cmd[i:rest.stop] != 0).any():
                continue
            v, x_off = np.polyfit(t[fit] - t[i], x[fit], 1)  # the steady motion up to the command
            if v * d < MIN_SPEED:  # resting at a stop (or not moving): nothing runs on
                continue
            found[d].append(float((np.nanmean(x[rest]) - x_off) / v))
    if not found[1] and not found[-1]:
        raise CalibrationError("no move ended by the valve (not a stop) of at least "
                               f"{min_move:g} s in the logs: the run-on cannot be identified")
    return {d: float(np.median(v)) for d, v in found.items() if v}
