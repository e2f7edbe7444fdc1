"""The directional valve's response from the inlet pressure alone, and the circuit's valve
delays with that valve: the delays of self-calibration, where no cylinder has a sensor.

When the valve opens, the inlet pressure at the valve dips as the supply's fluid starts into
the hose, a fixed time after the command: the valve's dead time and part of its opening travel
(the DN20 preset, its 20 ms + 30 ms valve: 35-37 ms at 6 and 28 MPa; at three times its times:
78-79 ms). The dip is sharp (within 2.5 ms from move to move), so a log without a displacement
sensor tells the valve's response (matched, within 4 % over 50-200 ms, 2.2 ms at 30 ms). The circuit's valve is scaled (dead time,
opening and closing time by one factor) until its simulated dip matches the logs', and the
circuit with that valve is simulated as a bench with a displacement sensor: flow models fitted
to its full strokes' operating points, and the estimator's delays identified with them on its
working cycle (:func:`delays.identify_delays`), as on a cylinder with a sensor.

The closures between stops cannot pin the delays themselves: a full stroke fixes its start
delay only together with k and F (a valley: on the estimation benchmark's field logs the
closures' own came out at 55 ms extending and 139 ms retracting, where a sensor finds 93 and 50),
and the leads of the starts of their own (the rod-less chamber's state, the retraction from
the extended stop) not at all.

Assumed: the circuit's hoses, chambers and check valve as given; the valve's dead time, opening
and closing times scale together (one factor, from the opening's dip).
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import brentq

from hydrapos.calibration.delays import WORKING_CYCLE, identify_delays
from hydrapos.calibration.model import Calibration
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import _hold_level, _moves, points_from_logs
from hydrapos.io.tables import Log
from hydrapos.params import Circuit
from hydrapos.sim.plant import Plant, Step
from hydrapos.sim.sensors import moving_average

FAST = 0.005  # s: running mean of p_in the dip is read from
WINDOW = 0.4  # s after the command within which the dip is looked for
REST = 0.8  # s at rest before a move whose opening counts (the supply settled; a 1 s rest counts)
LEVEL = 0.5  # s before the command over which the rest level and its scatter are read
DIP = 6.0  # the dip starts where the running mean falls this many of its standard deviations at rest below the rest
FACTORS = (0.25, 4.0)  # the valve's times relative to the circuit's, searched within
STROKES = [Step(0, 1.0), Step(1, 12.0, True), Step(0, 1.0), Step(-1, 30.0, True), Step(0, 1.0)]  # a bench's
BENCH_MPA = (5.0, 12.0, 20.0, 31.0)  # supply pressures [MPa] of the simulated bench's full strokes
LOAD = 15e3  # N: the simulated cycle's load, for the stop delays' change with it
PROBE = [Step(0, 1.2), Step(1, 0.6), Step(0, 1.5), Step(-1, 0.6), Step(0, 0.2)]  # two openings from rest
RESPONSES = (0.6, 1.8)  # per cylinder: the matched valve's times scaled so, the ends of the delays' table


def with_valve_response(circuit: Circuit, response: float) -> Circuit:
    """The circuit with its directional valve's dead time and travel times scaled so that
    dead time + opening time = ``response`` [s] (their ratios kept)."""
    v = circuit.valve
    f = response / (v.dead_time + v.opening_time)
    valve = dataclasses.replace(v, dead_time=v.dead_time * f, opening_time=v.opening_time * f,
                                closing_time=v.closing_time * f)
    return dataclasses.replace(circuit, name=f"{circuit.name}-valve{response * 1e3:g}ms", valve=valve)


def opening_dips(log: Log) -> list[float]:
    """Per move that starts after ``REST`` s at rest: the time [s] from its command to the dip,
    the first trough of the ``FAST`` running mean of the inlet pressure (at the mean's centre)
    once it has fallen ``DIP`` standard deviations below the rest level, within ``WINDOW`` s: the
    first sample no higher than the ``FAST`` s after it (the ringing's later troughs can be
    deeper: DN10 retracting at 6 MPa). Moves without such a fall give none."""
    rate = log.sample_rate
    width = max(1, int(FAST * rate))
    fast = moving_average(np.nan_to_num(log.channels["p_in"], nan=float(np.nanmedian(log.channels["p_in"]))), width)
    lag = 0.5 * (width - 1) / rate  # the trailing mean's delay
    rest, level, window = int(REST * rate), int(LEVEL * rate), int(WINDOW * rate)
    out = []
    for a, _ in _moves(log.valve_cmd):
        if a < rest or log.valve_cmd[a - rest:a].any() or a + window > len(fast):
            continue
        before = fast[a - level:a]
        below = fast[a:a + window] < np.mean(before) - DIP * max(np.std(before), 1e3)
        if not below.any():
            continue
        start = a + int(np.argmax(below))
        seg = fast[start:a + window]
        ahead = np.array([seg[i:i + width + 1].min() for i in range(len(seg))])
        out.append(float(log.time[start + int(np.argmax(seg <= ahead))] - log.time[a]) - lag)
    return out


def matched_valve(circuit: Circuit, dip: float, supply_pressure: float, seed: int = 1) -> Circuit:
    """The circuit with its valve's times scaled so that its simulated opening dip (median of
    :data:`PROBE`'s two) is ``dip`` [s]; the closest end of ``FACTORS`` where none within matches."""
    v = circuit.valve
    nominal = v.dead_time + v.opening_time

    def scaled(f):
        return with_valve_response(circuit, f * nominal)

    def miss(f):  # (a valve too slow to open within WINDOW shows no dip: as late as the window)
        return _probe_dip(scaled(f), supply_pressure, seed) - dip

    lo, hi = miss(FACTORS[0]), miss(FACTORS[1])
    if lo >= 0.0 or hi <= 0.0:
        return scaled(FACTORS[0] if lo >= 0.0 else FACTORS[1])
    return scaled(brentq(miss, *FACTORS, xtol=0.01))


def circuit_delays(logs: list[Log], circuit: Circuit, pipe: str, seed: int = 1) -> tuple[dict[str, float], Circuit]:
    """The estimator's valve delays for the circuit with its valve matched to the opening dips of
    ``logs`` (none: the circuit's valve as given), and that circuit: simulated with a displacement
    sensor as on a bench, the flow models fitted to the operating points of full strokes at
    :data:`BENCH_MPA` and the delays identified with them on the working cycle at the logs' median
    rest pressure (:func:`delays.identify_delays`)."""
    dips = [d for log in logs for d in opening_dips(log)]
    pressure = rest_pressure(logs)
    matched = matched_valve(circuit, float(np.median(dips)), pressure, seed) if dips else circuit
    return _identified(matched, pipe, pressure, seed), matched


def rest_pressure(logs: list[Log]) -> float:
    """The logs' median supply pressure at rest before a move [Pa] (20 MPa if none is read)."""
    holds = [h for log in logs for a, _ in _moves(log.valve_cmd) if np.isfinite(h := _hold_level(log, a))]
    return float(np.median(holds)) if holds else 20e6


def _identified(circuit: Circuit, pipe: str, pressure: float, seed: int) -> dict[str, float]:
    """The estimator's delays of ``circuit`` as a bench with a sensor finds them (the flow models
    from its full strokes at :data:`BENCH_MPA`, the delays on the working cycle at ``pressure``)."""
    bench = [Plant(circuit, supply_pressure=p * 1e6, seed=seed + i).run(STROKES)[0].as_log(f"circuit-{p:g}MPa")
             for i, p in enumerate(BENCH_MPA)]
    models = calibrate_points(points_from_logs(bench, circuit, pipe), circuit).calibration
    # the cycle without a load and under one: the stop delays' change with the load
    cycles = [Plant(circuit, supply_pressure=pressure, seed=seed + i).run(
        [dataclasses.replace(s, external_force=load) for s in WORKING_CYCLE])[0].as_log(f"circuit-{load / 1e3:g}kN")
        for i, load in enumerate((0.0, LOAD))]
    found = identify_delays(cycles, models, circuit.cylinder.stroke, pipe, loads=[0.0, LOAD])[0].delays
    return valve_settings({**found, "run_on_hold": run_on_hold(circuit)})


def valve_settings(delays: dict[str, float]) -> dict[str, float]:
    """The settings of ``delays`` that are the valve's (a face's cylinders each have their own): its
    delays and its run-on's full-speed hold, not the chamber's compression."""
    return {k: v for k, v in delays.items() if k.startswith("delay_") or k == "run_on_hold"}


def run_on_hold(circuit: Circuit) -> float:
    """How long [s] after a valve-off the piston keeps its full speed (``EstimatorSettings.run_on_hold``):
    the valve's dead time and the first half of its closing, after which its shrinking port
    slows the flow. Assumed, named: the valve's response sets the run-on's shape (the hoses' and
    chambers' part of it, in the stop delays, is the circuit's); on the presets 20 + 40/2 = 40 ms,
    the estimator's default. A valve that ages slower keeps its full speed longer: the face's
    slowest (x 2.57, 101 ms) left a 5 mm lag in its estimate's run-on with the preset's 40 ms."""
    return circuit.valve.dead_time + 0.5 * circuit.valve.closing_time


def _probe_dip(circuit: Circuit, pressure: float, seed: int) -> float:
    """The median opening dip [s] of :data:`PROBE` on ``circuit`` (``WINDOW`` if it shows none)."""
    dips = opening_dips(Plant(circuit, supply_pressure=pressure, seed=seed).run(PROBE)[0].as_log("probe"))
    return float(np.median(dips)) if dips else WINDOW


def cylinder_delays(logs: list[Log], matched: Circuit, pipe: str, face: dict[str, float],
                    seed: int = 1) -> dict[str, dict[str, float]]:
    """Each cylinder's valve delays from its own opening dips (a face's logs, ``cylinder`` set):
    the delays of ``matched`` (the face's circuit with its valve matched to all the logs' dips,
    whose delays are ``face``) and of it with its valve's times x RESPONSES, against their
    simulated dips, read at the cylinder's median dip (linear between the three, and beyond them
    along the end segments). Per cylinder ``opening_dip`` [s] and the delays; a cylinder with no
    dip (no move after a rest) is left out: it keeps the face's.

    Assumed, as for the face's: a valve ages as one factor on its dead time, opening and closing
    times; the hoses, chambers and check valve are the circuit's."""
    pressure = rest_pressure(logs)
    nominal = matched.valve.dead_time + matched.valve.opening_time
    table = [(_probe_dip(matched, pressure, seed), face)]
    for f in RESPONSES:
        scaled = with_valve_response(matched, f * nominal)
        table.append((_probe_dip(scaled, pressure, seed), _identified(scaled, pipe, pressure, seed)))
    table.sort(key=lambda row: row[0])
    at = np.array([d for d, _ in table])
    out = {}
    for c in dict.fromkeys(lg.cylinder for lg in logs):
        dips = [d for lg in logs if lg.cylinder == c for d in opening_dips(lg)]
        if not dips:
            continue
        dip = float(np.median(dips))
        i = int(np.clip(np.searchsorted(at, dip) - 1, 0, len(at) - 2))  # the segment, or the nearest end's
        w = (dip - at[i]) / (at[i + 1] - at[i]) if at[i + 1] > at[i] else 0.0
        out[c] = {"opening_dip": dip, **{k: float((1 - w) * table[i][1][k] + w * table[i + 1][1][k])
                                         for k in face if k in table[i][1] and k in table[i + 1][1]}}
    return out


def with_circuit_delays(calibration: Calibration, logs: list[Log], circuit: Circuit,
                        pipe: str) -> tuple[Calibration, str, Circuit]:
    """``calibration`` with the circuit's valve delays (:func:`circuit_delays`) in place of its
    own, one line that says what they came from, and the circuit with the matched valve."""
    found, matched = circuit_delays(logs, circuit, pipe)
    v = matched.valve
    valve = f"dead time {v.dead_time * 1e3:.1f} ms, opening {v.opening_time * 1e3:.1f} ms"
    said = (f"valve matched to the logs' opening dips ({valve}, closing {v.closing_time * 1e3:.1f} ms); its delays "
            f"from the circuit: " + ", ".join(f"{k.removeprefix('delay_')} {found[k] * 1e3:.0f} ms" for k in
                                              ("delay_on", "delay_off", "delay_on_undrained", "delay_on_retract",
                                               "delay_off_retract", "delay_on_retract_stop") if k in found)
            + f", run-on at full speed {found['run_on_hold'] * 1e3:.0f} ms")
    source = f"{calibration.source}; valve delays from the circuit, its valve matched to the logs' opening ({valve})"
    return dataclasses.replace(calibration, delays={**calibration.delays, **found}, source=source), said, matched
