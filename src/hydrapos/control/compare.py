"""Every strategy over a grid of conditions, on the simulator: how far each misses its target.

The conditions vary what a face varies — supply pressure, load, where the move starts and
ends, its direction, the pipe layout, the valve's response time — and none of them is the
time-based controller's calibration (20 MPa, no load) except by chance. The pressure-based
controllers are calibrated once per circuit (pipe layout and valve), on simulated bench
logs with a displacement sensor at four pressures (flow models, the supply relation) and one
sensor log at 18 MPa (the valve's delays; the sensor-feedback controller's run-on from the
same log), and one more at 15 kN (how the run-on and the stop delays change with the load,
for the controllers with the load observer). The self-calibrated controller sees no displacement sensor at all:
its flow models, delays (its run-on is the stop delay) and supply relation come from the same
bench logs without the sensor and the working cycle twice at 18 MPa (closures between stops).
The strategy "self-calibrated, sensor delays + observer" is a face where a few cylinders carry
a sensor: k and F from this cylinder's closures, the valve's delays and its run-on under
load from the sensor logs (the same valve and hoses).
No load of the grid is a load of calibration.

``quick`` (what the demo and the tests run) is the preset's circuit, two moves and loads 0 and
20 kN at six pressures; the full grid adds DN10, valve response times 30-150 ms, more moves,
loads and seeds. Every strategy drives all cylinders of a group at once (one plant of N
circuits, one controller of N cylinders), groups spread over the machine's cores.
"""

from __future__ import annotations

import contextlib
import dataclasses
import itertools
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from hydrapos.calibration.delays import WORKING_CYCLE, identify_delays, identify_run_on
from hydrapos.calibration.model import Calibration
from hydrapos.calibration.points import calibrate_points
from hydrapos.calibration.strokes import points_from_logs, self_calibrate
from hydrapos.calibration.valve import with_valve_response
from hydrapos.control.controllers import STOP_MARGIN, PressureBased, SensorFeedback, TimeBased
from hydrapos.control.loop import run_moves
from hydrapos.params import Circuit
from hydrapos.physics.operating_point import solve
from hydrapos.report.figures import pyplot, save
from hydrapos.sim.plant import Plant, Step

REFERENCE_MPA = 20.0  # where the time-based controller's speeds are measured
STRATEGIES = ("time-based", "time-based, pressure-scaled", "pressure-based", "pressure + load observer",
              "self-calibrated + load observer", "self-calibrated, sensor delays + observer", "sensor-feedback")
TRAINING = WORKING_CYCLE  # the identification logs' cycle
TRAINING_LOAD = 15e3  # N: the loaded identification log's load (none of the grid's loads)
PRESSURES_MPA = (5.0, 10.0, 15.0, 20.0, 25.0, 31.5)  # the grid's supply pressures
# the targets' bands: 95th-percentile final error within 18 mm at 5-10 MPa and 9 mm (1 % of the
# stroke) at 10-31.5 MPa; 10 MPa counts in the upper band
BANDS = (("5-10 MPa", (5.0, 10.0), 18.0), ("10-31.5 MPa", (10.0, np.inf), 9.0))
FULL_MOVES_MM = ((0.0, 100.0), (0.0, 400.0), (100.0, 800.0), (800.0, 300.0), (600.0, 150.0))  # the full grid's
FULL_LOADS_KN = (0.0, 10.0, 20.0, 30.0)
MAX_TIME = 60.0  # s: a move's loop ends after this at most (the controllers' maximum on-time a second less)


def self_calibration_logs(circuit: Circuit, pressures=((10e6, 9), (28e6, 8))) -> list:
    """Logs without a displacement sensor of the working cycle twice (partial moves in both
    directions between full strokes) at each (pressure [Pa], seed), by default 10 and 28 MPa (the
    pressures and seeds of the delays' identification logs): self-calibration's field data."""
    return [Plant(circuit, supply_pressure=p, seed=seed).run(TRAINING + TRAINING)[0]
            .as_log(f"cycle-{p / 1e6:g}MPa", displacement=False) for p, seed in pressures]


def delay_logs(circuit: Circuit) -> tuple[list, list[float]]:
    """Logs with a displacement sensor of the working cycle at 10 and 28 MPa without a load and
    at 18 MPa under ``TRAINING_LOAD``, and their loads [N]: what the valve's delays, their drift
    with the supply pressure and the stop delays' change with the load are identified from."""
    cases = ((10e6, 9, 0.0), (28e6, 8, 0.0), (18e6, 10, TRAINING_LOAD))
    logs = [Plant(circuit, supply_pressure=p, seed=seed).run([dataclasses.replace(s, external_force=load)
                                                              for s in TRAINING])[0].as_log(f"train-{p / 1e6:g}MPa")
            for p, seed, load in cases]
    return logs, [load for *_, load in cases]


@dataclass(frozen=True)
class Condition:
    supply_mpa: float
    x0_mm: float
    target_mm: float
    load_kn: float
    seed: int
    circuit: str = "paper-dn20"  # a name of the circuits compared
    valve_ms: float = 0.0  # the valve's response (dead time + opening travel); 0: the circuit's own


def grid(quick: bool, circuits: list[str] = ("paper-dn20",)) -> list[Condition]:
    """The conditions: supply 5-31.5 MPa, targets 100-800 mm from other starts, both directions,
    loads 0-30 kN (+ pushes the rod in). Quick: the first circuit, two moves, loads 0 and 20 kN;
    full: every circuit, valve responses 30, 80 and 150 ms, five moves, four loads, two seeds."""
    if quick:
        moves, loads, seeds, names, valves = [(0.0, 400.0), (800.0, 300.0)], (0.0, 20.0), (1,), circuits[:1], (0.0,)
    else:
        moves, loads, seeds, names, valves = FULL_MOVES_MM, FULL_LOADS_KN, (1, 2), circuits, (30.0, 80.0, 150.0)
    return [Condition(p, x0, t, load, s, name, valve)
            for name, valve, s, p, (x0, t), load in itertools.product(names, valves, seeds, PRESSURES_MPA, moves, loads)]


@dataclass(frozen=True)
class Tuning:
    """What the controllers of one circuit are calibrated with."""

    calibration: Calibration
    speeds: tuple[float, float]  # time-based: extend, retract at REFERENCE_MPA [m/s]
    run_on: dict[int, float]  # sensor feedback: identified run-on per direction [s]
    run_on_per_load: tuple[float, float]  # the run-on's change with the load, extend / retract [s/N]
    self_calibration: Calibration  # from the same logs without their displacement channel
    with_sensor_delays: Calibration  # the same, keeping the sensor log's delays (a face's sister cylinder)


def calibrate_for(circuit: Circuit, pipe: str) -> Tuning:
    """Bench logs with a displacement sensor at four pressures (flow models and the supply
    relation), then one sensor log at 18 MPa (the valve's delays and the run-on) and one more
    under a 15 kN load (how both change with the load). And a self-calibration with no
    sensor: the same bench logs without it and the working cycle twice at 18 MPa (closures),
    alone and keeping the sensor log's delays."""
    from hydrapos.experiments.paper import SWEEP_SCHEDULE

    runs = [Plant(circuit, supply_pressure=p * 1e6, seed=40 + i).run(SWEEP_SCHEDULE * 2)[0]
            for i, p in enumerate((5.0, 9.0, 12.0, 16.0, 20.0, 25.0, 28.0, 31.0))]
    cal = calibrate_points(points_from_logs([r.as_log() for r in runs], circuit, pipe), circuit).calibration
    train = Plant(circuit, supply_pressure=18e6, seed=9).run(TRAINING)[0].as_log()
    loaded = Plant(circuit, supply_pressure=18e6, seed=10).run(
        [dataclasses.replace(s, external_force=TRAINING_LOAD) for s in TRAINING])[0].as_log()
    # the delays, the stop delays as lines in the load: where a move ends in the estimate follows
    # the estimated load (else a face's next move starts from an estimate off by the change)
    cal = identify_delays([train, loaded], cal, circuit.cylinder.stroke, pipe, loads=[0.0, TRAINING_LOAD])[0]
    ref = REFERENCE_MPA * 1e6
    speeds = tuple(abs(float(solve(circuit, d, ref, 0.05e6).speed)) for d in ("extend", "retract"))
    run_on, run_on_loaded = identify_run_on([train]), identify_run_on([loaded])
    per_load = tuple((run_on_loaded[d] - run_on[d]) / TRAINING_LOAD if d in run_on and d in run_on_loaded else 0.0
                     for d in (1, -1))
    # no sensor at all: the bench logs and the working cycle twice at 18 MPa, without x
    field = [r.as_log(displacement=False) for r in runs] + self_calibration_logs(circuit, ((18e6, 9),))
    return Tuning(cal, speeds, run_on, per_load, self_calibrate(field, circuit, pipe)[0],
                  self_calibrate(field, circuit, pipe, delays=cal.delays)[0])


def _controller(strategy: str, circuit: Circuit, tuning: Tuning, pipe: str, n: int, stop_margin: float = STOP_MARGIN):
    stroke = circuit.cylinder.stroke
    if strategy == "time-based":
        return TimeBased(stroke, *tuning.speeds, stop_margin=stop_margin, n=n)
    if strategy == "time-based, pressure-scaled":  # its speeds scaled with the supply it reads at rest
        return TimeBased(stroke, *tuning.speeds, stop_margin=stop_margin, reference_pressure=REFERENCE_MPA * 1e6, n=n)
    if strategy == "pressure-based":
        return PressureBased(tuning.calibration, stroke, pipe=pipe, n=n)
    if strategy == "pressure + load observer":
        return PressureBased(tuning.calibration, stroke, pipe=pipe, n=n, observe_load=True,
                             run_on_per_load=tuning.run_on_per_load)
    if strategy == "self-calibrated + load observer":  # k, F from the closures, the delays from the
        # circuit; no sensor's run-on: the lead follows the stop delays' change with the load
        return PressureBased(tuning.self_calibration, stroke, pipe=pipe, n=n, observe_load=True)
    if strategy == "self-calibrated, sensor delays + observer":  # k, F from the closures; the valve's
        # response and its run-on under load from a cylinder with a sensor, the same valve and hoses
        return PressureBased(tuning.with_sensor_delays, stroke, pipe=pipe, n=n, observe_load=True,
                             run_on_per_load=tuning.run_on_per_load)
    if strategy == "sensor-feedback":
        return SensorFeedback(stroke, tuning.run_on.get(1, 0.05), run_on_retract=tuning.run_on.get(-1), n=n)
    raise ValueError(f"unknown strategy {strategy!r} (known: {'; '.join(STRATEGIES)})")


def settled_plant(circuit: Circuit, supply, x0, loads, seed: int) -> Plant:
    """A plant of N circuits at their supply pressures [Pa] and starts [m], settled for 0.5 s
    under their loads [N] (+ pushes the rod in) before any controller watches."""
    loads = np.asarray(loads, dtype=float)
    plant = Plant(circuit, n=len(loads), supply_pressure=np.asarray(supply, dtype=float),
                  x0=np.asarray(x0, dtype=float), seed=seed)
    plant.run([[Step(0, 0.5, external_force=f)] for f in loads])
    return plant


ARRIVED = 1e-3  # m: a piston this close to its stop has arrived there


class Group(NamedTuple):
    """A worker's unit of work: one strategy on conditions that share a circuit and a seed."""

    strategy: str
    circuit: Circuit
    conditions: list[Condition]
    tuning: Tuning
    keep: frozenset = frozenset()  # the conditions whose moves come back whole (trajectories)
    rest: float = 1.0  # s at rest before the move, the controller watching
    max_time: float = MAX_TIME  # s: the loop ends after this at most (the maximum on-time a second less)
    stop_margin: float = STOP_MARGIN  # time-based: the margin on a move to a stop


def run_group(group: Group) -> tuple[list[dict], dict]:
    """The group's conditions all at once (one plant, one controller), each move after its
    rest; the rows, and the moves of the conditions in ``keep``. A move to a stop also gets
    ``arrival_s`` (from its first command until the piston came within ``ARRIVED`` of the stop;
    NaN if it did not) and ``on_at_stop_s`` (how long the valve stayed on after that: 0 where it
    went off before the arrival)."""
    strategy, circuit, conds, tuning, keep, rest, max_time, margin = group
    pipe, stroke = circuit.pipe_label, circuit.cylinder.stroke
    loads = np.array([c.load_kn * 1e3 for c in conds])
    plant = settled_plant(circuit, [c.supply_mpa * 1e6 for c in conds], [c.x0_mm * 1e-3 for c in conds], loads,
                          conds[0].seed)  # settled under its load ...
    ctl = _controller(strategy, circuit, tuning, pipe, len(conds), margin)
    ctl.max_on_time = max_time - 1.0
    results = run_moves(plant, ctl, np.array([c.target_mm * 1e-3 for c in conds]), external_force=loads,
                        rest=rest, max_time=max_time)  # ... and watched at rest before the move
    rows, kept = [], {}
    for c, r in zip(conds, results):
        rows.append({"strategy": strategy, **asdict(c), "final_mm": r.final * 1e3, "error_mm": r.error * 1e3,
                     "abs_error_mm": abs(r.error) * 1e3,
                     "error_pct_stroke": 100 * abs(r.error) / stroke, "time_s": r.time_to_target,
                     "overshoot_mm": r.overshoot * 1e3, "switchings": r.switchings, "status": r.status,
                     "fault": r.fault})
        if r.target <= 0.0 or r.target >= stroke:
            arrival = r.arrival(ARRIVED)
            rows[-1].update({"arrival_s": arrival, "on_at_stop_s": max(r.time_to_target - arrival, 0.0)})
        if c in keep:
            kept[(strategy, c)] = r
    return rows, kept


def summarise(rows: list[dict]) -> list[dict]:
    """Per strategy and supply pressure: the documented summary keys."""
    out = []
    for strategy in dict.fromkeys(r["strategy"] for r in rows):
        for supply in sorted({r["supply_mpa"] for r in rows}):
            sub = [r for r in rows if r["strategy"] == strategy and r["supply_mpa"] == supply]
            if not sub:
                continue
            e = np.array([r["abs_error_mm"] for r in sub])
            out.append({"strategy": strategy, "supply_mpa": supply, "n_runs": len(sub),
                        "mean_error_mm": float(e.mean()), "p95_error_mm": float(np.percentile(e, 95)),
                        "max_error_mm": float(e.max()), "mean_time_s": float(np.mean([r["time_s"] for r in sub]))})
    return out


def bands(rows: list[dict]) -> list[dict]:
    """Per strategy, the two pressure bands of the targets (``BANDS``): 95th percentile and
    worst final error."""
    out = []
    for strategy in dict.fromkeys(r["strategy"] for r in rows):
        for band, (lo, hi), target in BANDS:
            e = np.array([r["abs_error_mm"] for r in rows if r["strategy"] == strategy and lo <= r["supply_mpa"] < hi])
            if e.size:
                out.append({"strategy": strategy, "band": band, "n_runs": int(e.size),
                            "p95_error_mm": float(np.percentile(e, 95)), "max_error_mm": float(e.max()),
                            "target_p95_mm": target})
    return out


def compare(circuits: dict[str, Circuit], out: Path, quick: bool = True, workers: int | None = None,
            conditions: list[Condition] | None = None, strategies=STRATEGIES, rest: float = 1.0,
            tunings: dict[tuple[str, float], Tuning] | None = None) -> list[dict]:
    """Run the grid over ``circuits`` (name -> circuit; the quick grid takes the first), each move
    after ``rest`` seconds at rest that its controller watches (its estimator learns the supply's
    level there: the longer, the better the load observer's reference); write
    ``runs.csv``, ``summary.json``, ``bands.json`` and the figures (``error_vs_pressure.png``,
    ``error_distribution.png``, ``trajectory.png``) into ``out``; return the summary.
    ``tunings`` (circuit name, valve_ms) -> :func:`calibrate_for` of that circuit with that valve,
    where a caller has them already (the demo makes the quick grid's on its second core while
    its first estimates); the others are calibrated here, spread over the cores as the groups are."""
    import pandas as pd

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    conditions = grid(quick, list(circuits)) if conditions is None else conditions
    groups: dict[tuple, list[Condition]] = {}
    for c in conditions:
        groups.setdefault((c.circuit, c.valve_ms, c.seed), []).append(c)
    made = {(name, valve): with_valve_response(circuits[name], valve * 1e-3) if valve > 0 else circuits[name]
            for name, valve in dict.fromkeys(k[:2] for k in groups)}
    tunings = {k: v for k, v in (tunings or {}).items() if k in made}
    todo = [k for k in made if k not in tunings]
    keep = frozenset({trajectory_condition(conditions)})
    workers = workers or min(2, os.cpu_count() or 1)
    with ProcessPoolExecutor(max_workers=workers) if workers > 1 else contextlib.nullcontext() as pool:
        tunings.update(zip(todo, _spread(pool, calibrate_for, [(made[k], made[k].pipe_label) for k in todo],
                                         desc="calibrate", unit="circuit")))
        jobs = [(Group(s, made[k[:2]], conds, tunings[k[:2]], keep, rest),)
                for s in strategies for k, conds in groups.items()]
        parts = _spread(pool, run_group, jobs, desc="compare", unit="group")
    rows: list[dict] = []
    kept: dict = {}
    for r, k in parts:
        rows += r
        kept.update(k)
    pd.DataFrame(rows).to_csv(out / "runs.csv", index=False, float_format="%.4f")
    summary = summarise(rows)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "bands.json").write_text(json.dumps(bands(rows), indent=2))
    stroke = next(iter(circuits.values())).cylinder.stroke
    _figure_pressure(summary, out / "error_vs_pressure.png", stroke)
    _figure_distribution(rows, out / "error_distribution.png", stroke)
    if kept:
        _figure_trajectory(kept, out / "trajectory.png")
    return summary


def _spread(pool, call, args: list[tuple], **kw) -> list:
    """``call(*a)`` for each ``a`` of ``args``, in order, over ``pool`` where there are two or
    more (else here), with a progress bar (``kw``) where there is any."""
    if not args:
        return []
    if pool is None or len(args) < 2:
        return [call(*a) for a in _progress(args, **kw)]
    return list(_progress(pool.map(call, *zip(*args)), total=len(args), **kw))


def _progress(iterable, **kw):
    """A progress bar on standard error; into a log (not a terminal) a line a minute, so that an
    hour of the full grid under nohup or CI still says how far it got."""
    import sys

    from tqdm import tqdm

    tty = sys.stderr.isatty()
    return tqdm(iterable, leave=False, mininterval=0.1 if tty else 60.0, ascii=not tty, **kw)


def trajectory_condition(conditions: list[Condition]) -> Condition:
    """The condition drawn as a trajectory: a loaded one away from the time-based reference."""
    return max(conditions, key=lambda c: (c.load_kn > 0, c.supply_mpa != REFERENCE_MPA, abs(c.target_mm - c.x0_mm),
                                          -abs(c.supply_mpa - 25.0)))


def _figure_pressure(summary: list[dict], path: Path, stroke: float) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5))
    for strategy in dict.fromkeys(s["strategy"] for s in summary):
        sub = [s for s in summary if s["strategy"] == strategy]
        ax.plot([s["supply_mpa"] for s in sub], [s["p95_error_mm"] for s in sub], "o-", label=f"{strategy}, 95th pct")
    ax.plot([5, 10, 10, 31.5], [18, 18, 9, 9], "k--", lw=0.8, label="target (1 % of stroke above 10 MPa)")
    ax.set_yscale("log")
    ax.set_xlabel("supply pressure [MPa]")
    ax.set_ylabel("final position error [mm]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"position error by strategy (time-based calibrated at {REFERENCE_MPA:g} MPa, no load)")
    save(fig, path)


def _figure_distribution(rows: list[dict], path: Path, stroke: float) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    names = list(dict.fromkeys(r["strategy"] for r in rows))
    data = [np.maximum([r["abs_error_mm"] for r in rows if r["strategy"] == s], 0.01) for s in names]
    ax.boxplot(data, orientation="horizontal", whis=(5, 95))
    ax.set_yticks(range(1, len(names) + 1), names)
    for i, d in enumerate(data, start=1):
        ax.plot(d, np.full(len(d), i) + np.random.default_rng(i).uniform(-0.15, 0.15, len(d)), ".", ms=3, alpha=0.5)
    ax.axvline(0.01 * stroke * 1e3, color="k", ls="--", lw=0.8, label="1 % of stroke")
    ax.set_xscale("log")
    ax.set_xlabel("|final position error| [mm] (box: quartiles, whiskers 5-95 %)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"final position error, every run ({len(rows) // max(len(names), 1)} per strategy)")
    save(fig, path)


def _figure_trajectory(kept: dict, path: Path) -> None:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 5))
    cond = next(iter(kept))[1]
    for (strategy, _), r in kept.items():
        t = r.time - r.time[0]
        line, = ax.plot(t, r.x * 1e3, lw=1.2, label=f"{strategy}: stops {r.error * 1e3:+.1f} mm from the target")
        off = np.flatnonzero(r.command == 0)
        on = np.flatnonzero(r.command != 0)
        if on.size and off.size and off[-1] > on[-1]:
            i = on[-1] + 1
            ax.annotate("valve off", (t[i], r.x[i] * 1e3), xytext=(t[i] + 0.3, r.x[i] * 1e3 - 60 * np.sign(r.error or 1)),
                        arrowprops={"arrowstyle": "->", "color": line.get_color()}, fontsize=7, color=line.get_color())
    ax.axhline(cond.target_mm, color="k", ls="--", lw=0.8, label=f"target {cond.target_mm:g} mm")
    ax.set_xlabel("time from the move's start [s]")
    ax.set_ylabel("piston position (true) [mm]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"one move: {cond.x0_mm:g} -> {cond.target_mm:g} mm at {cond.supply_mpa:g} MPa, "
                 f"{cond.load_kn:g} kN unknown load ({cond.circuit})")
    save(fig, path)
